"""The crash-safe adaptation session for a real robot (paper Sec. II-B-2):
mmprl_rl.adaptation.session, its command line (recipes/adapt_session.py, mmprl-adapt)."""

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains.common import load_domain
from mmprl_rl.adaptation.experiments import adapt_in_scenario, mboa_for_archive
from mmprl_rl.adaptation.session import (
    SESSION_FILE,
    AdaptationSession,
    SessionError,
)
from mmprl_rl.archive import GridArchive
from mmprl_rl.map_files import map_fingerprint
from mmprl_rl.networks import build_actor
from mmprl_rl.sim.envs import make_dm_env
from mmprl_rl.sim.evaluation import evaluate_actors
from tests.disk import tmpfs
from tests.test_adapt_eval import small_map

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "adapt_session.py"


def synthetic_robot(archive):
    """A damaged robot without a simulator: 0.9 x the map's distance, crippled near the
    map's best elite (so M-BOA has to move away from it)."""
    space = archive.descriptor_space
    centre = space.normalise_index(np.asarray(archive.best(with_snapshot=False).cell))

    def robot(cell):
        x = space.normalise_index(np.asarray(cell))
        damage = 0.9 * math.exp(-float(np.sum((x - centre) ** 2)) / 0.35 ** 2)
        return 0.9 * archive.elite(cell, with_snapshot=False).performance * (1.0 - damage)

    return robot


def assert_same_posterior(session_mboa, reference):
    for ours, theirs in zip(session_mboa.posterior(), reference.posterior(), strict=True):
        assert torch.equal(ours, theirs)


def test_session_equals_an_in_process_mboa_run(tmp_path):
    archive = small_map("walker2d", n=30, seed=1)
    archive.save(tmp_path / "map")
    robot = synthetic_robot(archive)
    AdaptationSession.start(tmp_path / "map", tmp_path / "s", preset="paper", max_trials=12)
    reference = mboa_for_archive(archive, config="paper", max_trials=12)
    while not reference.done:
        expected = reference.suggest()
        session = AdaptationSession(tmp_path / "s")  # a fresh process's view: replay
        suggestion = session.next(export=False)
        assert suggestion.cell == expected.id
        assert (suggestion.predicted, suggestion.std) == (expected.mean, expected.std)
        told = AdaptationSession(tmp_path / "s").tell(robot(suggestion.cell))
        observed = reference.observe(robot(expected.id))
        assert (told.best_distance, told.max_mean) == (observed.best_performance,
                                                       observed.max_mean)
    final = AdaptationSession.open(tmp_path / "s")
    assert_same_posterior(final.mboa, reference)
    status = final.status()
    assert status.stop_reason == reference.stop_reason == "alpha"  # the damage is found
    assert len(status.trials) == reference.num_trials > 1
    assert [t.cell for t in status.trials] == [t.id for t in reference.history]
    assert status.best.cell == reference.best.id
    assert status.threshold == pytest.approx(0.95 * reference.max_mean)
    with pytest.raises(SessionError, match=r"M-BOA has stopped after \d+ trials \(alpha"):
        final.next(export=False)


def test_next_is_idempotent_and_undo_takes_a_trial_back(tmp_path):
    archive = small_map("walker2d", n=12)
    archive.save(tmp_path / "map")
    session = AdaptationSession.start(tmp_path / "map", tmp_path / "s")
    first = session.next(export=False)
    assert AdaptationSession(tmp_path / "s").next(export=False) == first
    session.tell(0.5)
    second = session.next(export=False)
    removed = AdaptationSession(tmp_path / "s").undo()  # drops the pending second too
    assert (removed.cell, removed.distance) == (first.cell, 0.5)
    status = session.status()
    assert status.trials == () and status.pending == first
    assert json.loads((tmp_path / "s" / SESSION_FILE).read_text())["pending"]["cell"] == \
        list(first.cell)
    session.tell(3.0)  # the corrected distance
    reference = mboa_for_archive(archive)
    reference.suggest()
    reference.observe(3.0)
    assert_same_posterior(AdaptationSession.open(tmp_path / "s").mboa, reference)
    assert session.next(export=False).cell == reference.suggest().id
    assert second.cell != first.cell


def test_refusals_name_the_problem(tmp_path):
    archive = small_map("walker2d", n=6)
    archive.save(tmp_path / "map")
    session = AdaptationSession.start(tmp_path / "map", tmp_path / "s", preset="ite")
    with pytest.raises(SessionError, match="no pending suggestion.*no trial is recorded yet"):
        session.tell(1.0)
    with pytest.raises(SessionError, match="no trial to undo"):
        session.undo()
    with pytest.raises(SessionError, match="no best elite"):
        session.export_best(tmp_path / "out")
    session.next(export=False)
    for bad in (math.nan, math.inf, "1.0", True, None):
        with pytest.raises(SessionError, match="finite real number"):
            session.tell(bad)
    assert session.status().pending is not None  # nothing was recorded
    # 173 typed for 1.73 m: more than 3 times the map's best (at least 1 m) is refused
    best = float(archive.as_columns()["performance"].max())
    implausible = 3 * max(best, 1.0) * 1.01
    with pytest.raises(SessionError, match=r"more than 3 times the map's best \(.*\): a "
                                           r"length in cm or mm\? .*--force"):
        session.tell(implausible)
    with pytest.raises(SessionError, match="more than 3 times"):
        session.tell(-implausible)
    assert session.status().pending is not None and not session.status().trials
    assert session.tell(implausible, force=True).distance == implausible
    session.undo()
    with pytest.raises(SessionError, match="already holds an adaptation session"):
        AdaptationSession.start(tmp_path / "map", tmp_path / "s")
    with pytest.raises(SessionError, match="holds no adaptation session"):
        AdaptationSession.open(tmp_path / "nothing")
    assert not (tmp_path / "nothing").exists()
    with pytest.raises(ValueError, match="unknown M-BOA preset"):
        AdaptationSession.start(tmp_path / "map", tmp_path / "s2", preset="fast")
    # the map changes on disk: every command refuses, the session file stays as it was
    before = (tmp_path / "s" / SESSION_FILE).read_bytes()
    fingerprint = map_fingerprint(tmp_path / "map")
    archive.add_single(archive.snapshot(archive.best(with_snapshot=False).cell), 99.0,
                       archive.best(with_snapshot=False).raw_descriptor)
    archive.save(tmp_path / "map")
    assert map_fingerprint(tmp_path / "map") != fingerprint
    for command in (lambda s: s.next(export=False), lambda s: s.tell(1.0), lambda s: s.status(),
                    lambda s: s.undo()):
        with pytest.raises(SessionError, match="changed on disk since the session started"):
            command(AdaptationSession(tmp_path / "s"))
    assert (tmp_path / "s" / SESSION_FILE).read_bytes() == before
    # the map moved away, or replaced by a directory that holds no map: one line each
    (tmp_path / "map").rename(tmp_path / "moved")
    with pytest.raises(SessionError, match=r"map '.*map' is missing \(moved or deleted"):
        AdaptationSession(tmp_path / "s").status()
    (tmp_path / "map").mkdir()
    with pytest.raises(SessionError, match=r"is not an mmprl_rl map: no meta.json"):
        AdaptationSession(tmp_path / "s").status()
    assert (tmp_path / "s" / SESSION_FILE).read_bytes() == before


def test_next_exports_the_suggested_policy_once_and_export_best(tmp_path):
    pytest.importorskip("mmprl_rl.export")
    archive = small_map("walker2d", n=6)
    archive.save(tmp_path / "map")
    session = AdaptationSession.start(tmp_path / "map", tmp_path / "s")
    suggestion = session.next(formats=("torch_export",))
    folder = tmp_path / "s" / "policies" / "_".join(map(str, suggestion.cell))
    assert suggestion.policy["torch_export"] == folder / "actor.pt2"
    record = json.loads(suggestion.policy["policy"].read_text())
    assert tuple(record["cell"]) == suggestion.cell
    stamp = suggestion.policy["torch_export"].stat().st_mtime_ns
    assert session.next(formats=("torch_export",)) == suggestion  # no second export
    assert suggestion.policy["torch_export"].stat().st_mtime_ns == stamp
    session.tell(1.0)
    files = session.export_best(tmp_path / "best")  # the default formats: onnx too
    assert {"torch_export", "onnx", "policy"} <= set(files)
    assert json.loads(files["policy"].read_text())["cell"] == list(suggestion.cell)
    # an earlier export is replaced; a user's files beside it are never deleted
    from mmprl_rl.export import ExportError

    again = session.export_best(tmp_path / "best", formats=("torch_export",))
    assert json.loads(again["policy"].read_text())["cell"] == list(suggestion.cell)
    (tmp_path / "best" / "notes.txt").write_text("keep")
    with pytest.raises(ExportError, match=r"holds files that are not an export's "
                                          r"\(notes.txt\): choose an empty or new"):
        session.export_best(tmp_path / "best")
    assert (tmp_path / "best" / "notes.txt").read_text() == "keep"
    assert (tmp_path / "best" / "actor.pt2").is_file()  # the earlier export is left too


# -- the command line, one process per command, on a damaged simulated walker ------------

SCENARIO, SEED, STEPS, TRIALS = "L3", 5, 40, 3


def cli(*args, check=True):
    proc = subprocess.run([sys.executable, str(RECIPE), *map(str, args)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def popen(*args):
    return subprocess.Popen([sys.executable, str(RECIPE), *map(str, args)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def kill_when(proc, condition, timeout=120.0):
    """SIGKILLs ``proc`` as soon as ``condition()`` holds (or when it has ended)."""
    end = time.monotonic() + timeout
    while proc.poll() is None and not condition() and time.monotonic() < end:
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def simulated_robot(archive, scenario=SCENARIO):
    """The damaged robot, one env for the whole session as in adapt_in_scenario."""
    domain = load_domain(archive.domain)
    env = make_dm_env(archive.domain, scenario=scenario, seed=SEED)
    template = build_actor(archive.network_config)

    def robot(cell):
        params = TensorDict.stack([archive.snapshot(cell)["actor"]])
        result = evaluate_actors(template, params, [env], domain, max_steps=STEPS)
        return float(result.performance[0])

    return robot


def test_cli_session_survives_kill_9_and_equals_the_in_process_run(tmp_path, capsys):
    archive = small_map("walker2d", n=12, seed=2)
    archive.save(tmp_path / "map")
    session = tmp_path / "session"
    options = {"config": "paper", "max_trials": TRIALS}
    # the in-process run: the library's adaptation loop and the ask/tell loop
    record = adapt_in_scenario(archive, SCENARIO, runs=1, seed=SEED, mboa_options=options,
                               max_steps=STEPS)[0]
    reference, measure = mboa_for_archive(archive, **options), simulated_robot(archive)
    while not reference.done:
        reference.observe(measure(reference.suggest().id))
    assert record.best_so_far == [t.best_performance for t in reference.history]

    out = cli("start", "--map", tmp_path / "map", "--session", session,
              "--max-trials", TRIALS)
    assert "12 elites" in out.stdout and "one trial runs 8 s" in out.stdout
    robot, cells = simulated_robot(archive), []
    while True:
        trial = len(cells) + 1
        if trial == 2:  # kill a next in the middle of its export, then run it again
            proc = popen("next", "--session", session, "--format", "torch_export")
            policies = session / "policies"
            kill_when(proc, lambda policies=policies: policies.is_dir() and any(
                p.name.startswith(".") for p in policies.iterdir()))
            assert proc.returncode == -signal.SIGKILL  # killed while it wrote the export
            shown = json.loads(cli("next", "--session", session, "--format",
                                   "torch_export", "--json").stdout)
            assert Path(shown["policy"]["torch_export"]).is_file()
            assert not [p for p in policies.iterdir() if p.name.startswith(".")]
        else:
            shown = json.loads(cli("next", "--session", session, "--no-export",
                                   "--json").stdout)
        cell = tuple(shown["cell"])
        assert shown["trial"] == trial
        distance = robot(cell)
        cells.append(cell)
        if trial == 3:  # kill a tell right after its write, before it reports
            proc = popen("tell", repr(distance), "--session", session)
            kill_when(proc, lambda trial=trial: len(json.loads(
                (session / SESSION_FILE).read_text())["trials"]) == trial)
            code, _, err = run_main(capsys, "tell", repr(distance), "--session", session)
            assert code == 2 and err.count("\n") == 1 and "no pending suggestion" in err
            assert f"last recorded trial is 3: cell {cell}, {distance!r} m" in err
            told = AdaptationSession.open(session).status().to_dict()
        else:
            told = json.loads(cli("tell", repr(distance), "--session", session,
                                  "--json").stdout)["status"]
        assert told["trials"][-1]["distance"] == distance
        if told["done"]:
            break
    assert not list(session.glob(".*.tmp"))
    assert cells == [t.id for t in reference.history]
    final = AdaptationSession.open(session)
    assert_same_posterior(final.mboa, reference)
    assert told["stop_reason"] == reference.stop_reason == record.stop_reason
    assert len(told["trials"]) == reference.num_trials == record.trials
    assert tuple(told["best"]["cell"]) == reference.best.id == record.best_cell
    code, text, _ = run_main(capsys, "status", "--session", session)
    assert code == 0
    assert f"M-BOA stops after {record.trials} trials ({record.stop_reason}" in text


def test_cli_session_on_a_hexapod_with_a_lost_toe_survives_kill_9(tmp_path):
    # the hexapod with leg 3's toe gone (T3): one process per command, a tell killed
    # right after its write; the cells and stop equal the in-process M-BOA run
    archive = small_map("hexapod", n=10, seed=4)
    archive.save(tmp_path / "map")
    session, robot = tmp_path / "session", simulated_robot(archive, "T3")
    reference = mboa_for_archive(archive, config="paper", max_trials=TRIALS)
    while not reference.done:
        reference.observe(robot(reference.suggest().id))
    cli("start", "--map", tmp_path / "map", "--session", session, "--max-trials", TRIALS)
    robot, cells = simulated_robot(archive, "T3"), []  # the same initial states again
    while True:
        shown = json.loads(cli("next", "--session", session, "--no-export", "--json").stdout)
        cells.append(tuple(shown["cell"]))
        distance = robot(cells[-1])
        if len(cells) == 2:
            proc = popen("tell", repr(distance), "--session", session)
            kill_when(proc, lambda: len(json.loads(
                (session / SESSION_FILE).read_text())["trials"]) == 2)
            told = AdaptationSession.open(session).status().to_dict()
        else:
            told = json.loads(cli("tell", repr(distance), "--session", session,
                                  "--json").stdout)["status"]
        if told["done"]:
            break
    assert cells == [t.id for t in reference.history]
    assert told["stop_reason"] == reference.stop_reason
    assert_same_posterior(AdaptationSession.open(session).mboa, reference)


def run_main(capsys, *args):
    """``mmprl-adapt ARGS`` in this process: (exit status, stdout, stderr)."""
    from mmprl_rl.adaptation.session_cli import main

    try:
        code = main([str(a) for a in args])
    except SystemExit as stop:
        code = stop.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    small_map("walker2d", n=3).save(tmp_path / "map")
    session = tmp_path / "s"
    assert run_main(capsys, "start", "--map", tmp_path / "map", "--session", session)[0] == 0
    for args, words in [
        (("tell", "nan", "--session", session), ["DISTANCE", "'nan'", "finite"]),
        (("tell", "far", "--session", session), ["DISTANCE", "'far'", "not a number"]),
        (("tell", "1.5", "--session", session), ["no pending suggestion"]),
        (("undo", "--session", session), ["no trial to undo"]),
        (("export-best", "--session", session, "--out", tmp_path / "o"), ["no best elite"]),
        (("next", "--session", tmp_path / "none"), ["holds no adaptation session"]),
        (("start", "--map", tmp_path / "nomap", "--session", tmp_path / "s2"), ["no map at"]),
        (("start", "--map", tmp_path / "map", "--session", tmp_path / "s3", "--alpha", "2"),
         ["--alpha", "'2'", "(0, 1]"]),
        (("start", "--map", tmp_path / "map", "--session", tmp_path / "s3", "--preset", "x"),
         ["--preset", "'x'", "ite", "paper"]),
        (("start", "--map", tmp_path / "map", "--session", session), ["already holds"]),
    ]:
        code, _, err = run_main(capsys, *args)
        assert code == 2, (args, err)
        last = err.strip().splitlines()[-1]
        assert last.startswith("mmprl-adapt ") and all(w in last for w in words), (args, err)
    assert not (tmp_path / "none").exists() and not (tmp_path / "s3").exists()
    code, shown, _ = run_main(capsys, "next", "--session", session, "--no-export")
    assert code == 0
    assert shown.startswith("trial 1: try cell (") and "run it for 8 s" in shown
    code, shown, _ = run_main(capsys, "tell", "-0.25", "--session", session)  # backwards
    assert code == 0 and "walked -0.250 m" in shown and "next trial: mmprl-adapt next" in shown
    code, shown, _ = run_main(capsys, "undo", "--session", session)
    assert code == 0 and "removed trial 1" in shown and "pending again" in shown


def test_console_script_is_declared():
    text = (ROOT / "pyproject.toml").read_text()
    assert 'mmprl-adapt = "mmprl_rl.adaptation.session_cli:main"' in text
    from mmprl_rl.adaptation.session_cli import main

    assert callable(main)


@pytest.mark.skipif(os.name != "posix", reason="flock")
def test_a_second_command_while_one_runs_is_refused(tmp_path):
    from mmprl_rl.checkpoint import hold_run_dir

    small_map("walker2d", n=3).save(tmp_path / "map")
    AdaptationSession.start(tmp_path / "map", tmp_path / "s")
    script = ("import sys, time; from mmprl_rl.checkpoint import hold_run_dir\n"
              f"with hold_run_dir({str(tmp_path / 's')!r}):\n"
              "    print('held', flush=True); time.sleep(60)\n")
    holder = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                              text=True, cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "held"
        proc = cli("status", "--session", tmp_path / "s", check=False)
        assert proc.returncode == 1 and "in use by another command (pid" in proc.stderr
    finally:
        holder.kill()
        holder.wait()
    with hold_run_dir(tmp_path / "s"):  # released by the kill
        pass


def test_a_map_without_critics_saves_loads_exports_and_adapts(tmp_path):
    archive = small_map("walker2d", n=8, seed=3)
    actors = archive.actors_only(batch=3)  # several batches
    assert actors.parts == ("actor",) and archive.parts == ("actor", "critic")
    actors.save(tmp_path / "actors")
    loaded = GridArchive.load(tmp_path / "actors")
    assert loaded.parts == ("actor",) and loaded.map_updates == archive.map_updates
    assert loaded.layout.nbytes < archive.layout.nbytes
    for full, slim in zip(archive, loaded, strict=True):
        assert (full.cell, full.performance, full.agent_id, full.map_update) == (
            slim.cell, slim.performance, slim.agent_id, slim.map_update)
        assert list(slim.snapshot.keys()) == ["actor"]
        assert (slim.snapshot["actor"] == full.snapshot["actor"]).all()
    # the session on the actor-only map suggests what it suggests on the full one
    archive.save(tmp_path / "full")
    cells = []
    for name in ("full", "actors"):
        session = AdaptationSession.start(tmp_path / name, tmp_path / f"s_{name}",
                                          max_trials=2)
        shown = session.next(formats=("torch_export",))
        assert shown.policy["torch_export"].is_file()
        session.tell(1.5)
        cells.append((shown.cell, session.next(export=False).cell))
    assert cells[0] == cells[1]
    with pytest.raises(ValueError, match=r"parts must be \('actor', 'critic'\) or"):
        GridArchive(archive.descriptor_space, network_config=archive.network_config,
                    domain="walker2d", parts=("critic",))


def test_ctrl_c_is_one_line_and_exit_status_130(tmp_path, monkeypatch, capsys):
    from mmprl_rl.adaptation import session_cli

    def interrupted(args, parser):
        raise KeyboardInterrupt

    monkeypatch.setitem(session_cli._COMMANDS, "status", interrupted)
    with pytest.raises(SystemExit) as info:
        session_cli.main(["status", "--session", str(tmp_path / "s")])
    assert info.value.code == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted; the session file is whole" in err[0]



def _zero(path):
    """Overwrites ``path`` with zeros of the same size (a damaged disk block, a bad copy)."""
    with open(path, "r+b") as handle:
        handle.write(bytes(path.stat().st_size))


def test_next_and_export_best_refuse_a_snapshot_damaged_since_start(tmp_path, capsys):
    small_map("walker2d", n=6).save(tmp_path / "map")
    session = tmp_path / "s"
    assert run_main(capsys, "start", "--map", tmp_path / "map", "--session", session)[0] == 0
    code, shown, _ = run_main(capsys, "next", "--session", session, "--format", "torch_export")
    assert code == 0
    actor = Path(shown.split("torch_export: ")[1].split()[0])
    # an exported file deleted or changed since is exported again, not handed out as it is
    actor.unlink()
    assert run_main(capsys, "next", "--session", session, "--format", "torch_export")[0] == 0
    assert actor.is_file()
    assert run_main(capsys, "tell", "1.0", "--session", session)[0] == 0
    snapshots = sorted((tmp_path / "map" / "snapshots").rglob("*.memmap"))
    _zero(snapshots[0])
    before = (session / SESSION_FILE).read_bytes()
    for args in (("next", "--session", session, "--format", "torch_export"),
                 ("export-best", "--session", session, "--out", tmp_path / "best",
                  "--format", "torch_export")):
        code, _, err = run_main(capsys, *args)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1, (args, err)
        assert str(snapshots[0]) in lines[0] and "fails its size/CRC-32 check" in lines[0]
        assert "nothing was exported" in lines[0]
    assert not (tmp_path / "best").exists()
    assert (session / SESSION_FILE).read_bytes() == before


def _set(state, field, value):
    """``state`` with the dotted/indexed ``field`` (``trials.0.distance``) set to
    ``value`` (``...``: removed)."""
    *parents, last = [int(k) if k.isdigit() else k for k in field.split(".")]
    node = state
    for key in parents:
        node = node[key]
    if value is ...:
        del node[last]
    else:
        node[last] = value
    return state


@pytest.mark.parametrize(("field", "value", "words"), [
    ("trials.0.distance", math.nan, ["trials[0].distance is nan", "a finite real number"]),
    ("trials.0.distance", math.inf, ["trials[0].distance is inf", "a finite real number"]),
    ("trials.0.distance", "1.0", ["trials[0].distance is '1.0'", "a finite real number"]),
    ("pending.predicted", -math.inf, ["pending.predicted is -inf", "a finite real number"]),
    ("trials.0.cell", [9, 0, 0, 0, 0, 0], ["trials[0].cell is [9, 0, 0, 0, 0, 0]",
                                           "grid coordinates"]),
    ("trials.0.trial", 3, ["trials[0].trial is 3", "allowed: 1"]),
    ("trials.0.distance", ..., ["trials[0].distance is None", "the entry is missing"]),
    ("config.alpha", 2.0, ["config.alpha is 2.0", "allowed: (0, 1]"]),
    ("config.kappa", math.nan, ["config.kappa is nan", "allowed: [0, inf)"]),
    ("config.max_trials", 0, ["config.max_trials is 0", "integers >= 1"]),
    ("config.max_trials", 2.5, ["config.max_trials is 2.5", "an int >= 1"]),
    ("config.rho", "0.3", ["config.rho is '0.3'", "a real number"]),
    ("config.allow_repeats", "yes", ["config.allow_repeats is 'yes'", "a bool"]),
    ("config.speed", 1, ["config.speed is 1", "only the M-BOA options"]),
    ("config.sigma_noise", ..., ["config.sigma_noise is None", "the entry is missing"]),
    ("config", [], ["config is []", "an object with kappa"]),
    ("episode.seconds", math.inf, ["episode.seconds is inf", "seconds > 0"]),
    ("map.path", None, ["map.path is None", "a non-empty string"]),
])
def test_a_bad_value_in_the_session_file_is_one_line(tmp_path, capsys, field, value, words):
    small_map("walker2d", n=6).save(tmp_path / "map")
    session = tmp_path / "s"
    assert run_main(capsys, "start", "--map", tmp_path / "map", "--session", session)[0] == 0
    assert run_main(capsys, "next", "--session", session, "--no-export")[0] == 0
    assert run_main(capsys, "tell", "1.0", "--session", session)[0] == 0
    assert run_main(capsys, "next", "--session", session, "--no-export")[0] == 0
    state = json.loads((session / SESSION_FILE).read_text())
    (session / SESSION_FILE).write_text(json.dumps(_set(state, field, value)))
    before = (session / SESSION_FILE).read_bytes()
    for args in (("status",), ("next", "--no-export"), ("tell", "1.0"), ("undo",)):
        code, _, err = run_main(capsys, *args, "--session", session)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1, (args, err)
        assert lines[0].startswith(f"mmprl-adapt {args[0]}: error: {session / SESSION_FILE}: ")
        assert all(w in lines[0] for w in words), (args, lines[0])
    assert (session / SESSION_FILE).read_bytes() == before


def _files(root):
    """``{path: bytes}`` of every file under ``root`` but the lock (the last pid)."""
    return {p: p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != ".lock"}


def _session_with_one_trial(capsys, map_dir, session):
    """A session on ``map_dir`` with trial 1 exported (torch_export) and told."""
    assert run_main(capsys, "start", "--map", map_dir, "--session", session)[0] == 0
    assert run_main(capsys, "next", "--session", session, "--format", "torch_export")[0] == 0
    assert run_main(capsys, "tell", "1.0", "--session", session)[0] == 0


def test_a_full_disk_during_the_export_is_one_line(tmp_path, capsys, monkeypatch):
    """Everywhere: torch.export.save and the file write fail as on a full disk."""
    import errno

    from mmprl_rl import export

    small_map("walker2d", n=6).save(tmp_path / "map")
    session = tmp_path / "s"
    _session_with_one_trial(capsys, tmp_path / "map", session)
    before = _files(session)
    real_save = torch.export.save

    def full_disk_save(program, f, **kwargs):
        if isinstance(f, str | os.PathLike):  # torch's zip writer on a full disk
            try:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            except OSError:
                raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected "
                                   "pos 64 vs 0") from None
        return real_save(program, f, **kwargs)

    def full_disk_write(path, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(torch.export, "save", full_disk_save)
    monkeypatch.setattr(export, "_write_file", full_disk_write, raising=False)
    for args in (("next", "--session", session, "--format", "torch_export"),
                 ("export-best", "--session", session, "--out", tmp_path / "best",
                  "--format", "torch_export")):
        code, _, err = run_main(capsys, *args)
        lines = err.strip().splitlines()
        assert code == 1 and len(lines) == 1, (args, err)
        assert lines[0].startswith(f"mmprl-adapt {args[0]}: error: ")
        assert "No space left on device" in lines[0] and "as they were" in lines[0]
    assert _files(session) == before and not (tmp_path / "best").exists()


def test_next_on_a_real_full_disk_is_one_line_and_keeps_the_earlier_files(tmp_path, capsys):
    """A 2 MB tmpfs (needs root): before the fix torch.export.save aborted Python (exit
    status 134, ``c10::Error`` thrown from its zip writer's destructor)."""
    small_map("walker2d", n=6).save(tmp_path / "map")
    with tmpfs(tmp_path / "disk", "size=2m") as disk:
        session = disk / "s"
        _session_with_one_trial(capsys, tmp_path / "map", session)
        before = _files(session)
        with contextlib.suppress(OSError), open(disk / "filler", "wb") as filler:
            while True:
                filler.write(b"\0" * 4096)
                filler.flush()
        proc = cli("next", "--session", session, "--format", "torch_export", check=False)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 1 and lines, proc.stderr[-3000:]
        assert lines[-1].startswith("mmprl-adapt next: error: ") and \
            "No space left on device" in lines[-1], proc.stderr[-3000:]
        assert "Traceback" not in proc.stderr and "c10::Error" not in proc.stderr
        assert _files(session) == before
        (disk / "filler").unlink()
        code, shown, _ = run_main(capsys, "next", "--session", session, "--format",
                                  "torch_export")
        assert code == 0 and "trial 2:" in shown
