"""TorchRL entry points and lockstep evaluation agree with the plain dm_control domain."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import domains.walker2d as walker2d
from mmprl_rl.envs import BatchedDomainEnv, load_domain, make_dm_env, make_env
from mmprl_rl.evaluation import evaluate_actors
from mmprl_rl.networks import NETWORK_PRESETS, build_actor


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
    cfg = NETWORK_PRESETS["walker2d"]
    torch.manual_seed(0)
    actors = [build_actor(cfg) for _ in range(3)]
    params = TensorDict.stack([TensorDict.from_module(a) for a in actors])
    envs = [make_dm_env("walker2d", seed=100 + i) for i in range(3)]
    result = evaluate_actors(actors[0], params, envs, walker2d, max_steps=200)
    for i, actor in enumerate(actors):
        env = make_dm_env("walker2d", seed=100 + i)
        ts = env.reset()
        x0 = ts.observation["x_position"][0]
        behavior, total, steps = [], 0.0, 0
        while steps < 200:
            obs = torch.as_tensor(ts.observation["observation"], dtype=torch.float32)
            with torch.no_grad():
                action = actor.module(obs).numpy().astype(np.float64)
            ts = env.step(action)
            behavior.append(ts.observation["behavior"])
            total += ts.reward
            steps += 1
            if ts.last():
                break
        assert result.steps[i] == steps
        assert result.performance[i] == pytest.approx(ts.observation["x_position"][0] - x0,
                                                      abs=1e-6)
        assert result.episode_return[i] == pytest.approx(total, rel=1e-5)
        np.testing.assert_allclose(result.raw_descriptor[i],
                                   walker2d.raw_descriptor(np.stack(behavior)), rtol=1e-5)
