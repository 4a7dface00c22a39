"""A diverged simulation or agent does not end a run: it ends an episode as a fall, an
agent is put back to a good state, an adaptation trial fails, and scenarios out of their
physical range are refused (mmprl_rl.sim.evaluation, envs, agents.ensemble,
adaptation.experiments, domains/*/scenarios)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from dm_control.rl.control import PhysicsError
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector

from domains.common import UnknownScenarioError, load_domain
from domains.hexapod.scenarios import SCENARIOS as HEXAPOD
from domains.walker2d.scenarios import SCENARIOS as WALKER
from mmprl_rl.adaptation import experiments
from mmprl_rl.agents import DDPGConfig, DDPGEnsemble
from mmprl_rl.emitters.local_backend import LocalBackend
from mmprl_rl.networks import NetworkConfig, build_actor, domain_network
from mmprl_rl.sim.envs import BatchedDomainEnv, make_dm_env
from mmprl_rl.sim.evaluation import evaluate_actors
from tests.small_runs import agents_only
from tests.test_adapt_eval import small_map

SMALL = NetworkConfig(obs_dim=3, action_dim=2, actor_hidden=(8, 8), critic_obs_units=8,
                      critic_action_units=4, critic_hidden=(8,))


def diverge_at(env, step: int):
    """Makes ``env``'s ``step``-th step after each reset a real MuJoCo BADQACC."""
    reset, step_fn, count = env.reset, env.step, [0]

    def new_reset():
        count[0] = 0
        return reset()

    def new_step(action):
        count[0] += 1
        if count[0] == step:
            env.physics.data.qacc_warmstart[:] = np.nan
        return step_fn(action)

    env.reset, env.step = new_reset, new_step
    return env


# -- evaluation ------------------------------------------------------------------------
def actors(n: int, seed: int = 0) -> TensorDict:
    torch.manual_seed(seed)
    cfg = domain_network("walker2d")
    return torch.stack([TensorDict.from_module(build_actor(cfg)).detach() for _ in range(n)])


def test_a_diverged_simulation_ends_as_a_fall_at_its_last_finite_state():
    domain = load_domain("walker2d")
    template = build_actor(domain_network("walker2d"))
    params = actors(2)
    envs = [diverge_at(make_dm_env("walker2d", seed=0), 4), make_dm_env("walker2d", seed=1)]
    result = evaluate_actors(template, params, envs, domain)
    assert result.diverged.tolist() == [True, False] and result.physics_errors == 1
    assert result.terminated[0] and result.steps[0] == 3
    # the diverged episode is scored like an episode of the 3 steps before the error
    short = evaluate_actors(template, params[:1], [make_dm_env("walker2d", seed=0)], domain,
                            max_steps=3)
    assert result.performance[0] == short.performance[0]
    np.testing.assert_array_equal(result.raw_descriptor[0], short.raw_descriptor[0])
    # the other simulation is not affected
    alone = evaluate_actors(template, params[1:], [make_dm_env("walker2d", seed=1)], domain)
    assert result.performance[1] == alone.performance[0]
    assert result.steps[1] == alone.steps[0] and not alone.diverged[0]


def test_a_non_finite_actor_scores_zero_with_the_reset_descriptor():
    domain = load_domain("walker2d")
    params = actors(1).apply(lambda t: torch.full_like(t, math.nan))
    env = make_dm_env("walker2d", seed=0)
    result = evaluate_actors(build_actor(domain_network("walker2d")), params, [env], domain)
    assert result.diverged[0] and result.steps[0] == 0 and result.performance[0] == 0.0
    reset = make_dm_env("walker2d", seed=0).reset().observation["behavior"]
    np.testing.assert_array_equal(result.raw_descriptor[0], domain.raw_descriptor(reset[None]))


# -- training simulations -----------------------------------------------------------------
def test_a_diverged_training_simulation_is_terminated_and_reset():
    # the simulations' own MjData are stepped one by one (the batched twin of this test:
    # tests/test_batched_sim.py)
    env = BatchedDomainEnv("walker2d", 2, seed=0, batched=False)
    ref = BatchedDomainEnv("walker2d", 2, seed=0, batched=False)
    td, td_ref = env.reset(), ref.reset()
    action = torch.zeros(2, 6)
    for _ in range(2):
        td = env.step(td.set("action", action))["next"].clone()
        td_ref = ref.step(td_ref.set("action", action))["next"].clone()
    env.envs[1].physics.data.qacc_warmstart[:] = np.nan
    out = env.step(td.clone().set("action", action))["next"]
    out_ref = ref.step(td_ref.clone().set("action", action))["next"]
    assert env.physics_errors == 1
    assert out["terminated"].flatten().tolist() == [False, True]
    assert out["done"][1] and out["reward"][1] == 0
    assert torch.equal(out["observation"][1], td["observation"][1])  # last finite state
    assert torch.equal(out["observation"][0], out_ref["observation"][0])
    again = env.reset(out.clone().set("_reset", torch.tensor([[False], [True]])))
    assert torch.isfinite(again["observation"]).all()
    env.step(again.set("action", action))


def test_the_collector_runs_on_through_non_finite_actions():
    env = BatchedDomainEnv("walker2d", 2, seed=0)

    def policy(observation: torch.Tensor) -> torch.Tensor:
        action = torch.zeros(*observation.shape[:-1], 6)
        action[1] = math.nan  # agent 1 diverged
        return action

    collector = Collector(env, TensorDictModule(policy, ["observation"], ["action"]),
                          frames_per_batch=20, total_frames=40,
                          auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and env.take_physics_errors() == 20 and env.physics_errors == 0
    assert batches[-1]["next", "terminated"][1].all()
    assert torch.isfinite(batches[-1]["next", "observation"]).all()


# -- agents ------------------------------------------------------------------------------
def stream(steps: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[9::10] = True
    return TensorDict({
        "observation": torch.randn(steps, 3, generator=g),
        "action": torch.rand(steps, 2, generator=g) * 2 - 1,
        ("next", "observation"): torch.randn(steps, 3, generator=g),
        ("next", "reward"): torch.randn(steps, 1, generator=g),
        ("next", "done"): done, ("next", "terminated"): done.clone(),
    }, [steps])


def ensemble(**changes: object) -> DDPGEnsemble:
    config = DDPGConfig(**{**dict(batch_size=4, updates_per_block=12, buffer_size=500,
                                  lr_actor=1e-3, lr_critic=1e-3), **changes})
    ens = DDPGEnsemble(config, SMALL, 3, seed=7)
    ens.observe(torch.stack([stream(60, s) for s in range(3)]))
    return ens


def full_state(ens: DDPGEnsemble, i: int) -> list[torch.Tensor]:
    """Agent ``i``'s networks, targets and Adam moments."""
    state = ens.state_dict()
    nets = [state[name][i].get(key).clone()
            for name in ("actor", "critic", "target_actor", "target_critic")
            for key in sorted(state[name].keys(True, True))]
    moments = [per_param[name][i].clone() for _, per_param in sorted(
        state["optimizer"]["state"].items()) for name in ("exp_avg", "exp_avg_sq")]
    return nets + moments


def all_finite(ens: DDPGEnsemble) -> bool:
    return all(bool(torch.isfinite(t).all()) for i in range(ens.num_agents)
               for t in full_state(ens, i))


def assert_agent_equal(a: list[torch.Tensor], b: list[torch.Tensor]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)


def test_the_health_check_changes_nothing_when_nothing_diverges(monkeypatch):
    checked, unchecked = ensemble(), ensemble()
    monkeypatch.setattr(unchecked, "_keep_good", lambda: None)
    monkeypatch.setattr(unchecked, "_agents_finite",
                        lambda tensors: torch.ones(3, dtype=torch.bool))
    for _ in range(3):
        stats = checked.train_block()
        stats_ref = unchecked.train_block()
        assert stats["agents_restored"] == 0
        assert torch.equal(stats["loss_value"], stats_ref["loss_value"])
    for i in range(3):
        assert_agent_equal(full_state(checked, i), full_state(unchecked, i))


def test_an_agent_blown_up_by_its_learning_rate_is_put_back_and_the_run_goes_on():
    ens = ensemble(lr_actor=1e6, lr_critic=1e6)
    ens.train_block()  # creates the Adam moments
    restored = 0
    for _ in range(4):
        before = [full_state(ens, i) for i in range(3)]
        stats = ens.train_block()
        restored += stats.get("agents_restored", 0)
        bad = ~torch.isfinite(stats["loss_value"]) | ~torch.isfinite(stats["loss_actor"])
        for i in torch.nonzero(bad).flatten().tolist():
            assert_agent_equal(full_state(ens, i), before[i])
        assert all_finite(ens)
    assert restored > 0


def test_a_non_finite_agent_is_reinitialised_and_the_others_are_untouched():
    ens, ref = ensemble(), ensemble()
    fresh = DDPGEnsemble(ens.config, SMALL, 3, seed=7)
    ens.train_block(), ref.train_block()
    with torch.no_grad():
        ens.actor_params[1].get(("module", "body", "0", "weight")).fill_(math.nan)
    stats, _ = ens.train_block(), ref.train_block()
    assert stats.get("agents_restored") == 1
    for i in (0, 2):
        assert_agent_equal(full_state(ens, i), full_state(ref, i))
    assert (ens.snapshot(1) == fresh.snapshot(1)).all()
    assert (ens.target_actor_params[1] == fresh.actor_params[1]).all()
    state = ens.state_dict()["optimizer"]["state"]
    assert state and all(not per_param[name][1].any() for per_param in state.values()
                         for name in ("exp_avg", "exp_avg_sq"))


def test_a_non_finite_elite_is_refused_and_counted():
    ens = ensemble()
    ens.train_block()
    elite = ens.snapshot(0).apply(lambda t: torch.full_like(t, math.nan))
    before = full_state(ens, 1)
    ens.load_snapshot(1, elite)
    assert_agent_equal(full_state(ens, 1), before)
    assert ens.load_snapshot(1, ens.snapshot(0)) is True
    assert ens.train_block().get("agents_restored") == 1
    assert ens.train_block().get("agents_restored") == 0
    assert all_finite(ens)


# -- adaptation -------------------------------------------------------------------------
def test_adaptation_scores_a_diverged_trial_as_a_failure_and_goes_on(monkeypatch):
    archive = small_map("walker2d")
    monkeypatch.setattr(experiments, "make_dm_env",
                        lambda *a, **k: diverge_at(make_dm_env(*a, **k), 5))
    records = experiments.adapt_in_scenario(archive, "N", runs=2, seed=0,
                                            mboa_options={"max_trials": 3}, max_steps=40)
    assert len(records) == 2
    for rec in records:
        assert rec.diverged_trials == rec.trials >= 1
        assert rec.post_adaptation <= 0.0 and rec.initial <= 0.0
        assert rec.sim_time_s == pytest.approx(rec.trials * 4 * 0.008)
    assert experiments.summarise(records)["diverged_trials"] == sum(r.trials for r in records)


def test_adaptation_scores_zero_for_a_simulation_diverging_in_its_reset(monkeypatch):
    def broken(*a, **k):
        env = make_dm_env(*a, **k)

        def reset():
            raise PhysicsError("mjWARN_BADQACC")

        env.reset = reset
        return env

    monkeypatch.setattr(experiments, "make_dm_env", broken)
    (rec,) = experiments.adapt_in_scenario(small_map("walker2d"), "N", runs=1,
                                           mboa_options={"max_trials": 2}, max_steps=10)
    assert rec.diverged_trials == rec.trials and rec.post_adaptation == 0.0


# -- scenarios ---------------------------------------------------------------------------
@pytest.mark.parametrize(("registry", "name", "allowed"), [
    (WALKER, "H100000", "[0.1, 200]"), (WALKER, "H201", "[0.1, 200]"),
    (WALKER, "H0.05", "[0.1, 200]"), (WALKER, "H1e-5", "[0.1, 200]"),
    (WALKER, "S90", "(-90, 90)"), (WALKER, "L6", "0..5"),
    (HEXAPOD, "S51", "(0, 50]"), (HEXAPOD, "S0", "(0, 50]"), (HEXAPOD, "D1000", "1..999"),
    (HEXAPOD, "T6", "0..5"),
])
def test_scenarios_out_of_their_physical_range_are_refused_by_name(registry, name, allowed):
    with pytest.raises(UnknownScenarioError) as err:
        registry.parse(name)
    assert f"{name!r}" in str(err.value) and allowed in str(err.value).split(". Valid")[0]


@pytest.mark.parametrize("name", ["H0.1", "H200"])
def test_the_ends_of_the_head_range_simulate(name):
    env = make_dm_env("walker2d", scenario=name, seed=0)
    env.reset()
    for _ in range(20):
        ts = env.step(np.zeros(6))
        assert np.isfinite(ts.observation["observation"]).all()
        if ts.last():
            break


# -- a run's agents ----------------------------------------------------------------------
def test_the_local_backend_runs_on_through_a_learning_rate_of_1e6_and_a_nan_elite():
    config = agents_only("walker2d")
    emitter = config.emitter.replace(num_agents=2, ddpg=config.emitter.ddpg.replace(
        lr_actor=1e6, lr_critic=1e6))
    backend = LocalBackend(config.replace(emitter=emitter))
    try:
        restored, previous = 0, None
        for it in range(4):
            starts = {}
            if previous is not None and it == 3:
                starts = {1: previous.snapshots[0].apply(lambda t: torch.full_like(t, math.nan))}
            previous = backend.run_iteration(starts)
            restored += previous.train_stats.get("agents_restored", 0)
            assert np.isfinite(previous.performance).all()
            assert all(bool(torch.isfinite(t).all())
                       for t in previous.snapshots.values(True, True))
        assert restored > 0
    finally:
        backend.close()


def test_a_rounds_physics_errors_reach_the_train_stats():
    from mmprl_rl.emitters import LocalBackend

    backend = LocalBackend(agents_only("walker2d"))
    try:
        backend.train_env.physics_errors += 2  # as if two training simulations diverged
        stats = backend.run_iteration({}).train_stats
        assert stats["physics_errors"] == 2.0
        assert backend.run_iteration({}).train_stats["physics_errors"] == 0.0
    finally:
        backend.close()
