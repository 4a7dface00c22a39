"""The examples of examples/ at their smoke budget, each checked on what it shows."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains.common import UnknownScenarioError
from mmprl_rl.archive import GridArchive
from mmprl_rl.networks import actor_from_params, critic_from_params, domain_network
from mmprl_rl.sim.envs import make_dm_env
from tests.small_runs import AGENTS_ONLY

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load_example(name: str) -> ModuleType:
    """Imports examples/<name>.py by path (the examples are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


# -- 1. a user's own TorchRL TD3 loop on the damaged walker (L3) -----------------------------
def test_own_torchrl_td3_loop_trains_on_the_damaged_walker():
    example = load_example("own_torchrl_loop_td3")
    args = example.SMOKE
    result = example.main(args)

    # The env is the damaged robot: joint 3's control range and, from the physics, its
    # torque: the policy commands up to ~1 on joint 3, the motor gives at most
    # 0.01 * gear = 1 N m there while the intact joints reach tens of N m.
    ctrlrange = result["ctrlrange"]
    np.testing.assert_allclose(ctrlrange[3], [-0.01, 0.01])
    np.testing.assert_allclose(np.delete(ctrlrange, 3, axis=0), [[-1.0, 1.0]] * 5)
    assert result["max_abs_command"][3] > 0.5
    assert result["max_abs_torque"][3] <= 0.01 * result["gear"][3] + 1e-9
    assert np.delete(result["max_abs_torque"], 3).max() > 10.0

    # TD3 ran as configured: every batch after the random warm-up gave its block of
    # updates, and the critic's TD loss fell as it fitted the replay data.
    trained_batches = (args.total_frames - args.init_random_frames) // args.frames_per_batch + 1
    assert result["updates"] == trained_batches * args.updates_per_batch
    losses = [row["loss_qvalue"] for row in result["history"]]
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.7 * losses[0], losses
    assert result["eval_steps"] >= 1 and np.isfinite(result["eval_distance"])


# -- 2. map creation whose mutation operator is TorchRL's TD3 -------------------------------
def test_map_creation_with_a_td3_backend(tmp_path):
    example = load_example("map_creation_with_td3")
    result = example.main(smoke=True, out=tmp_path)
    config, backend, archive = result["config"], result["backend"], result["map"]

    with open(tmp_path / "metrics.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert int(rows[-1]["map_updates"]) == config.loop.total_map_updates == result["map_updates"]
    assert any(int(r["switched"]) > 0 for r in rows)  # agents restarted from elites
    assert json.loads((tmp_path / "td3.json").read_text())["policy_delay"] == 2

    # The saved map holds elites with actor AND critic snapshots that load into the
    # paper's networks and run.
    assert len(archive) >= 1 and len(archive) == len(result["archive"])
    obs = torch.zeros(1, domain_network("walker2d").obs_dim)
    for elite in archive:
        assert set(elite.snapshot.keys()) == {"actor", "critic"}
        action = actor_from_params(archive.network_config, elite.snapshot["actor"])(
            observation=obs)
        assert action.abs().max() <= 1.0
        q = critic_from_params(archive.network_config, elite.snapshot["critic"])(
            observation=obs, action=action)
        assert torch.isfinite(q).all()
    assert all(agent.updates > 0 for agent in backend.agents)

    # Restarting from an elite: actor and Q1 from it, the agent's own Q2, targets reset.
    agent = backend.agents[0]
    snapshot = archive.best().snapshot
    q2_before = agent.loss.qvalue_network_params[1].detach().clone()
    agent.load_snapshot(snapshot)
    params = agent.loss
    assert (params.qvalue_network_params[0].detach() == snapshot["critic"]).all()
    assert (params.qvalue_network_params[1].detach() == q2_before).all()
    assert (params.actor_network_params.detach() == snapshot["actor"]).all()
    assert (params.target_qvalue_network_params == params.qvalue_network_params.detach()).all()
    assert (params.target_actor_network_params == snapshot["actor"]).all()

    # Checkpoint state restores every agent's networks into a fresh backend.
    fresh = example.TD3Backend(config, result["settings"])
    try:
        assert not (fresh.agents[0].snapshot() == agent.snapshot()).all()
        fresh.load_state_dict(backend.state_dict(include_replay=True))
        for a, b in zip(fresh.agents, backend.agents, strict=True):
            assert (a.snapshot() == b.snapshot()).all()
            assert len(a.buffer) == len(b.buffer)
    finally:
        fresh.close()


# -- 3. M-BOA ask/tell on a map from disk -------------------------------------------------------
def test_mboa_ask_tell_recovers_from_damage_on_a_saved_map(tmp_path):
    example = load_example("mboa_ask_tell")
    result = example.main(smoke=True, workdir=tmp_path)  # synthetic map and damaged robot
    assert result["map_path"] == tmp_path / "map"
    mboa, archive = result["mboa"], result["archive"]
    history = mboa.history
    cfg = mboa.config

    assert result["robot"] == "synthetic"
    assert mboa.done and mboa.stop_reason in ("alpha", "max_trials")
    if mboa.stop_reason == "alpha":
        assert mboa.best.performance >= cfg.alpha * history[-1].max_mean
    else:
        assert mboa.num_trials == cfg.max_trials
    assert all(o.best_performance < cfg.alpha * o.max_mean for o in history[:-1])
    # The answer is a cell of the map, the best trial, and the first trial was the map's best.
    assert result["best_cell"] in archive
    assert mboa.best.performance == max(o.performance for o in history)
    assert result["suggestions"][0].id == archive.best().cell
    # The damage crippled the map's best region; adaptation found something much better.
    assert mboa.best.performance > history[0].performance + 5.0


def test_mboa_ask_tell_with_the_simulated_damaged_robot(tmp_path):
    example = load_example("mboa_ask_tell")
    map_path = example.write_synthetic_map(tmp_path / "map", num_elites=30)
    result = example.main(map_path=map_path, robot="sim", scenario="L3", max_trials=3,
                          smoke=True)
    mboa = result["mboa"]
    assert mboa.done and 1 <= mboa.num_trials <= 3
    assert result["best_cell"] in result["archive"]
    # The measurements come from the simulation (untrained actors: well under a metre),
    # not from the map's synthetic performances (around 20 m at the best).
    assert all(abs(o.performance) < 2.0 for o in mboa.history)
    assert mboa.history[0].mean > 5.0


# -- 4. a user-registered scenario used by adapt_eval ------------------------------------------
def test_custom_scenario_registered_from_outside_runs_through_adapt_eval(tmp_path,
                                                                         monkeypatch):
    from domains.walker2d import SCENARIOS

    # The registry is process-wide: give the example a copy of the form list that is put
    # back after this test, so that no other test of this worker sees F<p>.
    monkeypatch.setattr(SCENARIOS, "_forms", list(SCENARIOS._forms))
    example = load_example("custom_scenario")
    load_example("custom_scenario")  # registering again (a second import) is harmless

    scenario = SCENARIOS.parse("F10")
    assert scenario.kind == "foot_friction" and scenario.params["factor"] == pytest.approx(0.1)
    with pytest.raises(UnknownScenarioError, match=r"F<p>"):
        SCENARIOS.parse("F0")

    # The physics: feet at 1% of 1.9, every other geom as in N, and the feet's contacts
    # really use 0.019 (the priority edit; MuJoCo would otherwise take the floor's 0.7).
    intact, slippery = (make_dm_env("walker2d", scenario=s, seed=0) for s in ("N", "F1"))
    feet = [slippery.physics.model.name2id(g, "geom") for g in example.FEET]
    friction_n = intact.physics.model.geom_friction[:, 0]
    friction_f = slippery.physics.model.geom_friction[:, 0]
    np.testing.assert_allclose(friction_f[feet], 0.019)
    np.testing.assert_array_equal(np.delete(friction_f, feet), np.delete(friction_n, feet))
    contact_friction = set()
    slippery.reset()
    rng = np.random.default_rng(0)
    for _ in range(40):
        slippery.step(rng.uniform(-1, 1, 6))
        data = slippery.physics.data
        for c in data.contact[: data.ncon]:
            if c.geom1 in feet or c.geom2 in feet:
                contact_friction.add(round(float(c.friction[0]), 6))
    assert contact_friction == {0.019}

    result = example.main(smoke=True, out=tmp_path)
    archive = result["archive"]
    record = result["records"]["F10"][0]
    assert record.scenario == "F10" and 1 <= record.trials <= 3
    assert record.best_cell in archive
    # The recipe ran the new scenario too and wrote its results under that name.
    assert list(result["summary"]) == ["F10"]
    with open(result["recipe_out"] / "runs.csv", newline="") as handle:
        assert {row["scenario"] for row in csv.DictReader(handle)} == {"F10"}
    # The map the example built holds the paper's Walker2D networks.
    assert archive.network_config == domain_network("walker2d")


# -- 5. a new emitter in one file: Iso+LineDD ---------------------------------------------------
def test_custom_emitter_runs_beside_the_agents_and_through_the_recipe(tmp_path, capsys):
    from mmprl_rl.cli import main as recipe
    from mmprl_rl.qd import EmitterGroup, QDLoop, RunConfig

    example = load_example("custom_emitter")
    # The operator: with no Gaussian step every weight of a child is one of its parents'.
    torch.manual_seed(0)
    x = torch.stack([torch.nn.Linear(30, 20).state_dict()["weight"] for _ in range(5)])
    y = torch.stack([torch.nn.Linear(30, 20).state_dict()["weight"] for _ in range(5)])
    parents = [TensorDict({"w": t}, batch_size=[5]) for t in (x, y)]
    child = example.uniform_crossover(*parents, [("w",)], sigma=0.0,
                                      generator=torch.Generator().manual_seed(1))["w"]
    from_x, from_y = child == x, child == y
    assert bool((from_x | from_y).all())
    assert 0.4 < float(from_y.float().mean()) < 0.6  # half from each parent
    noisy = example.uniform_crossover(*parents, [("w",)], sigma=0.1,
                                      generator=torch.Generator().manual_seed(1))["w"]
    assert not bool(((noisy == x) | (noisy == y)).any())

    # The loop runs it beside MMPRL's two smoke agents: their candidates, then 3 children.
    loop = example.main(smoke=True, out=tmp_path / "beside")
    assert isinstance(loop.emitter, EmitterGroup)
    rows = list(csv.DictReader(open(tmp_path / "beside" / "candidates.csv", newline="")))
    assert [int(r["agent_id"]) for r in rows if r["round"] == "2"] == [0, 1, -1, -1, -1]

    # The MMPRL recipe takes it with --plugin; the run resumes exactly from its checkpoint.
    plugin = str(EXAMPLES / "custom_emitter.py")
    args = ["--plugin", plugin, "--preset", "smoke", "--no-progress", *AGENTS_ONLY,
            "--map-updates", "12",
            "--set", "side_emitters.crossover.kind=crossover",
            "--set", "side_emitters.crossover.offspring=2", "--set", "loop.checkpoint_every=2"]
    assert recipe("mmprl", [*args, "--out", str(tmp_path / "whole")], domain="walker2d") == 0
    saved = json.loads((tmp_path / "whole" / "config.json").read_text())
    assert saved["side_emitters"]["crossover"]["kind"] == "crossover"
    part = QDLoop(RunConfig.from_dict(saved), out_dir=tmp_path / "part", tensorboard=False)
    for _ in range(3):
        part.step()
    part.checkpoint()
    part.emitter.close()
    assert recipe("mmprl", ["--plugin", plugin, "--out", str(tmp_path / "part"),
                            "--resume", "--no-progress"], domain="walker2d") == 0
    whole, resumed = (GridArchive.load(tmp_path / d / "map") for d in ("whole", "part"))
    assert [e.performance for e in whole] == [e.performance for e in resumed]
    capsys.readouterr()
