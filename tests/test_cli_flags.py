"""The command lines are alike across tools: the same flag names, list values written either
way, help for every flag, ``--map`` as a run directory or its ``map/``, and ``--domain`` with
``--plugin`` in every recipe that runs a domain (:mod:`mmprl_rl.cli_flags`)."""

import argparse
import json
import sys

import pytest

from tests.recipes import RECIPES, load_recipe

# -- every parser, built in this process ---------------------------------------------------


def _parsers() -> dict[str, argparse.ArgumentParser]:
    """Every command line's parser, by the recipe or console script that has it."""
    from mmprl_rl import cli, map_cli
    from mmprl_rl.adaptation import eval_cli, session_cli

    method = map_cli._method_parser()
    return {
        "mmprl-map": cli.build_parser("mmprl", parents=[method]),
        "mmprl_walker2d": cli.build_parser("mmprl", domain="walker2d"),
        "mmprl_hexapod": cli.build_parser("mmprl", domain="hexapod"),
        "map_elites_walker2d": cli.build_parser("map_elites", domain="walker2d"),
        "ddpg_baselines": cli.build_parser("ddpg"),
        "ddpg_baselines --evaluate": load_recipe("ddpg_baselines").build_evaluate_parser(),
        "adapt_eval": eval_cli.build_parser(),
        "adapt_session": session_cli.build_parser(),
        **{name: load_recipe(name).build_parser()
           for name in ("compare_map_creation", "export_policy", "map_report",
                        "remeasure_map", "render_policy")},
    }


# The recipe files that are one of the parsers above under another name.
_SAME_PROGRAM = {"adapt_eval", "adapt_session", "mmprl_walker2d", "mmprl_hexapod",
                 "map_elites_walker2d", "ddpg_baselines"}


def _options(parser: argparse.ArgumentParser, name: str):
    """``(command, action)`` of every option of ``parser`` and of its subcommands."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, child in action.choices.items():
                yield from _options(child, f"{name} {sub}")
        elif action.dest != "help":
            yield name, action


def _without_help(parsers: dict[str, argparse.ArgumentParser]) -> list[str]:
    return [f"{name}: {'/'.join(action.option_strings) or action.dest}"
            for name, parser in parsers.items() for name, action in _options(parser, name)
            if not (action.help or "").strip()]


def test_every_recipe_is_covered():
    files = {path.stem for path in RECIPES.glob("*.py")}
    assert files <= set(_parsers()) | _SAME_PROGRAM, "a new recipe: add its parser above"


def test_every_flag_of_every_tool_has_help():
    parsers = _parsers()
    assert _without_help(parsers) == []
    # the check sees a flag without help (as one that lost it would be)
    broken = parsers["render_policy"]
    next(a for a in broken._actions if "--width" in a.option_strings).help = None
    assert _without_help(parsers) == ["render_policy: --width"]


# -- list values ---------------------------------------------------------------------------

def _list_parser(**options) -> argparse.ArgumentParser:
    from mmprl_rl.cli_flags import ListAction

    parser = argparse.ArgumentParser(prog="tool")
    parser.add_argument("--values", action=ListAction, **{"default": None, **options})
    parser.add_argument("--other", default=None)
    return parser


@pytest.mark.parametrize("argv", [["L3", "L5", "H20"], ["L3,L5,H20"], ["L3,", "L5", "H20"],
                                  ["L3", "L5,H20"], ["L3, L5,H20"], ["L3 L5 H20"]])
def test_a_list_flag_takes_spaces_commas_or_both(argv):
    args = _list_parser().parse_args(["--values", *argv, "--other", "x"])
    assert args.values == ["L3", "L5", "H20"] and args.other == "x"


def test_a_list_flag_converts_checks_and_repeats():
    assert _list_parser(item=int).parse_args(["--values", "1,2", "3"]).values == [1, 2, 3]
    repeated = ["--values", "a", "--values", "b,c"]
    assert _list_parser().parse_args(repeated).values == ["a", "b", "c"]
    assert _list_parser(extend=False).parse_args(repeated).values == ["b", "c"]
    default = ["x"]
    assert _list_parser(default=default).parse_args([]).values is default
    assert _list_parser(default=default).parse_args(["--values", "y"]).values == ["y"]


@pytest.mark.parametrize(("options", "argv", "expected"), [
    ({"item": int, "what": "integers", "example": "1,2"}, ["1,x"],
     "--values '1,x': must be comma-separated integers (or space-separated), e.g. 1,2"),
    ({"allowed": ("onnx", "torch_export")}, ["onnx,tflite"],
     "--values 'tflite': not allowed; choose from onnx, torch_export (comma- or "
     "space-separated)"),
    ({}, [","], "--values ',': expected at least one value"),
])
def test_a_list_flag_refuses_a_bad_value_in_one_line(capsys, options, argv, expected):
    with pytest.raises(SystemExit) as info:
        _list_parser(**options).parse_args(["--values", *argv])
    assert info.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == f"tool: error: {expected}"


def test_every_list_flag_of_the_tools_takes_both_forms():
    from mmprl_rl.cli_flags import ListAction

    parsers = _parsers()
    listed = {(name, action.option_strings[0]) for name, action in
              ((n, a) for p_name, p in parsers.items() for n, a in _options(p, p_name))
              if isinstance(action, ListAction)}
    assert listed == {("adapt_eval", "--scenario"), ("ddpg_baselines --evaluate", "--scenario"),
                      ("export_policy", "--cell"), ("export_policy", "--formats"),
                      ("adapt_session next", "--formats"),
                      ("adapt_session export-best", "--formats"),
                      ("map_report", "--x-dims"), ("map_report", "--y-dims"),
                      ("render_policy", "--cell")}
    assert parsers["adapt_eval"].parse_args(["--scenario", "L3,H20", "S-10"]).scenario == [
        "L3", "H20", "S-10"]
    render = parsers["render_policy"]
    assert render.parse_args(["--cell", "2", "1,0"]).cell == [2, 1, 0]
    report = parsers["map_report"]
    assert report.parse_args(["--map", "m", "--x-dims", "0 2,4"]).x_dims == [0, 2, 4]


# -- the same names --------------------------------------------------------------------------

def test_formats_is_one_flag_everywhere_with_format_as_its_alias():
    parsers = _parsers()
    session = parsers["adapt_session"]
    flags = []
    for name, action in (pair for p_name, p in parsers.items() for pair in _options(p, p_name)):
        if "--formats" in action.option_strings or "--format" in action.option_strings:
            flags.append((name, tuple(action.option_strings), action.allowed, action.nargs))
    assert [name for name, *_ in flags] == ["adapt_session next", "adapt_session export-best",
                                           "export_policy"]
    assert {tuple(rest) for _, *rest in flags} == {(("--formats", "--format"),
                                                    ("torch_export", "onnx"), "+")}
    for flag in ("--format", "--formats"):
        args = session.parse_args(["next", "--session", "s", flag, "onnx", "torch_export"])
        assert args.formats == ["onnx", "torch_export"]
    args = session.parse_args(["next", "--session", "s", "--format", "onnx", "--format",
                               "torch_export"])  # repeatable, as before
    assert args.formats == ["onnx", "torch_export"]
    assert session.parse_args(["next", "--session", "s"]).formats is None  # all
    export = parsers["export_policy"]
    base = ["--map", "m", "--best", "--out", "o"]
    assert export.parse_args(base).formats == ["torch_export", "onnx"]
    assert export.parse_args([*base, "--format", "onnx"]).formats == ["onnx"]


def test_adapt_eval_presets_are_named_as_the_map_recipes_with_default_an_alias():
    from mmprl_rl.adaptation import eval_cli
    from mmprl_rl.adaptation.experiments import ADAPT_EVAL_PRESETS
    from mmprl_rl.presets import PRESETS

    parser = eval_cli.build_parser()
    map_names = {name for by_domain in PRESETS["mmprl"].values() for name in by_domain}
    assert set(eval_cli.PRESETS) <= map_names
    assert set(eval_cli.PRESETS.values()) == set(ADAPT_EVAL_PRESETS)
    assert parser.parse_args([]).preset == "demo"
    assert parser.parse_args(["--preset", "default"]).preset == "demo"
    assert parser.parse_args(["--preset", "smoke"]).preset == "smoke"
    assert "'default' is an alias" in " ".join(parser.format_help().split())
    assert eval_cli.parse_args(["--preset", "default", "--runs", "2"]).preset == "demo"


# -- --map: a run directory or its map/ --------------------------------------------------------

@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run directory holding a small Walker2D map as ``map/``."""
    from tests.test_adapt_eval import small_map

    run = tmp_path_factory.mktemp("run")
    small_map("walker2d").save(run / "map")
    return run


@pytest.mark.parametrize("form", ["run", "map"])
def test_export_policy_takes_a_run_directory_or_its_map(run_dir, tmp_path, capsys, form):
    given = run_dir if form == "run" else run_dir / "map"
    out = tmp_path / "best"
    assert load_recipe("export_policy").main(["--map", str(given), "--best", "--out",
                                              str(out), "--formats", "torch_export"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["map"] == str(run_dir / "map")
    assert sorted(p.name for p in out.iterdir()) == ["actor.pt2", "policy.json"]


@pytest.mark.parametrize("form", ["run", "map"])
def test_mmprl_adapt_start_takes_a_run_directory_or_its_map(run_dir, tmp_path, capsys, form):
    from mmprl_rl.adaptation import session_cli

    given = run_dir if form == "run" else run_dir / "map"
    session = tmp_path / "session"
    assert session_cli.main(["start", "--map", str(given), "--session", str(session),
                             "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["map_path"] == str((run_dir / "map").resolve())


def test_remeasure_map_takes_a_run_directory(run_dir, tmp_path, capsys):
    remeasure = load_recipe("remeasure_map")
    assert remeasure.main(["--map", str(run_dir), "--out", str(tmp_path / "fixed"), "--top",
                           "1", "--episodes", "1", "--batch", "1", "--no-reevaluate"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads(printed[printed.index("{"):])
    assert summary["map"] == str(tmp_path / "fixed" / "map") and summary["elites"] == 12


# -- --domain and --plugin -----------------------------------------------------------------------

PLUGIN = """\
import sys

from domains.common import register_domain
from domains.walker2d import (DESCRIPTOR_SPACE, EPISODE_STEPS, NETWORK, SCENARIOS, SUITE,
                              load, raw_descriptor)

register_domain("my_walker", sys.modules[__name__])
"""


@pytest.fixture
def plugin(tmp_path):
    """A plugin file that registers the Walker2D again as the domain ``my_walker``."""
    from domains.common import registry

    path = tmp_path / "my_walker.py"
    path.write_text(PLUGIN)
    yield str(path)
    registry.DOMAINS.pop("my_walker", None)
    sys.modules.pop("mmprl_plugin_my_walker", None)


def _refused(capsys, run, argv) -> str:
    with pytest.raises(SystemExit) as info:
        run(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err.strip().splitlines()[-1].partition(": error: ")[2]


UNKNOWN = "argument --domain: 'my_robot' is unknown; allowed: ['hexapod', 'walker2d'] (or a " \
          "domain a --plugin registers)"


def test_every_recipe_that_runs_a_domain_refuses_an_unknown_one_in_one_line(capsys, tmp_path):
    from mmprl_rl import cli, map_cli
    from mmprl_rl.adaptation import eval_cli

    out = ["--out", str(tmp_path / "out"), "--preset", "smoke"]
    runs = {"mmprl-map": map_cli.main,
            "mmprl_walker2d": lambda argv: map_cli.main(argv, method="mmprl",
                                                        domain="walker2d"),
            "map_elites_walker2d": lambda argv: cli.main("map_elites", argv,
                                                         domain="walker2d"),
            "ddpg_baselines": load_recipe("ddpg_baselines").main,
            "adapt_eval": eval_cli.main}
    for name, run in runs.items():
        assert _refused(capsys, run, ["--domain", "my_robot", *out]) == UNKNOWN, name
    compare = load_recipe("compare_map_creation").main
    assert _refused(capsys, compare, ["--run", "--domain", "my_robot", "--out",
                                      str(tmp_path / "cmp")]) == UNKNOWN
    assert not (tmp_path / "out").exists()
    assert "--plugin 'nothing.py': plugin file 'nothing.py' does not exist" == _refused(
        capsys, map_cli.main, ["--plugin", "nothing.py", *out])


def test_a_plugins_domain_gets_the_walker2d_presets(plugin):
    from mmprl_rl.cli import build_parser, domain_preset, resolve_config
    from mmprl_rl.cli_flags import import_plugins
    from mmprl_rl.presets import preset

    parser = build_parser("ddpg")
    args = parser.parse_args(["--plugin", plugin, "--domain", "my_walker", "--preset", "smoke",
                              "--set", "loop.total_map_updates=3"])
    import_plugins(parser, args.plugin)
    config = resolve_config("ddpg", args.domain, args)
    assert config.domain == "my_walker" and config.loop.total_map_updates == 3
    walker = preset("ddpg", "walker2d", "smoke")
    assert config.emitter == walker.emitter
    assert domain_preset("mmprl", "hexapod", "demo") == preset("mmprl", "hexapod", "demo")


def test_ddpg_baselines_trains_on_a_plugins_domain(plugin, tmp_path, capsys):
    out = tmp_path / "ddpg"
    assert load_recipe("ddpg_baselines").main([
        "--plugin", plugin, "--domain", "my_walker", "--preset", "smoke", "--no-progress",
        "--backend", "local", "--map-updates", "2", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["method"] == "ddpg"
    assert json.loads((out / "config.json").read_text())["domain"] == "my_walker"


def test_adapt_eval_runs_a_plugins_domain(plugin, tmp_path, capsys):
    from mmprl_rl.adaptation import eval_cli
    from mmprl_rl.plugins import import_plugin
    from tests.test_adapt_eval import small_map

    import_plugin(plugin)  # the map is saved before the command line imports it again
    archive = small_map("my_walker")
    archive.save(tmp_path / "run" / "map")
    assert eval_cli.main(["--plugin", plugin, "--domain", "my_walker", "--map",
                          str(tmp_path / "run"), "--preset", "smoke", "--scenario", "N,L3",
                          "--no-progress", "--out", str(tmp_path / "adapt")]) == 0
    summary = json.loads((tmp_path / "adapt" / "summary.json").read_text())
    assert sorted(summary) == ["L3", "N"]
