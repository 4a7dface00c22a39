"""Ctrl-C during a map recipe: one line that says how to go on, exit status 130, and a
run that resumes from its last checkpoint (docs/failures.md)."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# A shell or test runner may start children with SIGINT ignored; a terminal's Ctrl-C
# reaches a recipe with Python's handler installed, so the child installs it.
_RECIPE = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler);"
           " sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')")


def test_ctrl_c_ends_a_map_run_with_one_line_and_it_resumes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    recipe = str(ROOT / "recipes" / "mmprl_walker2d.py")
    proc = subprocess.Popen(
        [sys.executable, "-c", _RECIPE, recipe, "--preset", "smoke", "--map-updates",
         "100000", "--out", str(out), "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        pointer = out / "checkpoints" / "latest.json"
        deadline = time.monotonic() + 600
        while not pointer.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert proc.poll() is None, proc.stderr.read()[-2000:]
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr, stderr[-2000:]
    last = stderr.strip().splitlines()[-1]
    saved = json.loads(pointer.read_text())["round"]
    assert last.startswith("interrupted after round ") and last.endswith(
        f"--resume --out {out} continues from the checkpoint of round {saved}"), last
    assert stdout == ""  # no summary of a run that did not finish

    with (out / "metrics.csv").open() as rows:
        logged = max(int(row["map_updates"]) for row in csv.DictReader(rows))
    done = subprocess.run(
        [sys.executable, recipe, "--out", str(out), "--resume", "--map-updates",
         str(logged + 20), "--no-progress"],
        capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout)["num_elites"] >= 1


def test_the_line_before_the_first_checkpoint_says_the_run_starts_anew(tmp_path: Path) -> None:
    from mmprl_rl.cli import _interrupted

    assert _interrupted(tmp_path, round_=1) == (
        f"interrupted after round 1, before the first checkpoint; running the command again "
        f"starts the run in {tmp_path} anew")
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "latest.json").write_text('{"round": 4, "dir": "round_4"}')
    assert _interrupted(tmp_path, round_=5).endswith("continues from the checkpoint of round 4")
