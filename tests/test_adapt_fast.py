"""The robot-side ``mmprl-adapt`` commands stay light (docs/real_robot.md, "How long a
command takes"): what each command imports, checked structurally in a new process (never
by timing), the status that ``status`` and ``undo`` read from the session file, the next
suggestion that ``next`` reads from it, and ``start --plugin`` remembered by the later
commands."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mmprl_rl.adaptation.session import SESSION_FILE, AdaptationSession, SessionError
from tests.test_adapt_eval import small_map

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "adapt_session.py"
HEAVY = ("torch", "gpytorch", "mujoco", "ray", "tensordict", "torchrl")

# Runs each command line of argv[1] (a JSON list) with session_cli.main in this one new
# process, and prints per command its exit status and the heavy modules imported so far.
_PROBE = """
import json, sys
from mmprl_rl.adaptation.session_cli import main
heavy = json.loads(sys.argv[2])
for args in json.loads(sys.argv[1]):
    try:
        code = main(args)
    except SystemExit as stop:
        code = stop.code
    sys.stdout.flush()
    sys.stderr.write("\\n@@ " + json.dumps({"args": args, "code": code,
                     "heavy": [m for m in heavy if m in sys.modules]}) + "\\n")
"""


def probe(*commands: list) -> list[dict]:
    """``mmprl-adapt`` commands in order, in one new process: for each, its exit status,
    the last line it printed on stderr, and the heavy modules imported after it."""
    argv = [[str(a) for a in c] for c in commands]
    proc = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(argv), json.dumps(HEAVY)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results, lines = [], []
    for line in proc.stderr.splitlines():
        if line.startswith("@@ "):
            results.append({**json.loads(line[3:]),
                            "last": next((x for x in reversed(lines) if x.strip()), "")})
            lines = []
        else:
            lines.append(line)
    assert len(results) == len(argv), proc.stderr[-3000:]
    return results


@pytest.fixture(scope="module")
def walker_map(tmp_path_factory):
    path = tmp_path_factory.mktemp("fast") / "map"
    small_map("walker2d", n=8, seed=3).save(path)
    return path


def test_a_bad_argument_of_every_command_is_refused_before_heavy_imports(walker_map,
                                                                         tmp_path):
    session = tmp_path / "s"
    AdaptationSession.start(walker_map, session)
    s = ["--session", session]
    cases = [
        (["start", "--map", walker_map, "--session", tmp_path / "s2", "--alpha", "2"],
         ["--alpha", "'2'", "(0, 1]"]),
        (["start", "--map", walker_map, "--session", tmp_path / "s2", "--preset", "fast"],
         ["--preset", "'fast'", "ite", "paper"]),
        (["start", "--map", tmp_path / "nomap", "--session", tmp_path / "s2"],
         ["--map", "no map at", "nomap"]),
        (["start", "--map", walker_map, "--session", tmp_path / "s2", "--max-trials", "0"],
         ["--max-trials", "'0'", ">= 1"]),
        (["next", *s, "--formats", "pickle"], ["--formats", "'pickle'", "torch_export"]),
        (["tell", "nan", *s], ["DISTANCE", "'nan'", "finite"]),
        (["tell", "1,73", *s], ["DISTANCE", "'1,73'", "not a number"]),
        (["tell", "1.0", *s], ["no pending suggestion"]),
        (["tell", "173", *s], ["distance 173.0 m", "more than 3 times", "--force"]),
        (["status"], ["--session"]),
        (["undo", *s, "--fast"], ["unrecognized arguments: --fast"]),
        (["undo", *s], ["no trial to undo"]),
        (["export-best", *s], ["--out"]),
        (["status", "--session", tmp_path / "none"], ["holds no adaptation session"]),
        (["next", "--session", tmp_path / "none"], ["holds no adaptation session"]),
        (["status", *s, "--plugin", tmp_path / "nothing.py"], ["--plugin", "does not exist"]),
        (["resume", *s], ["invalid choice: 'resume'"]),
    ]
    for result, (_, words) in zip(probe(*(c for c, _ in cases)), cases, strict=True):
        assert result["code"] == 2, result
        assert result["last"].startswith("mmprl-adapt") and all(
            w in result["last"] for w in words), result
        assert result["heavy"] == [], result  # nothing heavy, up to this command
    assert not (tmp_path / "s2").exists() and not (tmp_path / "none").exists()


def test_status_undo_and_refused_tells_import_no_torch(walker_map, tmp_path):
    session = tmp_path / "s"
    s = ["--session", session]
    AdaptationSession.start(walker_map, session, max_trials=3)
    AdaptationSession(session).next(export=False)
    AdaptationSession(session).tell(0.7)
    AdaptationSession(session).next(export=False)
    before = AdaptationSession(session).status()
    results = probe(["status", *s], ["status", *s, "--json"], ["tell", "1e6", *s],
                    ["undo", *s], ["status", *s], ["next", *s, "--no-export"],
                    ["tell", "0.7", *s])
    assert [r["code"] for r in results] == [0, 0, 2, 0, 0, 0, 0], results
    assert "more than 3 times the map's best" in results[2]["last"]
    for result in results[:-1]:
        assert result["heavy"] == [], result
    # recording a distance conditions the GP on it: torch and GPyTorch, nothing else
    assert results[-1]["heavy"] == ["torch", "gpytorch"]
    after = AdaptationSession(session).status()
    assert after.trials == before.trials and after.best == before.best
    assert (after.max_mean, after.posterior_best_cell) == (before.max_mean,
                                                           before.posterior_best_cell)


def _strip_next(path: Path) -> None:
    """``session.json`` as a session of before the recorded next suggestions wrote it."""
    state = json.loads(path.read_text())
    for summary in [state["prior"], *(t["posterior"] for t in state["trials"])]:
        summary.pop("next")
    path.write_text(json.dumps(state))


def test_next_imports_no_torch_unless_it_exports(walker_map, tmp_path):
    pytest.importorskip("mmprl_rl.export")
    session = tmp_path / "s"
    s = ["--session", session]
    AdaptationSession.start(walker_map, session)
    results = probe(["next", *s, "--no-export"], ["next", *s, "--no-export", "--json"])
    assert [r["code"] for r in results] == [0, 0] and results[-1]["heavy"] == [], results
    AdaptationSession(session).next(formats=("torch_export",))  # the export, once
    AdaptationSession(session).tell(0.3)  # records the suggestion of trial 2 (the GP)
    AdaptationSession(session).next(formats=("torch_export",))
    results = probe(["next", *s, "--formats", "torch_export"],  # the export reused
                    ["next", *s, "--no-export"])
    assert [r["code"] for r in results] == [0, 0] and results[-1]["heavy"] == [], results
    assert "torch_export: " in subprocess.run(
        [sys.executable, str(RECIPE), "next", *map(str, s), "--formats", "torch_export"],
        capture_output=True, text=True, check=True, cwd=ROOT).stdout
    # a session file of before the record: next replays the trials, with the GP
    old = tmp_path / "old"
    AdaptationSession.start(walker_map, old)
    _strip_next(old / SESSION_FILE)
    results = probe(["next", "--session", old, "--no-export"])
    assert results[0]["code"] == 0 and results[0]["heavy"] == ["torch", "gpytorch"]


def test_the_cli_default_formats_are_the_export_modules():
    from mmprl_rl.adaptation import session_cli
    from mmprl_rl.export import DEFAULT_FORMATS, FORMATS

    assert session_cli._EXPORT_FORMATS == tuple(FORMATS) == DEFAULT_FORMATS


def _strip_records(path: Path) -> None:
    """``session.json`` as a session of before the recorded statuses wrote it."""
    state = json.loads(path.read_text())
    state.pop("prior")
    for trial in state["trials"]:
        trial.pop("posterior")
    path.write_text(json.dumps(state))


def test_the_recorded_status_is_the_replayed_one_bit_for_bit(walker_map, tmp_path):
    session = tmp_path / "s"
    AdaptationSession.start(walker_map, session, max_trials=4)
    statuses = [AdaptationSession(session).status()]
    for distance in (0.4, 2.5, -0.1):
        AdaptationSession(session).next(export=False)
        AdaptationSession(session).tell(distance)
        statuses.append(AdaptationSession(session).status())
    AdaptationSession(session).next(export=False)
    statuses.append(AdaptationSession(session).status())  # with a pending suggestion
    copy = tmp_path / "old"
    copy.mkdir()
    (copy / SESSION_FILE).write_bytes((session / SESSION_FILE).read_bytes())
    _strip_records(copy / SESSION_FILE)
    assert AdaptationSession(copy).status() == statuses[-1]  # replayed with the GP
    for _ in range(3):  # undo from the records, undo by replaying: the same again
        removed = AdaptationSession(session).undo()
        assert AdaptationSession(copy).undo() == removed
        assert AdaptationSession(session).status() == AdaptationSession(copy).status()
    assert AdaptationSession(session).status().trials == statuses[0].trials == ()
    assert AdaptationSession(session).next(export=False) == \
        AdaptationSession(copy).next(export=False)


def test_the_recorded_next_suggestion_is_the_replayed_one_bit_for_bit(walker_map,
                                                                      tmp_path):
    """Through tells and undos, what ``next`` reads from the file (the GP's run by ``start``
    or the last ``tell``) is what a replay of the trials suggests, to the last bit."""
    session = tmp_path / "s"
    AdaptationSession.start(walker_map, session, max_trials=4, alpha=None)

    def replayed(number: int) -> object:
        copy = tmp_path / f"old{number}"
        copy.mkdir()
        (copy / SESSION_FILE).write_bytes((session / SESSION_FILE).read_bytes())
        _strip_next(copy / SESSION_FILE)
        return AdaptationSession(copy).next(export=False)  # the replay, with the GP

    steps = ["tell 0.4", "tell 2.5", "undo", "tell 1.0", "tell -0.1", "undo", "undo",
             "tell 0.7", "tell 0.2", "tell 0.9"]
    seen = []
    for number, step in enumerate(steps):
        state = json.loads((session / SESSION_FILE).read_text())
        if state["pending"] is None:  # the recorded one: the replay's, bit for bit
            expected = replayed(number)
            assert AdaptationSession(session).next(export=False) == expected, step
            seen.append(expected.cell)
        else:  # undo made the trial it took back pending again: that of the state
            expected = replayed(number)
            assert AdaptationSession(session).status().pending == expected, step
        if step == "undo":
            AdaptationSession(session).undo()
        else:
            AdaptationSession(session).tell(float(step.split()[1]))
    assert len(set(seen)) > 2  # it walked through different cells
    state = json.loads((session / SESSION_FILE).read_text())
    assert len(state["trials"]) == 4 and state["trials"][-1]["posterior"]["next"] is None
    with pytest.raises(SessionError, match="M-BOA has stopped after 4 trials"):
        AdaptationSession(session).next(export=False)


@pytest.mark.parametrize(("edit", "words"), [
    (("next", "cell"), "M-BOA suggests cell"),
    (("next", "std"), "M-BOA's suggestion for trial 2 has std"),
    (("pending", "std"), "pending.std is 7.0, allowed: "),
    (("max_mean",), "M-BOA after trial 1 expects"),
])
def test_an_edited_record_is_refused_in_one_line(walker_map, tmp_path, capsys, edit,
                                                 words):
    """An edited next suggestion is handed out by ``next`` (which does not run the GP)
    and refused by the replay of the recording ``tell``; a pending one that differs from
    the record is refused by every command."""
    from tests.test_adapt_session import run_main

    session = tmp_path / "s"
    AdaptationSession.start(walker_map, session)
    AdaptationSession(session).next(export=False)
    AdaptationSession(session).tell(0.5)
    state = json.loads((session / SESSION_FILE).read_text())
    posterior = state["trials"][0]["posterior"]
    if edit[0] == "pending":
        AdaptationSession(session).next(export=False)
        state = json.loads((session / SESSION_FILE).read_text())
        state["pending"]["std"] = 7.0
    elif edit == ("next", "cell"):
        posterior["next"]["cell"] = state["trials"][0]["cell"]
    elif edit == ("next", "std"):
        posterior["next"]["std"] = 7.0
    else:
        posterior["max_mean"] = 99.0
    (session / SESSION_FILE).write_text(json.dumps(state))
    if edit[0] != "pending":
        assert run_main(capsys, "next", "--session", session, "--no-export")[0] == 0
    before = (session / SESSION_FILE).read_bytes()
    code, _, err = run_main(capsys, "tell", "1.0", "--session", session)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and words in lines[0], err
    assert "(the file was edited" in lines[0]
    assert (session / SESSION_FILE).read_bytes() == before


def test_a_bad_value_in_a_record_is_one_line(walker_map, tmp_path, capsys):
    from tests.test_adapt_session import run_main

    session = tmp_path / "s"
    AdaptationSession.start(walker_map, session)
    AdaptationSession(session).next(export=False)
    AdaptationSession(session).tell(0.5)
    good = (session / SESSION_FILE).read_text()
    for field, value, shown in [
        ("posterior_best_std", float("nan"), "posterior_best_std is nan, allowed: a finite "
                                             "real number"),
        ("next", None, "next is None, allowed: an object with trial, cell"),
        ("next.predicted", float("inf"), "next.predicted is inf, allowed: a finite real "
                                         "number"),
        ("next.trial", 1, "next.trial is 1, allowed: 2 (trials are numbered"),
    ]:
        state = json.loads(good)
        node = state["trials"][0]["posterior"]
        *parents, last = field.split(".")
        for key in parents:
            node = node[key]
        node[last] = value
        (session / SESSION_FILE).write_text(json.dumps(state))
        for command in ("status", "next"):
            code, _, err = run_main(capsys, command, "--session", session, "--no-export"
                                    if command == "next" else "--json")
            assert code == 2 and len(err.splitlines()) == 1, err
            assert f"trials[0].posterior.{shown}" in err, err
            assert err.strip().endswith("restore that value, or start a new session)"), err


# -- start --plugin is remembered ----------------------------------------------------------

PLUGIN = """\
# tests/test_cli_flags.py's plugin, with the control period (start prints a trial's length)
import sys

from domains.common import register_domain
from domains.walker2d import (CONTROL_TIMESTEP, DESCRIPTOR_SPACE, EPISODE_STEPS, NETWORK,
                              SCENARIOS, SUITE, load, raw_descriptor)

register_domain("my_walker", sys.modules[__name__])
"""


def cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, str(RECIPE), *map(str, args)],
                          capture_output=True, text=True, timeout=300, cwd=cwd)


def test_start_plugin_is_remembered_and_a_given_one_replaces_it(tmp_path):
    pytest.importorskip("mmprl_rl.export")
    from domains.common import registry
    from mmprl_rl.plugins import import_plugin

    plugin = tmp_path / "my_walker.py"
    plugin.write_text(PLUGIN)
    try:
        import_plugin(str(plugin))
        small_map("my_walker", n=5).save(tmp_path / "map")
    finally:
        registry.DOMAINS.pop("my_walker", None)
        sys.modules.pop("mmprl_plugin_my_walker", None)
    session = tmp_path / "s"
    # a relative plugin path, from the directory it is in: recorded as an absolute path
    start = cli("start", "--map", tmp_path / "map", "--session", session, "--plugin",
                "my_walker.py", cwd=tmp_path)
    assert start.returncode == 0, start.stderr[-2000:]
    assert "one trial runs 8 s" in start.stdout  # the plugin's domain was imported
    assert json.loads((session / SESSION_FILE).read_text())["plugins"] == [str(plugin)]
    assert AdaptationSession(session).plugins == (str(plugin),)
    shown = cli("next", "--session", session, "--formats", "torch_export")
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert "torch_export: " in shown.stdout
    assert cli("tell", "1.0", "--session", session).returncode == 0
    best = cli("export-best", "--session", session, "--out", tmp_path / "best", "--formats",
               "torch_export")
    assert best.returncode == 0, best.stderr[-2000:]
    assert json.loads((tmp_path / "best" / "policy.json").read_text())["domain"] == \
        "my_walker"
    # the recorded file moved: one line naming it; a --plugin given replaces the recorded
    moved = tmp_path / "plugins" / "my_walker.py"
    moved.parent.mkdir()
    plugin.rename(moved)
    refused = cli("export-best", "--session", session, "--out", tmp_path / "best")
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines()[-1] == (
        f"mmprl-adapt export-best: error: --plugin {str(plugin)!r}: plugin file "
        f"{str(plugin)!r} does not exist")
    again = cli("export-best", "--session", session, "--out", tmp_path / "best", "--formats",
                "torch_export", "--plugin", moved)
    assert again.returncode == 0, again.stderr[-2000:]
