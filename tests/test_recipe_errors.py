"""What a user sees when a recipe is given a bad argument or a damaged file, and loads that
verify what they read: the map's CRC-32s (GridArchive.load) and the standalone DDPG policy
files' (load_baseline_policies).

A bad argument ends a recipe with argparse's usage and one error line naming the flag, the
value and what is allowed, exit status 2, before anything is built; an expected library
error (a missing, foreign, truncated or corrupted map or policy directory, a bad scenario
name) ends it with one line, exit status 2; an unexpected error keeps its traceback.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mmprl_rl.archive import ArchiveFormatError, GridArchive
from mmprl_rl.checkpoint import CheckpointError
from mmprl_rl.emitters.ddpg_policies import (
    BaselineFormatError,
    BestPolicyTracker,
    load_baseline_policies,
    save_baseline_policies,
)
from mmprl_rl.networks import build_actor, domain_network
from tests.recipes import load_recipe
from tests.test_adapt_eval import small_map

ROOT = Path(__file__).resolve().parents[1]


_recipe = load_recipe


def _refused(capsys, name: str, argv: list[str]) -> str:
    """Runs recipe ``name`` and returns its error line; asserts exit status 2, no
    traceback and no other output than argparse's usage."""
    with pytest.raises(SystemExit) as info:
        _recipe(name).main(argv)
    assert info.value.code == 2, f"exit status {info.value.code!r} for {argv}"
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and captured.out == ""
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert lines and not any(line.startswith("usage:") for line in lines[-1:])
    assert all(line.startswith(("usage:", " ")) for line in lines[:-1]), captured.err
    prog, sep, message = lines[-1].partition(": error: ")  # prog: sys.argv[0]'s name
    assert sep and " " not in prog, captured.err
    return message


def _flip_byte(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A small Walker2D map, and a baseline directory of two policies, intact."""
    root = tmp_path_factory.mktemp("saved")
    small_map("walker2d", n=3).save(root / "map")
    cfg = domain_network("walker2d")
    torch.manual_seed(1)
    params = torch.stack([TensorDict.from_module(build_actor(cfg)).detach().clone()
                          for _ in range(2)])
    tracker = BestPolicyTracker(2)
    tracker.update(np.array([1.0, 2.0]), params)
    save_baseline_policies(root / "ddpg", tracker, domain="walker2d", network_config=cfg,
                           seeds=[0, 1])
    return root


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _corrupt_map(saved: Path, tmp_path: Path) -> tuple[Path, Path]:
    root = _copy(saved / "map", tmp_path / "map")
    leaf = next(root.rglob("*.memmap"))
    _flip_byte(leaf, 5)  # in place, same size
    return root, leaf


# -- loads verify what they read ----------------------------------------------------------

def test_a_map_load_verifies_snapshot_checksums_by_default_and_names_the_file(saved,
                                                                               tmp_path):
    root, leaf = _corrupt_map(saved, tmp_path)
    with pytest.raises(ArchiveFormatError, match="CRC-32") as info:
        GridArchive.load(root)
    assert str(leaf) in str(info.value)
    assert len(GridArchive.load(root, verify=False)) == 3  # the explicit opt-out
    assert len(GridArchive.load(saved / "map")) == 3


def test_baseline_policy_files_carry_checksums_that_the_load_verifies(saved, tmp_path):
    meta = json.loads((saved / "ddpg" / "meta.json").read_text())
    assert meta["version"] == 2
    for entry in meta["policies"]:
        assert entry["bytes"] == (saved / "ddpg" / entry["file"]).stat().st_size
        assert isinstance(entry["crc32"], int)
    corrupted = _copy(saved / "ddpg", tmp_path / "corrupted")
    _flip_byte(corrupted / "seed_1.pt", (corrupted / "seed_1.pt").stat().st_size - 200)
    with pytest.raises(BaselineFormatError, match="CRC-32") as info:
        load_baseline_policies(corrupted)
    assert str(corrupted / "seed_1.pt") in str(info.value)
    truncated = _copy(saved / "ddpg", tmp_path / "truncated")
    data = (truncated / "seed_0.pt").read_bytes()
    (truncated / "seed_0.pt").write_bytes(data[:-10])
    with pytest.raises(BaselineFormatError, match="truncated") as info:
        load_baseline_policies(truncated)
    assert str(truncated / "seed_0.pt") in str(info.value)
    # a version-1 directory (no checksums) is still read
    old = _copy(saved / "ddpg", tmp_path / "v1")
    meta["version"] = 1
    for entry in meta["policies"]:
        del entry["bytes"], entry["crc32"]
    (old / "meta.json").write_text(json.dumps(meta))
    assert [name for name, _ in load_baseline_policies(old)] == ["ddpg_seed0", "ddpg_seed1"]


# -- adapt_eval ---------------------------------------------------------------------------

@pytest.mark.parametrize(("argv", "expected"), [
    (["--runs", "0"], "--runs 0: must be an integer >= 1"),
    (["--max-trials", "0"], "--max-trials 0: must be an integer >= 1"),
    (["--seed", "-1"], "--seed -1: must be in [0, "),
    (["--seed", str(2**70)], f"--seed {2**70}: must be in [0, "),
    (["--rho", "0"], "--rho 0.0: MBOA option rho=0.0 is out of range"),
    (["--domain", "nope"], "argument --domain: 'nope' is unknown; allowed: ['hexapod', "
                           "'walker2d']"),
    (["--scenario", "Q7"], "--scenario 'Q7': walker2d: unknown scenario 'Q7'"),
    (["--mboa-preset", "fast"], "--mboa-preset: invalid choice: 'fast'"),
])
def test_adapt_eval_refuses_bad_arguments_before_any_work(saved, tmp_path, capsys, argv,
                                                          expected):
    base = ["--domain", "walker2d", "--map", str(saved / "map"), "--preset", "smoke",
            "--out", str(tmp_path / "out"), "--no-progress"]
    assert expected in _refused(capsys, "adapt_eval", base + argv)
    assert not (tmp_path / "out").exists()


def test_adapt_eval_turns_damaged_or_missing_files_into_one_line(saved, tmp_path, capsys):
    def refused(*argv):
        return _refused(capsys, "adapt_eval", ["--domain", "walker2d", "--preset", "smoke",
                                               "--out", str(tmp_path / "out"),
                                               "--no-progress", *argv])

    assert "--map" in refused("--map", str(tmp_path / "missing"))
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a map")
    assert "is not an mmprl_rl archive" in refused("--map", str(foreign))
    root, leaf = _corrupt_map(saved, tmp_path)
    line = refused("--map", str(root))
    assert "CRC-32" in line and str(leaf) in line
    truncated = _copy(saved / "map", tmp_path / "truncated")
    leaf = next(truncated.rglob("*.memmap"))
    leaf.write_bytes(leaf.read_bytes()[:-8])
    line = refused("--map", str(truncated))
    assert "truncated" in line and str(leaf) in line
    assert "expected 'hexapod'" in _refused(capsys, "adapt_eval", [
        "--domain", "hexapod", "--map", str(saved / "map"), "--out", str(tmp_path / "out")])
    ddpg = _copy(saved / "ddpg", tmp_path / "ddpg")
    _flip_byte(ddpg / "seed_0.pt", (ddpg / "seed_0.pt").stat().st_size - 200)
    line = refused("--map", str(saved / "map"), "--baselines", str(ddpg))
    assert "CRC-32" in line and str(ddpg / "seed_0.pt") in line
    (ddpg / "seed_0.pt").unlink()
    line = refused("--map", str(saved / "map"), "--baselines", str(ddpg))
    assert "missing" in line and str(ddpg / "seed_0.pt") in line
    assert not (tmp_path / "out").exists()


def test_adapt_eval_never_writes_into_a_map_run_or_a_users_directory(saved, tmp_path, capsys):
    base = ["--domain", "walker2d", "--map", str(saved / "map"), "--preset", "smoke",
            "--no-progress", "--scenario", "L3"]
    run = tmp_path / "run"  # a map run's directory: adapt_eval would overwrite its config
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text('{"domain": "walker2d"}')
    line = _refused(capsys, "adapt_eval", [*base, "--out", str(run)])
    assert "holds files that are not this command's output (checkpoints)" in line
    assert (run / "config.json").read_text() == '{"domain": "walker2d"}'
    (tmp_path / "a_file").write_text("x")
    assert "(a_file)" in _refused(capsys, "adapt_eval", [*base, "--out", str(tmp_path / "a_file")])


def test_every_tool_takes_a_run_directory_or_its_map_as_map(saved, tmp_path, capsys):
    from mmprl_rl.map_files import map_path

    assert map_path(saved) == saved / "map"  # a run directory: its map/
    assert map_path(saved / "map") == saved / "map"  # the map itself
    assert map_path(tmp_path / "nothing") == tmp_path / "nothing"  # the tool says what fails
    assert _recipe("adapt_eval").main([
        "--domain", "walker2d", "--map", str(saved), "--preset", "smoke", "--no-progress",
        "--scenario", "L3", "--out", str(tmp_path / "out")]) == 0
    assert json.loads((tmp_path / "out" / "config.json").read_text())["map"] == \
        str(saved / "map")
    capsys.readouterr()


def test_adapt_eval_on_a_full_disk_keeps_the_scenarios_done_and_says_one_line(
        saved, tmp_path, capsys, monkeypatch):
    import errno

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out" / "x.png"))

    monkeypatch.setattr("mmprl_rl.viz.plotting.plot_adaptation", full)  # the last write
    with pytest.raises(SystemExit, match=r"error: .*x.png: No space left on device"):
        _recipe("adapt_eval").main(["--domain", "walker2d", "--map", str(saved / "map"),
                                    "--preset", "smoke", "--no-progress", "--scenario", "L3",
                                    "L5", "--out", str(tmp_path / "out")])
    rows = json.loads((tmp_path / "out" / "runs.json").read_text())
    assert sorted({r["scenario"] for r in rows}) == ["L3", "L5"]  # every computed run kept
    assert "Traceback" not in capsys.readouterr().err
    # the disk fills during the second scenario: the first one's runs are on disk, whole
    from mmprl_rl.adaptation import experiments

    real = experiments.adapt_in_scenario

    def second_fails(archive, name, **kwargs):
        if name == "L5":
            full()
        return real(archive, name, **kwargs)

    monkeypatch.setattr(experiments, "adapt_in_scenario", second_fails)
    with pytest.raises(SystemExit, match="No space left on device"):
        _recipe("adapt_eval").main(["--domain", "walker2d", "--map", str(saved / "map"),
                                    "--preset", "smoke", "--no-progress", "--scenario", "L3",
                                    "L5", "--out", str(tmp_path / "again")])
    rows = json.loads((tmp_path / "again" / "runs.json").read_text())
    assert {r["scenario"] for r in rows} == {"L3"}


def test_an_unexpected_error_keeps_its_traceback(saved, tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(GridArchive, "load", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        _recipe("adapt_eval").main(["--domain", "walker2d", "--map", str(saved / "map"),
                                    "--out", str(tmp_path / "out")])


# -- ddpg_baselines --evaluate, render_policy, compare_map_creation -------------------------

def test_ddpg_baselines_evaluate_refuses_bad_arguments_and_files(saved, tmp_path, capsys):
    def refused(*argv):
        return _refused(capsys, "ddpg_baselines", ["--evaluate", *argv])

    ddpg = str(saved / "ddpg")
    assert "--episodes-per-scenario 0: must be an integer >= 1" in refused(
        ddpg, "--episodes-per-scenario", "0")
    assert "--seed -3: must be in [0, " in refused(ddpg, "--seed", "-3")
    assert "--scenario 'X9': walker2d: unknown scenario 'X9'" in refused(
        ddpg, "--scenario", "X9")
    assert f"--evaluate {str(tmp_path / 'none')!r}: no such" in refused(
        str(tmp_path / "none"))
    assert "no baseline policies at" in refused(str(tmp_path))
    root, leaf = _corrupt_map(saved, tmp_path)
    line = refused(ddpg, "--map", str(root))
    assert "CRC-32" in line and str(leaf) in line


def test_render_policy_refuses_bad_arguments_and_files(saved, tmp_path, capsys):
    def refused(*argv):
        return _refused(capsys, "render_policy", [*argv, "--out", str(tmp_path / "r.png")])

    map_dir = str(saved / "map")
    assert "--cell '1,x': must be comma-separated integers" in refused(
        "--map", map_dir, "--cell", "1,x")
    assert "--steps 0: must be an integer >= 1" in refused("--map", map_dir, "--best",
                                                           "--steps", "0")
    assert "--seed -1: must be in [0, 2**32 - 1]" in refused("--map", map_dir, "--best",
                                                             "--seed", "-1")
    assert "--first 600 --last 500" in refused("--map", map_dir, "--best", "--first", "600")
    assert "--cell 9,9: needs 6 coordinates" in refused("--map", map_dir, "--cell", "9,9")
    assert "--scenario 'Q7'" in refused("--map", map_dir, "--best", "--scenario", "Q7")
    assert "--policy 'nope': the directory holds" in refused(
        "--baselines", str(saved / "ddpg"), "--policy", "nope")
    root, leaf = _corrupt_map(saved, tmp_path)
    line = refused("--map", str(root), "--best")
    assert "CRC-32" in line and str(leaf) in line
    assert not (tmp_path / "r.png").exists()


def test_compare_map_creation_refuses_bad_arguments_before_any_run(tmp_path, capsys):
    def refused(*argv):
        return _refused(capsys, "compare_map_creation", [*argv, "--out",
                                                         str(tmp_path / "cmp")])

    assert "--map-updates 0: must be an integer >= 1" in refused("--run", "--map-updates",
                                                                 "0")
    assert "--seed -1: must be in [0, 2**32 - 1]" in refused("--run", "--seed", "-1")
    assert "--mmprl-preset 'fast': unknown mmprl preset" in refused(
        "--run", "--mmprl-preset", "fast")
    assert "--random-init 0: must be an integer >= 1" in refused("--run", "--random-init",
                                                                 "0")
    assert "--reevaluate -1: must be an integer >= 0" in refused("--run", "--reevaluate",
                                                                 "-1")
    assert "holds no metrics.csv" in refused("--mmprl", str(tmp_path), "--map-elites",
                                             str(tmp_path))
    assert not (tmp_path / "cmp").exists()


def test_a_resume_refuses_a_checkpoint_map_corrupted_in_place(tmp_path):
    from mmprl_rl.emitters import GaussianConfig
    from mmprl_rl.qd import LoopConfig, QDLoop, RunConfig

    emitter = GaussianConfig(random_init_policies=2, policies_per_batch=2,
                             episodes_per_policy=1, max_steps=10)
    config = RunConfig("walker2d", emitter, loop=LoopConfig(total_map_updates=4,
                                                            checkpoint_every=1, log_every=1))
    QDLoop(config, out_dir=tmp_path / "run", tensorboard=False).run(progress=False)
    checkpoints = tmp_path / "run" / "checkpoints"
    rows = checkpoints / "rows" / "map.rows"  # the elites' snapshots, one row each
    latest = checkpoints / json.loads((checkpoints / "latest.json").read_text())["dir"]
    held = json.loads((latest / "manifest.json").read_text())["map"]["rows"]
    used = np.load(latest / "elites.npz")["row"][0]  # the row of the first elite
    _flip_byte(rows, int(used) * (rows.stat().st_size // held) + 7)
    with pytest.raises(CheckpointError, match="CRC-32") as info:
        QDLoop.resume(tmp_path / "run", total_map_updates=8, tensorboard=False)
    assert str(rows) in str(info.value) and "\n" not in str(info.value)
