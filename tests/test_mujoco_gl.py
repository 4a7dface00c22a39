"""``MUJOCO_GL``: a value MuJoCo does not know kills only the commands that render
(mmprl_rl.mujoco_gl, docs/failures.md "A MUJOCO_GL that cannot render")."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mmprl_rl import mujoco_gl
from tests.test_adapt_eval import small_map

ROOT = Path(__file__).resolve().parents[1]


def run(*args, gl="bogus"):
    env = {k: v for k, v in os.environ.items() if k != mujoco_gl.REQUESTED_VARIABLE}
    env["MUJOCO_GL"] = gl
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True,
                          timeout=600, cwd=ROOT, env=env)


@pytest.fixture
def environ(monkeypatch):
    """``monkeypatch`` with both variables unset; the whole environment is put back after,
    as ``prepare_mujoco_gl`` writes it directly (a restored ``MUJOCO_GL=bogus`` record
    would break the rendering tests that run after this one in the same process)."""
    saved = dict(os.environ)
    monkeypatch.delenv(mujoco_gl.REQUESTED_VARIABLE, raising=False)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    yield monkeypatch
    monkeypatch.undo()
    os.environ.clear()
    os.environ.update(saved)


def test_prepare_keeps_known_values_and_disables_unknown_ones(environ):
    assert mujoco_gl.prepare_mujoco_gl() is None and os.environ["MUJOCO_GL"] == "egl"
    mujoco_gl.check_rendering()
    environ.setenv("MUJOCO_GL", " OSMesa ")
    assert mujoco_gl.prepare_mujoco_gl() is None and os.environ["MUJOCO_GL"] == "osmesa"
    mujoco_gl.check_rendering()
    environ.setenv("MUJOCO_GL", "bogus")
    assert mujoco_gl.prepare_mujoco_gl() == "bogus"
    assert os.environ["MUJOCO_GL"] == "disable"
    assert os.environ[mujoco_gl.REQUESTED_VARIABLE] == "bogus"
    assert mujoco_gl.prepare_mujoco_gl() == "bogus"  # again, or in a child process
    with pytest.raises(mujoco_gl.MujocoGLError, match=r"^MUJOCO_GL=bogus is not one of the "
                                                      r"allowed values \(egl, osmesa, glfw\)"):
        mujoco_gl.check_rendering()
    environ.delenv(mujoco_gl.REQUESTED_VARIABLE)
    environ.setenv("MUJOCO_GL", "disable")
    assert mujoco_gl.prepare_mujoco_gl() is None
    with pytest.raises(mujoco_gl.MujocoGLError, match="MUJOCO_GL=disable turns MuJoCo's "
                                                      "rendering off"):
        mujoco_gl.check_rendering()


def test_a_run_that_does_not_render_ignores_a_bad_mujoco_gl(tmp_path):
    proc = run(ROOT / "recipes" / "mmprl_walker2d.py", "--preset", "smoke", "--map-updates",
               "20", "--out", tmp_path / "run")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "run" / "map" / "meta.json").is_file()


def test_a_command_that_renders_names_the_bad_mujoco_gl_in_one_line(tmp_path):
    small_map("walker2d", n=3).save(tmp_path / "map")
    proc = run(ROOT / "recipes" / "render_policy.py", "--map", tmp_path / "map", "--best",
               "--out", tmp_path / "strip.png")
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == (
        "render_policy.py: error: MUJOCO_GL=bogus is not one of the allowed values (egl, "
        "osmesa, glfw): set one of them to render (egl without a display)")
    assert not (tmp_path / "strip.png").exists()
    # the heatmap is matplotlib's: it renders nothing with MuJoCo, and is made
    proc = run(ROOT / "recipes" / "render_policy.py", "--map", tmp_path / "map", "--heatmap",
               tmp_path / "heat.png")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "heat.png").is_file()
