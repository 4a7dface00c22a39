"""M-BOA ask/tell on a map loaded from disk, driven by a plain Python loop.

On a real robot nobody can hand M-BOA an ``evaluate`` function: the robot runs the
suggested policy, someone measures how far it walked, and the number is typed back. That
is the ask/tell interface of :class:`~mmprl_rl.MBOA` (paper Sec. II-B-2):
``suggest()`` gives the next elite to try, ``observe(distance)`` tells M-BOA what
happened, until ``done`` (the best trial reaches ``alpha`` times the best the GP still
expects anywhere in the map, or ``max_trials``).

    python examples/mboa_ask_tell.py --map runs/mmprl_walker2d_demo/map --scenario L3
    python examples/mboa_ask_tell.py                 # synthetic map and robot, see below
    python examples/mboa_ask_tell.py --smoke         # the test suite

Two stand-ins for the robot:

- ``--robot sim`` (the default with ``--map``): the suggested elite's actor, as a ready
  TorchRL policy from ``actor_from_params``, walks one episode in a damaged simulation
  (``make_env("walker2d", scenario=...)``); the "measurement" is its forward distance.
- ``--robot synthetic`` (the default without ``--map``): the script first writes a
  synthetic map to disk (every cell's performance from a smooth landscape; the elites'
  networks are untrained, nothing runs them) and the "robot" is that landscape with a
  damage that cripples the region around the map's best elites, plus measurement noise.
  There we know the truth, so we can see what adaptation bought.
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mmprl_rl import (
    MBOA,
    GridArchive,
    build_actor,
    build_critic,
    domain_network,
    load_domain,
    make_env,
)
from mmprl_rl.networks import actor_from_params


def write_synthetic_map(path: Path, *, num_elites: int = 400, seed: int = 0) -> Path:
    """A Walker2D-shaped map whose performance is a smooth bump of about 20 m."""
    rng = np.random.default_rng(seed)
    space = load_domain("walker2d").DESCRIPTOR_SPACE
    archive = GridArchive(space, network_config=domain_network("walker2d"), domain="walker2d",
                          config={"synthetic": True, "seed": seed})
    flat = rng.choice(int(np.prod(space.grid_shape)), size=num_elites, replace=False)
    cells = np.stack(np.unravel_index(flat, space.grid_shape), axis=-1)
    x = space.normalise_index(cells)
    performance = 20.0 * np.exp(-np.sum((x - 0.7) ** 2, axis=-1) / 0.5) + rng.normal(0, 0.3,
                                                                                      num_elites)
    cfg = domain_network("walker2d")
    snapshot = TensorDict({"actor": TensorDict.from_module(build_actor(cfg)),
                           "critic": TensorDict.from_module(build_critic(cfg))}).detach()
    archive.add(snapshot.expand(num_elites).clone(), performance, space.value(cells))
    archive.save(path)
    return path


def synthetic_robot(archive: GridArchive, *, seed: int = 0) -> Callable[[tuple], float]:
    """The map's landscape, crippled within 0.35 (normalised) of the map's best elite."""
    rng = np.random.default_rng(seed)
    space = archive.descriptor_space
    damaged_centre = space.normalise_index(np.asarray(archive.best().cell))

    def robot(cell: tuple) -> float:
        x = space.normalise_index(np.asarray(cell))
        damage = 0.9 * np.exp(-np.sum((x - damaged_centre) ** 2) / 0.35 ** 2)
        return float(archive.elite(cell).performance * (1.0 - damage) + rng.normal(0, 0.25))

    return robot


def simulated_robot(archive: GridArchive, *, scenario: str, seed: int = 0,
                    max_steps: int = 1000) -> Callable[[tuple], float]:
    """Runs the elite's actor for one episode in the damaged simulation: distance (m)."""
    env = make_env(archive.domain, scenario=scenario, seed=seed)

    def robot(cell: tuple) -> float:
        policy = actor_from_params(archive.network_config, archive.snapshot(cell)["actor"])
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            episode = env.rollout(max_steps, policy, break_when_any_done=True)
        return float(episode["next", "x_position"][-1, 0] - episode["x_position"][0, 0])

    return robot


def main(*, map_path: str | Path | None = None, robot: str | None = None,
         scenario: str = "L3", max_trials: int = 20, max_steps: int = 1000, seed: int = 0,
         smoke: bool = False, workdir: str | Path | None = None) -> dict:
    torch.set_num_threads(1)
    if map_path is None:  # the synthetic map goes to workdir (default: a new temp dir)
        map_path = write_synthetic_map(Path(workdir or tempfile.mkdtemp()) / "map", seed=seed)
    if smoke:
        max_steps = min(max_steps, 100)

    # 1. The map, from disk.
    archive = GridArchive.load(map_path)
    robot = robot or ("synthetic" if archive.config.get("synthetic") else "sim")
    columns = archive.as_columns()
    cells = [tuple(int(c) for c in row) for row in columns["cell"]]
    print(f"map {map_path}: {len(archive)} elites, best {archive.stats.obj_max:.2f} m")

    # 2. M-BOA over every elite: descriptors = grid cells scaled to [0, 1]^6, prior mean =
    #    the map's performance (mmprl_rl.adaptation.experiments.mboa_for_archive does the same).
    mboa = MBOA(archive.descriptor_space.normalise_index(columns["cell"]),
                columns["performance"], ids=cells, config="paper", max_trials=max_trials)

    # 3. The robot (a stand-in; on hardware this is "run it and measure").
    if robot == "synthetic":
        measure = synthetic_robot(archive, seed=seed)
    else:
        measure = simulated_robot(archive, scenario=scenario, seed=seed, max_steps=max_steps)

    # 4. The ask/tell loop.
    suggestions = []
    while not mboa.done:
        suggestion = mboa.suggest()                 # ask: which elite next?
        distance = measure(suggestion.id)           # the robot tries it
        observation = mboa.observe(distance)        # tell: what it did
        suggestions.append(suggestion)
        prior = archive.elite(suggestion.id, with_snapshot=False).performance
        print(f"trial {observation.trial:>2}: cell {suggestion.id}  map {prior:6.2f} m"
              f"  GP {suggestion.mean:6.2f} +- {suggestion.std:.2f}  measured {distance:6.2f} m"
              f"  (stop when best {observation.best_performance:.2f} >= "
              f"{mboa.config.alpha} x {observation.max_mean:.2f})")
    best = mboa.best
    print(f"stopped after {mboa.num_trials} trials ({mboa.stop_reason}): cell {best.id}, "
          f"{best.performance:.2f} m measured")
    return {"archive": archive, "map_path": Path(map_path), "mboa": mboa,
            "best_cell": best.id, "robot": robot,
            "suggestions": suggestions, "measure": measure}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--map", type=Path, default=None, help="a saved map directory")
    parser.add_argument("--robot", choices=("sim", "synthetic"), default=None)
    parser.add_argument("--scenario", default="L3", help="damage of the simulated robot")
    parser.add_argument("--max-trials", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="the test suite's budget")
    ns = parser.parse_args()
    main(map_path=ns.map, robot=ns.robot, scenario=ns.scenario, max_trials=ns.max_trials,
         seed=ns.seed, smoke=ns.smoke)
