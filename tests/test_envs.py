"""TorchRL entry points, the domain contract, and lockstep evaluation against the plain
dm_control domain."""

import types

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import domains.walker2d as walker2d
from domains.common import (
    MEMBERS,
    Domain,
    DomainContractError,
    load_domain,
    register_domain,
    registry,
)
from mmprl_rl.networks import ActorNet, build_actor, domain_network
from mmprl_rl.sim.envs import BatchedDomainEnv, make_dm_env, make_env
from mmprl_rl.sim.evaluation import StackedActor, evaluate_actors


def test_make_env_passes_check_env_specs_and_is_float32():
    env = make_env("walker2d", scenario="L3", seed=3)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].dtype == torch.float32
    assert td["observation"].shape == (17,)
    assert td["behavior"].shape == (6,)


def test_batched_env_specs_and_seeding():
    env = BatchedDomainEnv("walker2d", 3, seed=11)
    first = env.reset()["observation"]
    check_env_specs(env)
    again = BatchedDomainEnv("walker2d", 3, seed=11).reset()["observation"]
    other = BatchedDomainEnv("walker2d", 3, seed=12).reset()["observation"]
    torch.testing.assert_close(first, again, rtol=0, atol=0)
    assert not torch.equal(first, other)
    assert not torch.equal(first[0], first[1])  # each simulation has its own stream


def test_batched_env_equals_serial_dm_control_steps():
    env = BatchedDomainEnv("walker2d", 2, seed=5)
    td = env.reset()
    # simulation i is seeded with the i-th child of SeedSequence(seed)
    seeds = [int(c.generate_state(1)[0]) for c in np.random.SeedSequence(5).spawn(2)]
    refs = [make_dm_env("walker2d", seed=s) for s in seeds]
    for ref in refs:
        ref.reset()
    rng = np.random.default_rng(0)
    for _ in range(30):
        action = rng.uniform(-0.3, 0.3, size=(2, 6)).astype(np.float32)
        td["action"] = torch.as_tensor(action)
        td = env.step(td)["next"]
        for i, ref in enumerate(refs):
            ts = ref.step(action[i].astype(np.float64))
            np.testing.assert_array_equal(td["observation"][i].numpy(),
                                          ts.observation["observation"].astype(np.float32))
            assert td["reward"][i].item() == pytest.approx(ts.reward, rel=1e-6)
            assert td["done"][i].item() == ts.last()
        if td["done"].any():
            break


def test_unknown_domain_is_rejected():
    with pytest.raises(ValueError, match="unknown domain 'cheetah'.*hexapod.*walker2d"):
        load_domain("cheetah")


def test_lockstep_evaluation_equals_one_actor_at_a_time():
    cfg = domain_network("walker2d")
    torch.manual_seed(0)
    actors = [build_actor(cfg) for _ in range(3)]
    params = TensorDict.stack([TensorDict.from_module(a) for a in actors])
    envs = [make_dm_env("walker2d", seed=100 + i) for i in range(3)]
    result = evaluate_actors(actors[0], params, envs, walker2d, max_steps=200,
                             transitions=True)
    for i, actor in enumerate(actors):
        env = make_dm_env("walker2d", seed=100 + i)
        ts = env.reset()
        x0 = ts.observation["x_position"][0]
        behavior, total, steps = [], 0.0, 0
        episode = result.transitions[i]
        while steps < 200:
            # the recorded transition of step t is (s, a, r, s') of this rollout (the
            # lockstep actions agree with one actor's up to float32 rounding)
            np.testing.assert_allclose(episode["observation"][steps],
                                       ts.observation["observation"], rtol=1e-5, atol=1e-5)
            obs = torch.as_tensor(ts.observation["observation"], dtype=torch.float32)
            with torch.no_grad():
                action = actor.module(obs).numpy().astype(np.float64)
            np.testing.assert_allclose(episode["action"][steps], action, atol=1e-6)
            ts = env.step(action)
            np.testing.assert_allclose(episode["next", "observation"][steps],
                                       ts.observation["observation"], rtol=1e-5, atol=1e-5)
            assert episode["next", "reward"][steps].item() == pytest.approx(ts.reward,
                                                                            rel=1e-5)
            assert episode["next", "terminated"][steps].item() == (ts.last()
                                                                   and ts.discount == 0)
            behavior.append(ts.observation["behavior"])
            total += ts.reward
            steps += 1
            if ts.last():
                break
        assert result.steps[i] == steps == episode.batch_size[0]
        # one episode: only its last transition is done (a fall or the 200-step cap)
        assert episode["next", "done"].flatten().tolist() == [False] * (steps - 1) + [True]
        assert result.performance[i] == pytest.approx(ts.observation["x_position"][0] - x0,
                                                      abs=1e-6)
        assert result.episode_return[i] == pytest.approx(total, rel=1e-5)
        np.testing.assert_allclose(result.raw_descriptor[i],
                                   walker2d.raw_descriptor(np.stack(behavior)), rtol=1e-5)


@pytest.mark.parametrize("name", ["walker2d", "hexapod"])
def test_stacked_actor_equals_each_actor_alone_and_keeps_other_architectures_on_vmap(name):
    cfg = domain_network(name)
    torch.manual_seed(0)
    actors = [build_actor(cfg).module for _ in range(5)]
    params = TensorDict.stack([TensorDict.from_module(a) for a in actors])
    obs = torch.randn(5, cfg.obs_dim)
    alone = torch.stack([a(obs[i]) for i, a in enumerate(actors)]).detach()
    fast, vmapped = StackedActor(actors[0], params), StackedActor(actors[0], params,
                                                                  batched=False)
    torch.testing.assert_close(fast(obs), alone, rtol=0, atol=1e-6)
    torch.testing.assert_close(vmapped(obs), alone, rtol=0, atol=1e-6)

    class Doubled(ActorNet):  # another forward: must not take the ActorNet fast path
        def forward(self, observation):
            return 2 * super().forward(observation)

    torch.testing.assert_close(StackedActor(Doubled(cfg), params)(obs), 2 * alone,
                               rtol=0, atol=2e-6)


# --- the domain contract -----------------------------------------------------------------
@pytest.mark.parametrize("name", ["walker2d", "hexapod"])
def test_built_in_domains_follow_the_contract_and_network_fits_their_specs(name):
    module = load_domain(name)
    assert isinstance(module, Domain)
    env = make_dm_env(name, seed=0)
    net = module.NETWORK
    assert env.observation_spec()["observation"].shape == (net["obs_dim"],)
    action = env.action_spec()
    assert action.shape == (net["action_dim"],)
    np.testing.assert_array_equal(action.minimum, net["action_low"])
    np.testing.assert_array_equal(action.maximum, net["action_high"])
    ts = env.reset()
    assert list(ts.observation) == ["observation", "behavior", "x_position"]
    assert ts.observation["x_position"].shape == (1,)
    ts = env.step(np.zeros(action.shape))
    raw = module.raw_descriptor(ts.observation["behavior"][None])
    assert raw.shape == (module.DESCRIPTOR_SPACE.ndim,)


def _fake_domain(without=(), **replace):
    module = types.ModuleType("fake_domain")
    for member in MEMBERS:
        if member not in without:
            setattr(module, member, getattr(walker2d, member))
    for member, value in replace.items():
        setattr(module, member, value)
    return module


def test_register_domain_refuses_a_module_missing_members_naming_them(monkeypatch):
    monkeypatch.setattr(registry, "DOMAINS", dict(registry.DOMAINS))
    with pytest.raises(DomainContractError) as info:
        register_domain("fake", _fake_domain(without=("NETWORK", "raw_descriptor")))
    message = str(info.value)
    assert "\n" not in message
    assert "domain 'fake' (module fake_domain)" in message
    assert message.endswith("breaks the domain contract (docs/domains.md): missing NETWORK, "
                            "raw_descriptor")
    assert "fake" not in registry.DOMAINS
    with pytest.raises(DomainContractError, match="SCENARIOS is dict, not a ScenarioRegistry"):
        register_domain("fake", _fake_domain(SCENARIOS={}))
    network = dict(walker2d.NETWORK, units=3)
    del network["obs_dim"]
    with pytest.raises(DomainContractError,
                       match="NETWORK lacks obs_dim; NETWORK has unknown keys units"):
        register_domain("fake", _fake_domain(NETWORK=network))
    with pytest.raises(DomainContractError, match="EPISODE_STEPS is 0"):
        register_domain("fake", _fake_domain(EPISODE_STEPS=0))


def test_register_domain_accepts_a_module_or_its_path(monkeypatch, tmp_path):
    monkeypatch.setattr(registry, "DOMAINS", dict(registry.DOMAINS))
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "my_walker.py").write_text("from domains.walker2d import *  # noqa\n"
                                           "from domains.walker2d import NETWORK\n")
    register_domain("my_walker", "my_walker")
    assert registry.DOMAINS["my_walker"] == "my_walker"
    env = make_dm_env("my_walker", scenario="L3", seed=0)
    assert env.physics.model.actuator_ctrlrange[3].tolist() == [-0.01, 0.01]
    (tmp_path / "broken_walker.py").write_text("from domains.walker2d import load, SUITE\n")
    with pytest.raises(DomainContractError, match="missing SCENARIOS, DESCRIPTOR_SPACE"):
        register_domain("broken", "broken_walker")


@pytest.mark.parametrize(("domain", "scenario"), [("walker2d", "L3"), ("hexapod", "T25")])
def test_each_entry_point_parses_a_scenario_name_once(domain, scenario, monkeypatch):
    registry = load_domain(domain).SCENARIOS
    names = []
    parse = registry.parse

    def spy(name):
        if isinstance(name, str):
            names.append(name)
        return parse(name)

    monkeypatch.setattr(registry, "parse", spy)
    make_dm_env(domain, scenario=scenario, seed=0)
    assert names == [scenario]
    names.clear()
    make_env(domain, scenario=scenario, seed=0)
    assert names == [scenario]
    names.clear()
    env = BatchedDomainEnv(domain, 3, scenario=scenario, seed=0)
    assert names == [scenario]  # once for the whole batch
    assert env.scenario.name == scenario


def test_batched_env_reseeds_each_task_in_place_and_refuses_shared_random_states():
    env = BatchedDomainEnv("walker2d", 2, seed=3)
    states = [e.task.random for e in env.envs]
    first = env.reset()["observation"].clone()
    env.set_seed(3)
    assert [e.task.random for e in env.envs] == states  # same objects, reseeded
    torch.testing.assert_close(env.reset()["observation"], first, rtol=0, atol=0)
    shared = np.random.RandomState(0)
    with pytest.raises(ValueError, match="share a RandomState"):
        BatchedDomainEnv("walker2d", 2, seed=3,
                         env_factory=lambda i: walker2d.load(random=shared))


def test_each_stream_of_a_run_has_its_own_seed_by_name():
    from mmprl_rl.sim.seeding import generator_seed, simulation_seed

    # the first streams keep child i of SeedSequence(run seed), and the generators their
    # offsets, the values every saved run was made with
    children = [int(c.generate_state(1)[0]) for c in np.random.SeedSequence(7).spawn(3)]
    assert [simulation_seed(7, s) for s in ("training", "evaluation", "iso_line")] == children
    assert generator_seed(7, "mmprl") == 7 + 7919 and generator_seed(7, "iso_line") == 7 + 104_729
    # any other name: its own seeds, the same in every process, apart from the others'
    named = [simulation_seed(7, s) for s in ("crossover", "kids", "more")]
    assert len(set(named + children)) == 6
    assert named == [simulation_seed(7, s) for s in ("crossover", "kids", "more")]
    assert simulation_seed(8, "kids") != simulation_seed(7, "kids")
    assert generator_seed(7, "kids") not in (simulation_seed(7, "kids"), generator_seed(8, "kids"))
    with pytest.raises(ValueError, match="a stream name is a non-empty string, got ''"):
        simulation_seed(7, "")
