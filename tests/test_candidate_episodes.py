"""K episodes per candidate, offered as the median one: the rule, the agents, resume."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains.common import load_domain
from mmprl_rl.cli import describe
from mmprl_rl.emitters import LocalBackend
from mmprl_rl.networks import build_actor, domain_network, run_network
from mmprl_rl.qd import QDLoop
from mmprl_rl.sim.envs import BatchedDomainEnv, simulation_seed
from mmprl_rl.sim.evaluation import (
    EvaluationResult,
    evaluate_actors,
    evaluate_median_episodes,
    median_episode,
)
from tests.small_runs import agents_only
from tests.test_map_creation import _archives_equal, whole_twin_and_resumed


def smoke(episodes, *, num_agents=3):
    config = agents_only("walker2d")
    return config.replace(emitter=config.emitter.replace(
        num_agents=num_agents, i_init=(2,) * num_agents, candidate_episodes=episodes))


def test_median_episode_is_rank_ceil_k_over_2_by_distance():
    assert median_episode(np.array([[3.0, 1.0, 2.0]])).tolist() == [2]
    assert median_episode(np.array([[4.0, 1.0, 3.0, 2.0]])).tolist() == [3]  # lower middle
    assert median_episode(np.array([[1.0, 1.0, 1.0], [5.0, -1.0, 0.0]])).tolist() == [1, 2]
    assert median_episode(np.array([[7.0]])).tolist() == [0]
    with pytest.raises(ValueError, match=r"needs an \(n, K\) array, got shape \(3,\)"):
        median_episode(np.array([1.0, 2.0, 3.0]))


def test_evaluate_median_episodes_keeps_each_actors_median_episode_whole(monkeypatch):
    seen = {}

    def fake_evaluate(template, params, envs, domain, transitions=False):
        seen["rows"], seen["envs"] = params.batch_size[0], len(envs)
        seen["weights"] = params["0", "weight"][:, 0, 0].tolist()
        # actor 0's episodes walk 5, 1, 3 m; actor 1's 2, 9, 4 m; the second diverged
        return EvaluationResult(
            performance=np.array([5.0, 1.0, 3.0, 2.0, 9.0, 4.0]),
            raw_descriptor=np.arange(12, dtype=float).reshape(6, 2),
            episode_return=np.array([50.0, 10.0, 30.0, 20.0, 90.0, 40.0]),
            steps=np.array([1000, 10, 500, 100, 1000, 800]),
            terminated=np.array([False, True, True, True, False, True]),
            diverged=np.array([False, True, False, False, False, False]))

    monkeypatch.setattr("mmprl_rl.sim.evaluation.evaluate_actors", fake_evaluate)
    params = TensorDict({"0": {"weight": torch.tensor([1.0, 2.0]).reshape(2, 1, 1)}}, [2])
    median, every = evaluate_median_episodes(None, params, [None] * 6, None, episodes=3)
    # each actor repeated for its 3 episodes, in order
    assert seen == {"rows": 6, "envs": 6, "weights": [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]}
    assert median.performance.tolist() == [3.0, 4.0]
    np.testing.assert_array_equal(median.raw_descriptor, [[4.0, 5.0], [10.0, 11.0]])
    assert median.episode_return.tolist() == [30.0, 40.0]
    assert median.steps.tolist() == [500, 800] and median.terminated.tolist() == [True, True]
    assert every.steps.sum() == 3410 and every.physics_errors == 1
    with pytest.raises(ValueError, match="need 3 envs per actor: 2 actors, 5 envs"):
        evaluate_median_episodes(None, params, [None] * 5, None, episodes=3)
    with pytest.raises(ValueError, match="episodes must be >= 1, got 0"):
        evaluate_median_episodes(None, params, [], None, episodes=0)


def test_one_episode_is_evaluate_actors_itself():
    domain = load_domain("walker2d")
    template = build_actor(domain_network("walker2d"))
    generator = torch.Generator().manual_seed(0)
    params = TensorDict.from_module(template).detach().expand(2).clone().apply(
        lambda p: p + 0.3 * torch.randn(p.shape, generator=generator))
    one = evaluate_actors(template, params, BatchedDomainEnv("walker2d", 2, seed=5).envs,
                          domain)
    median, every = evaluate_median_episodes(
        template, params, BatchedDomainEnv("walker2d", 2, seed=5).envs, domain, episodes=1)
    for result in (median, every):
        np.testing.assert_array_equal(result.performance, one.performance)
        np.testing.assert_array_equal(result.raw_descriptor, one.raw_descriptor)


def test_an_agents_candidate_is_the_median_of_its_own_k_episodes():
    config = smoke(3)
    backend = LocalBackend(config)
    try:
        assert len(backend.eval_env.envs) == 9
        backend.run_iteration({})
        out = backend.run_iteration({})
    finally:
        backend.close()
    # the same three actors, replayed on simulations seeded as the backend's: agent a's
    # episodes are simulations 3a .. 3a+2 of the run's evaluation stream, second episodes
    envs = BatchedDomainEnv("walker2d", 9, seed=simulation_seed(config.seed, "evaluation")).envs
    template = build_actor(run_network(config))
    actors = out.snapshots["actor"].repeat_interleave(3, dim=0)
    domain = load_domain("walker2d")
    evaluate_actors(template, actors, envs, domain)  # the first iteration's episodes
    replay = evaluate_actors(template, actors, envs, domain)
    distances = replay.performance.reshape(3, 3)
    assert len(set(np.round(distances.ravel(), 9))) > 3, "the episodes differ"
    np.testing.assert_array_equal(out.performance, np.sort(distances, axis=1)[:, 1])
    rows = np.arange(3) * 3 + median_episode(distances)
    np.testing.assert_array_equal(out.raw_descriptor, replay.raw_descriptor[rows])
    assert out.env_steps == 3 * config.emitter.steps_per_iteration + int(replay.steps.sum())


def test_a_group_of_agents_gets_its_own_k_simulations():
    config = smoke(2)
    whole, group = LocalBackend(config), LocalBackend(config, agents=[1, 2])
    try:
        for _ in range(2):
            a, b = whole.run_iteration({}), group.run_iteration({})
            np.testing.assert_array_equal(a.performance[1:], b.performance)
            np.testing.assert_array_equal(a.raw_descriptor[1:], b.raw_descriptor)
    finally:
        whole.close()
        group.close()


def test_k_episode_runs_resume_bit_exactly_and_refuse_another_k(tmp_path):
    config = smoke(3, num_agents=2)
    config = config.replace(loop=config.loop.replace(total_map_updates=10,
                                                     checkpoint_every=2))
    whole, resumed = whole_twin_and_resumed(config, tmp_path, checkpoint_after=2, lost=1)
    resumed.run(progress=False)
    _archives_equal(whole.archive, resumed.archive)
    assert resumed.env_steps == whole.env_steps
    state = whole.emitter.state_dict()
    for other in (1, 2):
        backend = LocalBackend(smoke(other, num_agents=2))
        try:
            with pytest.raises(ValueError, match=rf"checkpoint evaluates agent 0's "
                                                 rf"candidates on 3 episodes, this run on "
                                                 rf"{other} \(candidate_episodes\)"):
                backend.load_state_dict(state["backend"])
        finally:
            backend.close()
    one = QDLoop(smoke(1, num_agents=2).replace(loop=config.loop), out_dir=tmp_path / "one",
                 tensorboard=False)
    one.run(progress=False)
    assert ({e.cell: e.performance for e in one.archive}
            != {e.cell: e.performance for e in whole.archive})


def test_config_and_description_name_the_rule():
    with pytest.raises(ValueError, match="candidate_episodes must be >= 1, got 0"):
        smoke(0)
    config = smoke(3)
    line = describe(config, run_network(config), preset="smoke")
    assert "candidates the median of 3 episodes" in line
    assert "median of" not in describe(smoke(1), run_network(config), preset="smoke")
