"""Re-evaluated map statistics (mmprl_rl.sim.reevaluation) on hand-built maps."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from domains.common import load_domain
from mmprl_rl.archive import GridArchive
from mmprl_rl.networks import build_actor, build_critic, domain_network
from mmprl_rl.sim.envs import make_dm_env
from mmprl_rl.sim.evaluation import evaluate_actors
from mmprl_rl.sim.reevaluation import REEVALUATION_SEED, reevaluate

STEPS = 60  # short episodes: seconds for the whole file


def _map(stored: list[float], *, same_actor: bool = False) -> GridArchive:
    """Walker2D map of random actors in distinct cells with made-up stored distances."""
    domain = load_domain("walker2d")
    cfg = domain_network("walker2d")
    archive = GridArchive(domain.DESCRIPTOR_SPACE, network_config=cfg, domain="walker2d")
    space = domain.DESCRIPTOR_SPACE
    n = len(stored)
    cells = np.stack(np.unravel_index(np.arange(0, 7 * n, 7), space.grid_shape), axis=1)
    torch.manual_seed(0)
    actors = [TensorDict.from_module(build_actor(cfg)) for _ in range(n)]
    if same_actor:
        actors = [actors[0].clone() for _ in range(n)]
    snaps = torch.stack([TensorDict({"actor": a, "critic": TensorDict.from_module(
        build_critic(cfg))}) for a in actors])
    archive.add(snaps, np.asarray(stored), space.value(cells))
    return archive


def test_top_elites_by_stored_distance_rerun_on_fresh_seeds():
    archive = _map([0.5, 40.0, 3.0, 20.0])
    fresh = reevaluate(archive, top=2, episodes=3, max_steps=STEPS)
    assert fresh.distances.shape == (2, 3)
    np.testing.assert_array_equal(fresh.stored, [40.0, 20.0])
    # each re-run is the elite's own actor on task seed REEVALUATION_SEED + j
    cfg = archive.network_config
    for row, cell in enumerate(fresh.cells):
        actor = archive.snapshot(tuple(int(c) for c in cell))["actor"]
        envs = [make_dm_env("walker2d", seed=REEVALUATION_SEED + j) for j in range(3)]
        alone = evaluate_actors(build_actor(cfg), torch.stack([actor] * 3), envs,
                                load_domain("walker2d"), max_steps=STEPS)
        np.testing.assert_allclose(fresh.distances[row], alone.performance)
    # random actors walk nowhere near their made-up distances: the map was optimistic
    assert fresh.best_median < 5.0
    assert fresh.optimism == pytest.approx(30.0 - fresh.medians.mean())
    summary = fresh.summary()
    assert summary["stored_best"] == 40.0 and summary["top"] == 2
    assert summary["best_median"] == pytest.approx(float(np.median(fresh.distances, 1).max()))
    assert summary["mean_of_medians"] == pytest.approx(float(np.median(fresh.distances, 1).mean()))


def test_the_same_initial_states_for_every_elite():
    # one actor stored in three cells: the same fresh episodes give the same distances
    fresh = reevaluate(_map([1.0, 2.0, 3.0], same_actor=True), top=3, episodes=2,
                       max_steps=STEPS)
    np.testing.assert_allclose(fresh.distances, fresh.distances[[0, 0, 0]])
    assert fresh.distances[0, 0] != fresh.distances[0, 1]  # two seeds, two initial states


def test_top_larger_than_the_map_reruns_every_elite():
    fresh = reevaluate(_map([1.0, 2.0]), top=20, episodes=1, max_steps=STEPS)
    assert len(fresh.cells) == 2


def test_bad_arguments_and_empty_map_are_refused():
    archive = _map([1.0])
    with pytest.raises(ValueError, match="top and episodes must be >= 1, got top=0"):
        reevaluate(archive, top=0)
    with pytest.raises(ValueError, match="episodes=0"):
        reevaluate(archive, episodes=0)
    empty = GridArchive(archive.descriptor_space, network_config=archive.network_config,
                        domain="walker2d")
    with pytest.raises(ValueError, match="the map is empty"):
        reevaluate(empty)
