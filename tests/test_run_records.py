"""One record of a run whatever happens to it: one writer per run directory, resume and
restart without repeated rows or steps, flags that contradict the saved run, argument
errors as one line, and a full or read-only disk (docs/failures.md)."""

import contextlib
import csv
import errno
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mmprl_rl import checkpoint
from mmprl_rl.checkpoint import RunDirBusyError, atomic_torch_save, hold_run_dir
from mmprl_rl.cli import main, resolve_backend
from mmprl_rl.config import ConfigError
from mmprl_rl.qd import QDLoop
from tests.disk import tmpfs
from tests.small_runs import AGENTS_ONLY, agents_only

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ["--preset", "smoke", *AGENTS_ONLY, "--no-progress"]


class _Killed(Exception):
    """Stands in for a kill: the run stops where it is, without its final writes."""


def _kill_after(rounds):
    def callback(report):
        if report.round >= rounds:
            raise _Killed
    return callback


def _config(total=8, checkpoint_every=2):
    base = agents_only("walker2d")
    return base.replace(loop=base.loop.replace(total_map_updates=total, log_every=1,
                                               checkpoint_every=checkpoint_every))


def _rounds(out):
    with open(out / "metrics.csv", newline="") as handle:
        return [int(row["round"]) for row in csv.DictReader(handle)]


def _csv_steps(out, name="num_elites"):
    text = (out / "logs" / "torchrl" / "scalars" / f"{name}.csv").read_text()
    return [int(line.split(",")[0]) for line in text.splitlines()]


def _tensorboard_steps(out, name="num_elites"):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "logs" / "tb"))
    events.Reload()
    return [event.step for event in events.Scalars(name)]


def _run_killed(out, *, rounds, checkpoint_every, tensorboard=False):
    loop = QDLoop(_config(checkpoint_every=checkpoint_every), out_dir=out,
                  tensorboard=tensorboard)
    with pytest.raises(_Killed):
        loop.run(progress=False, callback=_kill_after(rounds))


# -- one writer per run directory -------------------------------------------------------
_HOLDER = ("import sys, time\n"
           "from mmprl_rl.checkpoint import hold_run_dir\n"
           "with hold_run_dir(sys.argv[1]):\n"
           "    print('held', flush=True)\n"
           "    time.sleep(120)\n")


def test_a_second_run_into_one_out_is_refused_and_a_killed_run_frees_it(tmp_path, capsys):
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(SystemExit, match=f"in use by another run \\(pid {holder.pid}\\)"):
            main("mmprl", [*SMOKE, "--out", str(out), "--seed", "6"], domain="walker2d")
        assert not (out / "config.json").exists()  # the refused run wrote nothing
        with pytest.raises(RunDirBusyError):  # the library's loop is refused as well
            QDLoop(_config(), out_dir=out, tensorboard=False).run(progress=False)
    finally:
        holder.kill()  # kill -9: the operating system drops the lock
        holder.wait()
    assert main("mmprl", [*SMOKE, "--out", str(out), "--map-updates", "4"],
                domain="walker2d") == 0
    assert json.loads(capsys.readouterr().out)["map_updates"] == 4
    assert _rounds(out) == [1, 2]


def test_a_new_run_never_overwrites_or_deletes_a_users_files(tmp_path):
    out = tmp_path / "mine"
    (out / "logs" / "2024").mkdir(parents=True)
    (out / "logs" / "2024" / "important.txt").write_text("keep")
    (out / "notes.txt").write_text("keep")
    with pytest.raises(SystemExit, match=r"holds files that are not a run's \(logs/2024, "
                                         r"notes.txt\): choose an empty or new directory"):
        main("mmprl", [*SMOKE, "--out", str(out)], domain="walker2d")
    assert not (out / "config.json").exists() and not (out / "recipe.json").exists()
    # a configuration and metrics of the user's own, named as a run's are
    other = tmp_path / "theirs"
    other.mkdir()
    (other / "config.json").write_text('{"lr": 0.1}')
    (other / "metrics.csv").write_text("step,loss\n1,0.5\n")
    with pytest.raises(SystemExit, match=r"not a run's \(config.json\)"):
        main("mmprl", [*SMOKE, "--out", str(other)], domain="walker2d")
    assert (other / "config.json").read_text() == '{"lr": 0.1}'
    assert (other / "metrics.csv").read_text() == "step,loss\n1,0.5\n"
    # the library's loop, given such a directory, clears only its own loggers' folders
    QDLoop(_config(total=2), out_dir=out, tensorboard=False).run(progress=False)
    assert (out / "logs" / "2024" / "important.txt").read_text() == "keep"
    assert (out / "notes.txt").read_text() == "keep"


def test_a_deleted_newest_checkpoint_is_one_line_not_a_traceback(tmp_path):
    out = tmp_path / "run"
    assert main("mmprl", [*SMOKE, "--out", str(out), "--map-updates", "4",
                          "--set", "loop.checkpoint_every=1"], domain="walker2d") == 0
    newest = json.loads((out / "checkpoints" / "latest.json").read_text())["dir"]
    import shutil

    shutil.rmtree(out / "checkpoints" / newest)
    with pytest.raises(SystemExit, match=f"latest.json points to {newest}, which has no "
                                         f"state.pt \\(deleted or moved\\)"):
        main("mmprl", ["--out", str(out), "--resume", "--no-progress"], domain="walker2d")


def test_a_seed_out_of_range_and_a_broken_config_json_are_one_line(tmp_path):
    out = tmp_path / "run"
    for seed in ("4294967296", "-1"):
        with pytest.raises(SystemExit, match=f"seed must be an integer from 0 to 4294967295 "
                                             f".*got {seed}"):
            main("mmprl", [*SMOKE, "--out", str(out), "--set", f"seed={seed}"],
                 domain="walker2d")
        assert not out.exists()  # refused before the run directory is made
    _run_killed(out, rounds=1, checkpoint_every=100)  # a config.json, no checkpoint
    (out / "config.json").write_text('{"domain": "walker2d", ')  # a bad hand edit
    with pytest.raises(SystemExit, match=r"config.json is not valid JSON \(.*\): restore "
                                         r"it, or start the run again in a new --out"):
        main("mmprl", ["--out", str(out), "--resume", "--no-progress"], domain="walker2d")
    with pytest.raises(ConfigError, match="is not valid JSON"):
        QDLoop.resume(out, tensorboard=False)


def test_holds_nest_in_one_process_and_end_with_the_outermost(tmp_path):
    with hold_run_dir(tmp_path / "d"), hold_run_dir(tmp_path / "d"):
        pass
    probe = ("import sys\nfrom mmprl_rl.checkpoint import hold_run_dir\n"
             "with hold_run_dir(sys.argv[1]): print('free')\n")
    proc = subprocess.run([sys.executable, "-c", probe, str(tmp_path / "d")], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.stdout.strip() == "free", proc.stderr[-2000:]


# -- records around resume and restart --------------------------------------------------
@pytest.mark.parametrize("again", ["start", "resume"])
def test_a_run_killed_before_its_first_checkpoint_starts_again_without_duplicates(
        tmp_path, capsys, again):
    out = tmp_path / "run"
    _run_killed(out, rounds=2, checkpoint_every=100)
    assert _rounds(out) == [1, 2] and not (out / "checkpoints" / "latest.json").exists()
    (out / "recipe.json").write_text(json.dumps({"method": "mmprl", "preset": "smoke"}))
    argv = [*SMOKE, "--map-updates", "12", "--out", str(out)] if again == "start" else \
        ["--out", str(out), "--resume", "--no-progress"]
    assert main("mmprl", argv, domain="walker2d") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["preset"] == "smoke"
    rounds = _rounds(out)
    assert rounds == sorted(set(rounds)) and rounds[0] == 1
    assert summary["map_updates"] == (8 if again == "resume" else 12)  # saved / asked


def test_a_resumed_run_repeats_no_round_and_no_logged_step(tmp_path):
    out = tmp_path / "run"
    _run_killed(out, rounds=3, checkpoint_every=2, tensorboard=True)  # checkpoint at 2
    assert _rounds(out) == [1, 2, 3]
    resumed = QDLoop.resume(out, tensorboard=True)
    assert resumed.round == 2
    resumed.run(progress=False)
    assert _rounds(out) == [1, 2, 3, 4]
    for steps in (_csv_steps(out), _csv_steps(out, "train/loss_value"),
                  _tensorboard_steps(out), _tensorboard_steps(out, "train/loss_value")):
        assert steps == [2, 4, 6, 8]  # map updates 6 were logged twice, kept once


def test_resume_refuses_flags_that_contradict_the_saved_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main("mmprl", [*SMOKE, "--out", str(out), "--seed", "5", "--map-updates", "6"],
                domain="walker2d") == 0
    capsys.readouterr()
    saved = (out / "config.json").read_text()
    settings = tmp_path / "settings.json"
    settings.write_text(json.dumps({"emitter": {"ddpg": {"tau": 0.9}}}))
    resume = ["--out", str(out), "--resume", "--no-progress"]
    for extra, message in [(["--seed", "6"], "change seed from 5 to 6"),
                           (["--preset", "demo"], "--preset demo contradicts its preset smoke"),
                           (["--set", "emitter.ddpg.tau=0.9"], "change emitter.ddpg.tau"),
                           (["--config", str(settings)], "change emitter.ddpg.tau"),
                           (["--map-updates", "4"], "total_map_updates=4 is below the 6")]:
        with pytest.raises(SystemExit, match=message):
            main("mmprl", [*resume, *extra], domain="walker2d")
        assert (out / "config.json").read_text() == saved  # never rewritten
    with pytest.raises(SystemExit, match="holds a mmprl run, this recipe runs map_elites"):
        main("map_elites", resume)
    # flags that agree with the saved run are accepted; the summary is the saved run's
    assert main("mmprl", [*resume, "--seed", "5", "--map-updates", "8"],
                domain="walker2d") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["preset"] == "smoke" and summary["map_updates"] == 8
    assert _rounds(out) == [1, 2, 3, 4]


def test_stray_temporaries_are_cleaned_when_a_run_starts(tmp_path):
    out = tmp_path / "run"
    _run_killed(out, rounds=3, checkpoint_every=2)
    stray = [out / "checkpoints" / ".latest.json.k2j4.tmp", out / ".metrics.csv.x1.tmp",
             out / "checkpoints" / ".round_00000003.new-dead"]
    stray[0].write_text("{")
    stray[1].write_text("round")
    stray[2].mkdir()
    (stray[2] / "state.pt").write_bytes(b"half")
    resumed = QDLoop.resume(out, tensorboard=False)
    resumed.run(progress=False)
    assert not any(path.exists() for path in stray)
    assert not [p for p in (out / "checkpoints").iterdir() if p.name.startswith(".")]


# -- argument errors --------------------------------------------------------------------
@pytest.mark.parametrize(("method", "domain", "argv", "flag", "value"), [
    ("mmprl", "walker2d", ["--seed", "-1"], "--seed", "-1"),
    ("mmprl", "walker2d", ["--seed", str(2**32)], "--seed", str(2**32)),
    ("mmprl", "walker2d", ["--seed", "x"], "--seed", "'x'"),
    ("mmprl", "walker2d", ["--map-updates", "0"], "--map-updates", "0"),
    ("mmprl", "hexapod", ["--env-steps", "0"], "--env-steps", "0"),
    ("mmprl", "walker2d", ["--backend", "ray", "--workers", "0"], "--workers", "0"),
    ("mmprl", "walker2d", ["--workers", "2"], "--workers", "2"),
    ("ddpg", None, ["--domain", "moon"], "--domain", "'moon'"),
    ("map_elites", "walker2d", ["--map-updates", "-3"], "--map-updates", "-3"),
])
def test_bad_arguments_end_with_one_line_and_status_2(tmp_path, capsys, method, domain,
                                                      argv, flag, value):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        main(method, [*SMOKE, "--out", str(out), *argv], domain=domain)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"argument {flag}: " in error and value in error
    assert not out.exists()  # checked before anything was built or written


@pytest.mark.parametrize(("requested", "preset_name", "cpus", "ray", "chosen"), [
    ("auto", "demo", 2, True, "ray"),    # a laptop with Ray: both cores
    ("auto", None, 2, True, "ray"),      # no --preset: the demo
    ("auto", "long", 16, True, "ray"),
    ("auto", "smoke", 2, True, "local"),  # seconds long: Ray's start would dominate
    ("auto", "demo", 1, True, "local"),   # one CPU: nothing to gain
    ("auto", "demo", 2, False, "local"),  # Ray not installed
    ("local", "demo", 2, True, "local"),
    ("ray", "smoke", 1, True, "ray"),     # asked for: always honoured
])
def test_auto_backend_uses_ray_where_it_brings_cores(requested, preset_name, cpus, ray,
                                                     chosen):
    assert resolve_backend(requested, preset=preset_name, cpu_count=cpus,
                           ray_installed=ray) == chosen


def test_an_unknown_backend_is_named_with_the_choices():
    with pytest.raises(ConfigError, match="backend 'gpu' is not one of auto, local, ray"):
        resolve_backend("gpu", preset="demo")


def test_the_recipe_says_which_backend_it_chose(tmp_path, capsys):
    assert main("mmprl", [*SMOKE, "--out", str(tmp_path / "run"), "--map-updates", "2"],
                domain="walker2d") == 0
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("walker2d, preset smoke") and line.endswith("; backend local")


# -- disk trouble -----------------------------------------------------------------------
def test_a_full_disk_names_the_file_and_the_cause_and_leaves_no_temporary(tmp_path):
    with tmpfs(tmp_path / "fs", "size=64k") as disk:
        with pytest.raises(OSError) as error:
            atomic_torch_save({"x": torch.zeros(100_000)}, disk / "state.pt")
        assert error.value.errno == errno.ENOSPC
        assert error.value.filename == str(disk / "state.pt")
        assert "No space left on device" in str(error.value)
        assert os.listdir(disk) == []
        with contextlib.suppress(OSError), open(disk / "filler", "wb") as filler:
            while True:
                filler.write(b"\0" * 4096)
                filler.flush()
        with pytest.raises(OSError, match="No space left on device") as error:
            checkpoint.append_metrics_row(disk / "metrics.csv", {"round": 1}, ["round"])
        assert error.value.filename == str(disk / "metrics.csv")


def test_a_recipe_on_a_full_disk_says_so_in_one_line_and_leaves_no_checkpoint(
        tmp_path, capsys):
    with tmpfs(tmp_path / "fs", "size=300k") as disk:  # a smoke checkpoint: ~0.5 MB
        out = disk / "run"
        with pytest.raises(SystemExit) as exit_info:
            main("mmprl", [*SMOKE, "--out", str(out)], domain="walker2d")
        message = str(exit_info.value.code)
        assert message.startswith(f"error: {out}") and "No space left on device" in message
        assert "\n" not in message
        checkpoints = out / "checkpoints"
        assert not (checkpoints / "latest.json").exists()
        assert [p.name for p in checkpoints.iterdir()] == []  # no half-written round


def test_a_failed_checkpoint_write_keeps_the_previous_one(tmp_path, monkeypatch):
    out = tmp_path / "run"
    loop = QDLoop(_config(checkpoint_every=2), out_dir=out, tensorboard=False)
    real_save = torch.save
    calls = []

    def full_disk(obj, handle, *args, **kwargs):  # as torch reports a full disk
        calls.append(1)
        if len(calls) == 2:
            try:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            except OSError:
                raise RuntimeError("[enforce fail at inline_container.cc:672] .") from None
        return real_save(obj, handle, *args, **kwargs)

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(OSError, match="No space left on device") as error:
        loop.run(progress=False)
    assert "round_00000004" in error.value.filename
    monkeypatch.undo()
    assert json.loads((out / "checkpoints" / "latest.json").read_text())["round"] == 2
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "latest.json", "round_00000002", "rows"]  # rows/: the row files it shares
    resumed = QDLoop.resume(out, tensorboard=False)
    assert resumed.round == 2
    resumed.run(progress=False)
    assert _rounds(out) == [1, 2, 3, 4]


def test_a_read_only_out_is_refused_before_anything_is_built(tmp_path, monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("the loop was built for a read-only --out")

    monkeypatch.setattr(QDLoop, "__init__", never)
    if os.geteuid() != 0:  # without root: a directory without write permission
        (tmp_path / "locked").mkdir(mode=0o555)
        with pytest.raises(SystemExit,
                           match=f"error: {tmp_path / 'locked' / 'run'}: Permission denied"):
            main("mmprl", [*SMOKE, "--out", str(tmp_path / "locked" / "run")],
                 domain="walker2d")
        return
    with tmpfs(tmp_path / "fs", "ro,size=1m") as disk:
        with pytest.raises(SystemExit,
                           match=f"error: {disk / 'run'}: Read-only file system"):
            main("mmprl", [*SMOKE, "--out", str(disk / "run")], domain="walker2d")


def test_a_corrupted_checkpoint_is_refused_naming_the_file(tmp_path):
    from mmprl_rl.cli import main
    from mmprl_rl.qd import QDLoop

    out = tmp_path / "run"
    loop = QDLoop(agents_only("walker2d"), out_dir=out, tensorboard=False)
    loop.step()
    path = loop.checkpoint() / "state.pt"
    loop.emitter.close()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one byte flipped in place: same size
    path.write_bytes(bytes(data))
    with pytest.raises(SystemExit, match=r"state\.pt' fails its size/CRC-32 check"):
        main("mmprl", ["--out", str(out), "--resume", "--no-progress"], domain="walker2d")
    snapshot = next((path.parent / "map").rglob("*.memmap"), None)
    if snapshot is not None:  # the map's own checksums give the same one line
        path.write_bytes(bytes(data))
        path.with_name("state.pt.json").unlink()
        raw = bytearray(snapshot.read_bytes())
        raw[0] ^= 0xFF
        snapshot.write_bytes(bytes(raw))
        with pytest.raises(SystemExit, match="CRC-32"):
            main("mmprl", ["--out", str(out), "--resume", "--no-progress"],
                 domain="walker2d")


def test_a_lost_or_damaged_state_record_is_one_line(tmp_path):
    from mmprl_rl.cli import main
    from mmprl_rl.qd import QDLoop

    out = tmp_path / "run"
    loop = QDLoop(agents_only("walker2d"), out_dir=out, tensorboard=False)
    loop.step()
    record = loop.checkpoint() / "state.pt.json"
    loop.emitter.close()
    text = record.read_text()
    record.write_text(text.replace('"bytes"', '"byte"'))  # a flipped bit in a key
    with pytest.raises(SystemExit, match=r"state\.pt\.json' is unreadable \(KeyError\)"):
        main("mmprl", ["--out", str(out), "--resume", "--no-progress"], domain="walker2d")
    record.unlink()  # deleting the record no longer skips the check
    with pytest.raises(SystemExit, match=r"has lost its size/CRC-32 record 'state\.pt\.json'"):
        main("mmprl", ["--out", str(out), "--resume", "--no-progress"], domain="walker2d")
    record.write_text(text)
    resumed = QDLoop.resume(out, tensorboard=False)
    assert resumed.round == 1
    resumed.emitter.close()


# -- the run directory's home (mmprl_rl.qd.records) ---------------------------------------
def test_one_file_record_for_checkpoints_maps_and_baseline_policies(tmp_path):
    import zlib

    from mmprl_rl.archive.io import file_records

    path = tmp_path / "state.pt"
    data = os.urandom(3 * 2**10 + 7)
    path.write_bytes(data)
    record = {"bytes": len(data), "crc32": zlib.crc32(data)}
    assert checkpoint.file_record(path) == record
    assert checkpoint.file_record(path, block=100) == record  # read in blocks
    assert file_records(tmp_path, [path]) == {"state.pt": record}
    checkpoint.write_file_record(path)
    assert json.loads((tmp_path / "state.pt.json").read_text()) == record  # the same format
    checkpoint.verify_file_record(path)
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(checkpoint.CheckpointError, match="size/CRC-32"):
        checkpoint.verify_file_record(path)


def test_the_run_records_are_read_through_one_reader(tmp_path):
    from mmprl_rl.qd import loop as qd_loop
    from mmprl_rl.qd import records
    from mmprl_rl.report.data import metrics_data
    from mmprl_rl.viz import plotting
    from mmprl_rl.viz.compare import compare_at_budgets

    for name in ("METRIC_FIELDS", "REEVALUATION_FIELDS", "REEVALUATION_CELL_FIELDS",
                 "CANDIDATE_FIELDS", "RoundReport"):
        assert getattr(qd_loop, name) is getattr(records, name)
    with pytest.raises(FileNotFoundError, match="no metrics.csv"):
        records.read_run(tmp_path)
    rows = [{"round": r, "map_updates": 4 * r, "env_steps": 100 * r, "wall_time": 0.5 * r,
             "num_elites": r, "coverage": 0.1 * r, "qd_score": float(r), "obj_max": 1.0,
             "obj_mean": "", "obj_std": None, "obj_p50": 1.0} for r in (1, 2)]
    checkpoint.append_metrics_rows(tmp_path / records.METRICS_FILE, rows,
                                   records.METRIC_FIELDS)
    metrics, fresh = records.read_run(tmp_path)
    assert fresh is None and metrics["map_updates"].tolist() == [4.0, 8.0]
    assert torch.isnan(torch.as_tensor(metrics["obj_mean"])).all()  # "" and None: NaN
    again, _ = plotting.read_run(tmp_path)
    assert again.keys() == metrics.keys()
    for key, values in metrics.items():
        torch.testing.assert_close(torch.as_tensor(again[key]), torch.as_tensor(values),
                                   equal_nan=True)
    assert metrics_data(tmp_path)["metrics"]["map_updates"] == [4, 8]
    both = compare_at_budgets(tmp_path / records.METRICS_FILE, tmp_path / records.METRICS_FILE)
    assert [c.value for c in both] == [8.0, 200.0]


def test_the_tensorboard_writer_purges_what_a_resume_logs_again(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from mmprl_rl.qd.records import RunRecords

    def log(records, steps):
        for step in steps:
            records.metrics({"round": step, "num_elites": step}, {"loss": -step}, step=step)
        for logger in records.loggers():
            if hasattr(logger, "writer"):  # TensorBoard's: its events on disk now
                logger.writer.close()

    first = RunRecords(tmp_path, tensorboard=True)
    first.start(round_=0, map_updates=0, config={}, last_reevaluation=None)
    log(first, [1, 2, 3])
    time.sleep(1.1)  # TensorBoard orders event files by name: the second's in it, as a kill
    resumed = RunRecords(tmp_path, tensorboard=True)  # the checkpoint of round 2
    resumed.start(round_=2, map_updates=2, config={}, last_reevaluation=None)
    assert _rounds(tmp_path) == [1, 2] and _csv_steps(tmp_path) == [1, 2]
    log(resumed, [3, 4])
    events = EventAccumulator(str(tmp_path / "logs" / "tb"))
    events.Reload()
    assert [e.step for e in events.Scalars("num_elites")] == [1, 2, 3, 4]
    assert [e.value for e in events.Scalars("train/loss")] == [-1, -2, -3, -4]


def test_the_quickstart_documents_the_run_files_columns_as_they_are():
    from mmprl_rl.qd.records import CANDIDATE_FIELDS, METRIC_FIELDS

    rows = {line.split("|")[1].strip(): line.split("|")[2]
            for line in (ROOT / "docs" / "quickstart.md").read_text().splitlines()
            if line.startswith("| `")}

    def documented(name):
        text = rows[f"`{name}`"].split("columns", 1)[1].split("(", 1)[0]
        return tuple(part.strip().strip("`") for part in text.split(","))

    assert documented("metrics.csv") == METRIC_FIELDS
    assert documented("candidates.csv") == CANDIDATE_FIELDS


def test_rows_cut_from_metrics_csv_are_named_on_resume(tmp_path):
    import warnings as py_warnings

    from mmprl_rl.qd import QDLoop

    base = agents_only("walker2d")
    config = base.replace(loop=base.loop.replace(log_every=1, checkpoint_every=3,
                                                 total_map_updates=len_updates(base, 4)))
    out = tmp_path / "run"
    QDLoop(config, out_dir=out, tensorboard=False).run(progress=False)
    metrics = out / "metrics.csv"

    def resume_to(rounds: int) -> QDLoop:
        loop = QDLoop.resume(out, tensorboard=False)
        loop.config = loop.config.replace(loop=loop.config.loop.replace(
            total_map_updates=len_updates(base, rounds)))
        return loop

    with py_warnings.catch_warnings():  # an intact file: not a word
        py_warnings.simplefilter("error")
        resume_to(6).run(progress=False)
    lines = metrics.read_text().splitlines(keepends=True)
    assert len(lines) == 7  # the header and rounds 1-6
    metrics.write_text("".join(lines[:2]) + lines[2][:7])  # cut inside round 2's row
    with pytest.warns(RuntimeWarning, match=r"lacks the rows of 5 logged rounds up to the "
                                            r"checkpoint \(rounds 2, 3, 4, 5, 6\)"):
        resume_to(7).run(progress=False)


def len_updates(config, rounds: int) -> int:
    """Map updates of ``rounds`` rounds of ``config``'s emitter and side emitters."""
    per_round = config.emitter.num_agents + sum(
        getattr(side, "offspring", 0) for side in config.side_emitters.values())
    return rounds * per_round
