"""The example user domain ``examples/crawler`` (docs/domains.md, "An example robot"): its
physics and contract, then map, adaptation, report and export through the recipes, run as
subprocesses with ``--plugin`` exactly as a user types them."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from domains.common import UnknownScenarioError, check_domain, contract_problems
from mmprl_rl.plugins import import_plugin

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = "examples/crawler/crawler.py"
"""The ``--plugin`` value of the docs' commands, relative to the repository root."""
PLUGIN_FLAGS = ["--plugin", PLUGIN]
SECOND = 50
"""Control steps in one simulated second (0.02 s a step)."""


@pytest.fixture(scope="module")
def crawler() -> Iterator[ModuleType]:
    """The example's module, imported as ``--plugin`` imports it (which registers it);
    unregistered after this file's tests, so that other tests see the built-in domains."""
    from domains.common import registry

    module = import_plugin(str(ROOT / PLUGIN))
    yield module
    registry.DOMAINS.pop("crawler", None)
    sys.modules.pop(module.__name__, None)


def _rollout(module: ModuleType, scenario: str, steps: int, *, seed: int = 0,
             action=None) -> tuple[np.ndarray, list]:
    """Steps one environment; returns the joint angles after each step and the time steps.
    The default action is a fixed bang-bang pattern that swings every joint."""
    env = module.load(scenario=scenario, random=seed)
    env.reset()
    angles, steps_seen = [], []
    for t in range(steps):
        a = np.sign(np.sin(0.3 * t + np.arange(4))) if action is None else action
        steps_seen.append(env.step(a))
        angles.append(env.physics.joint_angles())
    return np.array(angles), steps_seen


# -- the robot's physics --------------------------------------------------------------------

def test_the_unactuated_crawler_falls_onto_its_feet(crawler):
    env = crawler.load(random=0)
    first = env.reset()
    # It starts in the air: feet 2.5 cm above the floor, none touching it.
    assert env.physics.body_height() == pytest.approx(0.325)
    np.testing.assert_array_equal(first.observation["behavior"], [0.0, 0.0])
    for _ in range(SECOND // 2):
        step = env.step(np.zeros(4))
    # Half a second without torque: gravity has pulled it down onto both feet.
    assert env.physics.body_height() < 0.325 - 0.02
    np.testing.assert_array_equal(step.observation["behavior"], [1.0, 1.0])
    for _ in range(3 * SECOND):
        step = env.step(np.zeros(4))
    # Limp (damped) joints do not hold its weight: the legs fold and the body sinks
    # towards the floor, level; lying there is no failure (discount 1).
    assert env.physics.body_height() < 0.15
    assert abs(env.physics.pitch()) < 0.1
    assert step.discount == 1.0 and not step.last()


def test_a_locked_joint_stays_locked_and_the_others_still_move(crawler):
    intact, _ = _rollout(crawler, "N", 2 * SECOND)
    assert np.abs(intact).max(axis=0).min() > 0.5  # the pattern swings every joint
    for j in range(4):
        locked, _ = _rollout(crawler, f"L{j}", 2 * SECOND)
        reach = np.abs(locked).max(axis=0)
        assert reach[j] < 0.05, (j, reach)  # LOCK_RANGE +-0.01 rad, soft limits
        assert np.delete(reach, j).min() > 0.5, (j, reach)
    # The model edit is what the scenario says it is.
    physics = crawler.Physics.from_xml_string(*crawler.get_model_and_assets("L2"))
    joint = physics.model.name2id("back_hip", "joint")
    np.testing.assert_array_equal(physics.model.jnt_range[joint], crawler.LOCK_RANGE)
    with pytest.raises(UnknownScenarioError, match="L<j>, j in 0..3"):
        crawler.SCENARIOS.parse("L4")


def test_same_seed_same_rollout_and_the_descriptor_is_the_contact_fraction(crawler):
    a, steps_a = _rollout(crawler, "N", SECOND, seed=3)
    b, steps_b = _rollout(crawler, "N", SECOND, seed=3)
    np.testing.assert_array_equal(a, b)
    behavior = np.array([s.observation["behavior"] for s in steps_a])
    assert behavior.shape == (SECOND, 2) and set(np.unique(behavior)) <= {0.0, 1.0}
    np.testing.assert_array_equal(crawler.raw_descriptor(behavior), behavior.mean(axis=0))
    assert crawler.DESCRIPTOR_SPACE.grid_shape == (10, 10)
    np.testing.assert_array_equal(crawler.DESCRIPTOR_SPACE.index([[0.0, 1.0], [0.26, 0.74]]),
                                  [[0, 9], [2, 7]])


def test_the_crawler_follows_the_domain_contract(crawler):
    from torchrl.envs.utils import check_env_specs

    from mmprl_rl.export import observation_layout
    from mmprl_rl.networks import domain_network
    from mmprl_rl.sim.envs import make_env

    assert contract_problems(crawler) == []
    check_domain(crawler, name="crawler")  # raises DomainContractError when broken
    env = crawler.load(random=0)
    network = domain_network("crawler")
    assert env.observation_spec()["observation"].shape == (network.obs_dim,) == (15,)
    assert env.action_spec().shape == (network.action_dim,) == (4,)
    check_env_specs(make_env("crawler", seed=0))
    # export's layout is the domain's own, covering the whole observation
    layout = observation_layout("crawler")
    assert [part["name"] for part in layout] == [p["name"] for p in crawler.OBSERVATION_LAYOUT]
    assert layout[-1]["stop"] == network.obs_dim


# -- map, adaptation, report, export through the recipes -----------------------------------

def _recipe(name: str, *args: str | Path) -> subprocess.CompletedProcess:
    """Runs ``recipes/<name>.py`` from the repository root as a user would."""
    proc = subprocess.run([sys.executable, f"recipes/{name}.py", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def crawler_map(tmp_path_factory) -> tuple[Path, dict]:
    """A smoke map of the crawler (the Walker2D's smoke preset: its two agents and wide
    children) cut to 146 map updates (9 rounds, seconds), and the recipe's JSON summary."""
    run = tmp_path_factory.mktemp("crawler") / "map"
    proc = _recipe("mmprl_walker2d", *PLUGIN_FLAGS, "--domain", "crawler", "--preset",
                   "smoke", "--map-updates", "146", "--no-progress", "--out", run)
    return run, json.loads(proc.stdout)


def test_a_smoke_map_of_the_crawler_has_elites(crawler_map, crawler):
    from mmprl_rl.archive import GridArchive

    run, summary = crawler_map
    assert summary["domain"] == "crawler" and summary["map_updates"] == 146
    assert json.loads((run / "config.json").read_text())["domain"] == "crawler"
    archive = GridArchive.load(run / "map", expected_domain="crawler")
    assert summary["num_elites"] == len(archive) >= 10  # the children spread it
    assert archive.grid_shape == (10, 10)
    assert archive.network_config.actor_hidden == (32, 32)  # the domain's NETWORK
    assert all(math.isfinite(elite.performance) for elite in archive)
    assert summary["best_m"] == max(elite.performance for elite in archive)


def test_adapt_eval_runs_mboa_on_the_crawler_with_a_locked_knee(crawler_map, tmp_path):
    run, _ = crawler_map
    out = tmp_path / "adapt"
    proc = _recipe("adapt_eval", *PLUGIN_FLAGS, "--domain", "crawler", "--map", run,
                   "--preset", "smoke", "--scenario", "L1", "--no-progress", "--out", out)
    assert "L1: trials" in proc.stdout
    config = json.loads((out / "config.json").read_text())
    assert config["domain"] == "crawler" and config["scenarios"] == ["L1"]
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary) == ["L1"]
    assert 1 <= summary["L1"]["trials"]["median"] <= 3  # the smoke preset's cap
    assert math.isfinite(summary["L1"]["post_adaptation"]["median"])
    assert (out / "adaptation.png").stat().st_size > 0


def test_map_report_and_export_of_the_crawler(crawler_map, crawler, tmp_path):
    run, summary = crawler_map
    html = tmp_path / "crawler.html"
    proc = _recipe("map_report", *PLUGIN_FLAGS, "--map", run, "--clips", "0", "--out", html)
    assert json.loads(proc.stdout)["elites"] == summary["num_elites"]
    page = html.read_text()
    assert "front foot on floor" in page and "crawler" in page

    out = tmp_path / "best_policy"
    _recipe("export_policy", *PLUGIN_FLAGS, "--map", run, "--best", "--formats",
            "torch_export", "--out", out)
    policy = json.loads((out / "policy.json").read_text())
    assert policy["domain"] == "crawler"
    assert policy["distance"] == summary["best_m"]
    layout = policy["observation"]["layout"]
    assert [part["name"] for part in layout] == [p["name"] for p in crawler.OBSERVATION_LAYOUT]
    assert layout[3]["clip"] == [-10.0, 10.0] and policy["observation"]["size"] == 15
    assert policy["control_period_s"] == crawler.CONTROL_TIMESTEP
    assert policy["episode_steps"] == crawler.EPISODE_STEPS
    assert policy["action"]["names"] == list(crawler.ACTUATORS)  # the domain's own names
    assert policy["action"]["meaning"] == crawler.ACTION_MEANING
    assert (out / "actor.pt2").stat().st_size > 0
