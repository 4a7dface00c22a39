"""The console scripts (pyproject's ``[project.scripts]``) and the recipes that call them:
each script names a callable, ``mmprl-map`` hands its method and domain to
``mmprl_rl.cli.main``, and the map recipes are that one command line with the domain fixed."""

import importlib
import runpy
import sys
import tomllib

import pytest

from tests.recipes import RECIPES, ROOT


def test_every_console_script_names_a_callable():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"mmprl-map", "mmprl-adapt-eval", "mmprl-adapt"} <= set(scripts)
    for name, target in scripts.items():
        module, _, attr = target.partition(":")
        assert callable(getattr(importlib.import_module(module), attr)), name


@pytest.fixture
def calls(monkeypatch):
    """The arguments ``mmprl_rl.cli.main`` is called with (it runs nothing)."""
    seen = []

    def fake(method, argv=None, *, domain=None, parents=()):
        seen.append((method, argv, domain, [p.parse_known_args(argv or [])[0].method
                                            for p in parents]))
        return 0

    monkeypatch.setattr("mmprl_rl.cli.main", fake)
    return seen


def test_mmprl_map_takes_the_method_from_its_flag(calls):
    from mmprl_rl.map_cli import main

    assert main(["--domain", "hexapod", "--preset", "smoke"]) == 0
    assert main(["--method", "map_elites", "--seed", "3"]) == 0
    assert main(["--seed", "1"], method="ddpg", domain="walker2d") == 0
    assert calls == [("mmprl", ["--domain", "hexapod", "--preset", "smoke"], None, ["mmprl"]),
                     ("map_elites", ["--method", "map_elites", "--seed", "3"], None,
                      ["map_elites"]),
                     ("ddpg", ["--seed", "1"], "walker2d", [])]


def test_mmprl_map_refuses_an_unknown_method_in_one_line(capsys):
    from mmprl_rl.map_cli import main

    with pytest.raises(SystemExit) as info:
        main(["--method", "cma_me"])
    assert info.value.code == 2
    assert "argument --method: invalid choice: 'cma_me'" in capsys.readouterr().err


@pytest.mark.parametrize("domain", ["walker2d", "hexapod"])
def test_a_map_recipe_is_mmprl_map_with_its_domain(calls, monkeypatch, domain):
    monkeypatch.setattr(sys, "argv", [f"mmprl_{domain}.py", "--preset", "smoke"])
    with pytest.raises(SystemExit) as info:
        runpy.run_path(str(RECIPES / f"mmprl_{domain}.py"), run_name="__main__")
    assert info.value.code == 0
    assert calls == [("mmprl", None, domain, [])]


def test_each_robots_recipe_gives_its_own_preset_run_times():
    from mmprl_rl.cli import build_parser

    walker = " ".join(build_parser("mmprl", domain="walker2d").format_help().split())
    hexapod = " ".join(build_parser("mmprl", domain="hexapod").format_help().split())
    assert "about 30 minutes; long: about 2 hours (walker2d" in walker
    assert "about 35 minutes; long: about 2.5 hours (hexapod" in hexapod
