"""The batched simulator gives the dm_control episodes bit for bit (mmprl_rl.sim.batch,
domains/*/batched.py): observations, rewards, falls, time limits and divergences, for both
robots and every scenario family, stepped alone, in evaluation and in collection."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains.common import load_domain
from mmprl_rl.networks import build_actor, domain_network
from mmprl_rl.sim import batch as batch_sim
from mmprl_rl.sim.batch import BatchSimulator, SerialSimulator, batch_available, simulation_threads
from mmprl_rl.sim.envs import BatchedDomainEnv, make_dm_env
from mmprl_rl.sim.evaluation import evaluate_actors


def bang_bang(rng: np.random.Generator, n: int, dim: int, low: float, high: float,
              steps: int) -> np.ndarray:
    """Per simulation a random extreme pose, flipped every 10 steps: falls within a few
    hundred steps for both robots, while others walk on to the time limit."""
    pattern = rng.choice([low, high], size=(n, dim))
    flip = np.where((np.arange(steps) // 10) % 2 == 0, 1.0, -1.0)
    noise = rng.uniform(-0.05, 0.05, size=(steps, n, dim))
    return np.clip(flip[:, None, None] * pattern[None] + noise, low, high)


def run_both(domain: str, scenario: str, n: int, steps: int, *, seed: int = 0,
             inject=None, gentle: int = 0, edit=None, **kwargs) -> list[tuple]:
    """Steps ``n`` simulations through both simulators with the same actions (the last
    ``gentle`` ones with a twentieth of them, which stand longer); each episode that ends
    is reset. Returns the per-step outputs of both."""
    module = load_domain(domain)
    envs = [[make_dm_env(domain, scenario=scenario, seed=seed + i, **kwargs)
             for i in range(n)] for _ in range(2)]
    sims = [SerialSimulator(envs[0]), BatchSimulator(envs[1], module)]
    spec = envs[0][0].action_spec()
    actions = bang_bang(np.random.default_rng(seed), n, spec.shape[0],
                        float(np.min(spec.minimum)), float(np.max(spec.maximum)), steps)
    if gentle:
        actions[:, n - gentle:] *= 0.05
    if edit is not None:
        edit(actions)
    outputs = []
    for s, sim in enumerate(sims):
        first = sim.reset()
        trace = [np.stack([o["observation"] for o in first])]
        for t in range(steps):
            if inject is not None:
                inject(s, sim, t)
            ids = np.arange(n)
            r = sim.step(ids, actions[t])
            o = r.step
            keep = ~r.diverged
            trace.append((o.observation[keep], o.behavior[keep], o.x_position[keep],
                          o.reward[keep], r.terminated.copy(), r.truncated.copy(),
                          r.diverged.copy()))
            ended = np.flatnonzero(r.terminated | r.truncated | r.diverged)
            if len(ended):
                trace.append(np.stack([o["observation"] for o in sim.reset(ended)]))
        outputs.append(trace)
    return outputs


def assert_same(outputs: list[list]) -> None:
    serial, batched = outputs
    assert len(serial) == len(batched)
    for a, b in zip(serial, batched, strict=True):
        for x, y in zip(a if isinstance(a, tuple) else (a,),
                        b if isinstance(b, tuple) else (b,), strict=True):
            np.testing.assert_array_equal(x, y)


def ends(outputs: list[list]) -> tuple[int, int, int]:
    steps = [s for s in outputs[0] if isinstance(s, tuple)]
    return tuple(int(sum(s[k].sum() for s in steps)) for k in (4, 5, 6))


@pytest.mark.parametrize("scenario", ["N", "L3", "H20", "S-5"])
def test_walker_steps_are_those_of_dm_control_with_falls_and_time_limits(scenario):
    outputs = run_both("walker2d", scenario, 6, 120, gentle=3, episode_steps=20)
    assert_same(outputs)
    falls, limits, _ = ends(outputs)
    assert falls > 0 and limits > 0  # both ends were exercised


@pytest.mark.parametrize("scenario,kwargs", [
    ("N", {"terrain": "stairs"}),  # the training terrain, new boxes every episode
    ("T3", {"terrain": "stairs"}),
    ("D2", {}),
    ("S10", {}),
    ("N", {"terrain": "stairs", "reward": "gym_ant"}),
    ("N", {"terrain": "stairs", "reward": "quartic"}),
    ("N", {"reward": "velocity_external"}),
])
def test_hexapod_steps_are_those_of_dm_control_with_falls_and_time_limits(scenario, kwargs):
    outputs = run_both("hexapod", scenario, 6, 160,
                       environment_kwargs={"time_limit": 60 * 0.05}, **kwargs)
    assert_same(outputs)
    falls, limits, _ = ends(outputs)
    assert falls > 0 and limits > 0


def test_a_divergence_mid_episode_is_a_physics_error_of_that_simulation_alone():
    def inject(which, sim, t):
        if t == 4:  # a real MuJoCo BADQACC in simulation 1 at step 5
            if which == 0:
                sim.envs[1].physics.data.qacc_warmstart[:] = np.nan
            else:
                sim.batch.bind("qacc_warmstart")[1] = np.nan

    outputs = run_both("walker2d", "N", 3, 30, inject=inject)
    assert_same(outputs)
    diverged = [s[6] for s in outputs[1] if isinstance(s, tuple)]
    assert diverged[4].tolist() == [False, True, False] and sum(d.sum() for d in diverged) == 1


@pytest.mark.parametrize("bad", [np.nan, 1e11, -np.inf])
def test_a_bad_control_mid_episode_is_a_physics_error_as_in_dm_control(bad):
    # MuJoCo warns of a NaN control and zeroes the controls, resetting nothing (so the
    # walker's batch, which copies no MjData, must look at the actions); it clamps an
    # infinite or huge one to the ctrlrange here, without a warning. Either way the batch
    # does as dm_control does.
    def edit(actions):
        actions[6, 1, 2] = bad  # simulation 1's third joint at step 7

    outputs = run_both("walker2d", "N", 3, 20, edit=edit)
    assert_same(outputs)
    if np.isnan(bad):
        diverged = [s[6] for s in outputs[1] if isinstance(s, tuple)]
        assert diverged[6].tolist() == [False, True, False]
        assert sum(d.sum() for d in diverged) == 1


def actors(domain: str, n: int, seed: int = 0) -> TensorDict:
    torch.manual_seed(seed)
    cfg = domain_network(domain)
    return torch.stack([TensorDict.from_module(build_actor(cfg)).detach() for _ in range(n)])


@pytest.mark.parametrize("domain,scenario,steps", [("walker2d", "L3", None),
                                                    ("hexapod", "T25", 120)])
def test_evaluation_is_the_same_episode_batched_or_one_by_one(domain, scenario, steps):
    module = load_domain(domain)
    params = actors(domain, 5)
    nan = params[4].apply(lambda t: torch.full_like(t, math.nan))  # diverges at step 1
    params = torch.cat([params[:4], nan[None]])
    template = build_actor(domain_network(domain))
    results = [evaluate_actors(template, params,
                               [make_dm_env(domain, scenario=scenario, seed=i) for i in range(5)],
                               module, max_steps=steps, transitions=True, batched=b)
               for b in (False, True)]
    a, b = results
    for field in ("performance", "raw_descriptor", "episode_return", "steps", "terminated",
                  "diverged"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert b.diverged.tolist() == [False] * 4 + [True]
    for ta, tb in zip(a.transitions, b.transitions, strict=True):
        assert (ta == tb).all()


def test_collection_through_torchrl_is_the_same_batched_or_one_by_one():
    envs = [BatchedDomainEnv("walker2d", 3, seed=5, batched=b) for b in (False, True)]
    assert isinstance(envs[1].simulator, BatchSimulator)
    assert isinstance(envs[0].simulator, SerialSimulator)
    rng = np.random.default_rng(1)
    actions = torch.as_tensor(rng.uniform(-1, 1, size=(80, 3, 6)), dtype=torch.float32)
    tds = [env.reset() for env in envs]
    resets = 0
    for t in range(80):
        outs = [env.step(td.set("action", actions[t]))["next"] for env, td in zip(envs, tds,
                                                                                 strict=True)]
        assert (outs[0] == outs[1]).all()
        done = outs[0]["done"]
        tds = [out.clone() for out in outs]
        if done.any():
            resets += 1
            tds = [env.reset(td.set("_reset", done.clone())) for env, td in zip(envs, tds,
                                                                                 strict=True)]
            assert (tds[0] == tds[1]).all()
    assert resets > 0


def test_a_diverged_batched_training_simulation_is_terminated_and_reset():
    env = BatchedDomainEnv("walker2d", 2, seed=0)
    td = env.reset()
    action = torch.zeros(2, 6)
    td = env.step(td.set("action", action))["next"].clone()
    env.simulator.batch.bind("qacc_warmstart")[1] = np.nan
    out = env.step(td.clone().set("action", action))["next"]
    assert env.physics_errors == 1 and out["terminated"].flatten().tolist() == [False, True]
    assert out["reward"][1] == 0 and torch.equal(out["observation"][1], td["observation"][1])
    again = env.reset(out.clone().set("_reset", torch.tensor([[False], [True]])))
    assert torch.isfinite(again["observation"]).all()


def test_the_episodes_do_not_depend_on_the_number_of_threads():
    module = load_domain("hexapod")
    spec_actions = bang_bang(np.random.default_rng(3), 4, 18, -0.785, 0.785, 40)
    traces = []
    for threads in (1, 3):
        sim = BatchSimulator([make_dm_env("hexapod", seed=i, terrain="stairs")
                              for i in range(4)], module, threads=threads)
        sim.reset()
        traces.append(np.stack([sim.step(np.arange(4), a).step.observation
                                for a in spec_actions]))
    np.testing.assert_array_equal(*traces)


def test_the_fast_path_applies_only_where_it_mirrors_dm_control():
    walker = load_domain("walker2d")
    env = make_dm_env("walker2d", seed=0)
    assert batch_available(walker, [env])
    wrapped = make_dm_env("walker2d", seed=0)
    wrapped.step = wrapped.step  # a replaced step on the instance runs one by one
    assert not batch_available(walker, [env, wrapped])
    flat = make_dm_env("walker2d", seed=0, environment_kwargs={"flat_observation": True})
    assert not batch_available(walker, [flat])

    class NoTwin:  # a user's domain without a batched task
        pass

    assert not batch_available(NoTwin(), [env])
    with pytest.raises(ValueError, match="cannot step these environments as a batch"):
        BatchSimulator([wrapped], walker)


def test_a_bad_thread_count_is_one_line_naming_it(monkeypatch):
    monkeypatch.setenv("MMPRL_SIM_THREADS", "two")
    with pytest.raises(ValueError, match=r"MMPRL_SIM_THREADS='two' is not allowed: give an "
                                         r"integer >= 1"):
        simulation_threads()
    monkeypatch.setenv("MMPRL_SIM_THREADS", "3")
    assert simulation_threads() == 3
    assert batch_sim.simulation_threads() == 3
