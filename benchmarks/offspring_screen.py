"""How many new cells would genetic children of a map's elites add? A screen, no training.

    python benchmarks/offspring_screen.py --map runs/walker_long_v2_s0/map --children 320
    python benchmarks/offspring_screen.py --map MAP --operator gaussian --std 0.01
    python benchmarks/offspring_screen.py --map MAP --parents frontier
    python benchmarks/offspring_screen.py --map MAP --operator pg --pg-steps 100

Draws parents uniformly from the saved map, makes children with the iso+line operator
(:func:`mmprl_rl.emitters.iso_line_parameters`, the default scales of
:class:`~mmprl_rl.emitters.IsoLineConfig`) or MAP-Elites' Gaussian mutation
(:func:`mmprl_rl.emitters.gaussian.mutate_parameters`), runs one noise-free episode each
in the map's own scenario and task (its ``config.json``: e.g. the hexapod's stairs), and
offers them, in order, to a copy of the map's cells (the map on disk is not changed).
Prints the children's new cells and improved cells per child, their median distance and
the share that walks at least 5 m, and the seconds the evaluations took: compare the
new cells per child with the rate at which a run's own candidates still found new cells
(its ``metrics.csv``) to judge whether children are worth their episode.

``--parents frontier`` draws each child's first parent ``x`` with a weight equal to the
number of empty cells beside its cell (one step along one descriptor entry,
:meth:`~mmprl_rl.archive.GridArchive.empty_neighbours`, the emitter's
``iso_line.parents = "frontier"``) instead of uniformly: do children of elites at the edge
of the map find more new cells? (On the Walker2D `long` map: 1.75 times the new cells a
child, from small counts; docs/results.md "Parents at the frontier".)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from types import ModuleType

    import torch
    from tensordict import TensorDictBase
    from torch import nn

    from mmprl_rl.archive import GridArchive
    from mmprl_rl.networks import NetworkConfig

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", required=True, help="a saved map directory")
    parser.add_argument("--children", type=int, default=320, help="children to evaluate")
    parser.add_argument("--operator", choices=("isoline", "gaussian", "pg"), default="isoline")
    parser.add_argument("--iso-sigma", type=float, default=None)
    parser.add_argument("--line-sigma", type=float, default=None)
    parser.add_argument("--std", type=float, default=0.01, help="Gaussian mutation's std")
    parser.add_argument("--parents", choices=("uniform", "frontier"), default="uniform",
                        help="how the first parent is drawn (module docstring)")
    parser.add_argument("--pg-steps", type=int, default=100, help="pg: Adam steps a child")
    parser.add_argument("--pg-lr", type=float, default=1e-3, help="pg: the actor's step size")
    parser.add_argument("--pg-batch", type=int, default=256, help="pg: states a step")
    parser.add_argument("--pg-state-policies", type=int, default=32,
                        help="pg: elites whose episode gives the states")
    parser.add_argument("--batch", type=int, default=16, help="children run in lockstep")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    if args.children < 1 or args.batch < 1:
        parser.error(f"--children and --batch must be >= 1, got {args.children} and "
                     f"{args.batch}")
    if args.pg_steps < 0 or args.pg_batch < 1 or args.pg_state_policies < 1 or not args.pg_lr > 0:
        parser.error(f"--pg-steps must be >= 0, --pg-batch and --pg-state-policies >= 1 and "
                     f"--pg-lr > 0, got {args.pg_steps}, {args.pg_batch}, "
                     f"{args.pg_state_policies} and {args.pg_lr:g}")

    import torch

    from mmprl_rl.archive import GridArchive
    from mmprl_rl.emitters import IsoLineConfig, iso_line_parameters
    from mmprl_rl.emitters.gaussian import mutate_parameters, parameter_keys
    from mmprl_rl.envs import BatchedDomainEnv, load_domain
    from mmprl_rl.evaluation import evaluate_actors
    from mmprl_rl.networks import build_actor

    torch.set_num_threads(1)
    archive = GridArchive.load(args.map)
    domain = load_domain(archive.domain)
    actor = build_actor(archive.network_config)
    keys = parameter_keys(actor)
    defaults = IsoLineConfig()
    iso = defaults.iso_sigma if args.iso_sigma is None else args.iso_sigma
    line = defaults.line_sigma if args.line_sigma is None else args.line_sigma
    generator = torch.Generator().manual_seed(args.seed)
    task = archive.config  # the map's own scenario and task (e.g. the hexapod's stairs)
    envs = BatchedDomainEnv(archive.domain, args.batch, scenario=task.get("scenario", "N"),
                            seed=args.seed + 1000, **task.get("task_kwargs", {})).envs
    best = {tuple(e.cell): e.performance for e in archive}
    states = None
    if args.operator == "pg":
        states = episode_states(archive, actor, domain, envs, args.pg_state_policies,
                                generator=generator)
    weights = None
    if args.parents == "frontier":
        weights = archive.empty_neighbours()
        if not weights.any():
            parser.error("--parents frontier: no elite of this map has an empty neighbour")
    new = improved = 0
    distances: list[float] = []
    seconds = 0.0
    while len(distances) < args.children:
        n = min(args.batch, args.children - len(distances))
        parents = archive.sample(n, generator=generator, weights=weights).snapshots
        first = parents["actor"]
        if args.operator == "pg":
            children = policy_gradient_children(parents, archive.network_config, states,
                                                steps=args.pg_steps, lr=args.pg_lr,
                                                batch=args.pg_batch, generator=generator)
        elif args.operator == "isoline":
            second = archive.sample(n, generator=generator).snapshots["actor"]
            children = iso_line_parameters(first, second, keys, iso_sigma=iso,
                                           line_sigma=line, generator=generator)
        else:
            children = mutate_parameters(first, keys, std=args.std, generator=generator)
        t0 = time.perf_counter()
        result = evaluate_actors(actor, children, envs[:n], domain)
        seconds += time.perf_counter() - t0
        for distance, descriptor in zip(result.performance, result.raw_descriptor,
                                        strict=True):
            cell = archive.cell_of(descriptor)
            distances.append(float(distance))
            if cell not in best:
                new += 1
            elif distance > best[cell]:
                improved += 1
            else:
                continue
            best[cell] = float(distance)
    walked = np.asarray(distances)
    what = {"isoline": f"iso+line (iso {iso:g}, line {line:g})",
            "gaussian": f"gaussian (std {args.std:g})",
            "pg": f"policy gradient on the parent's critic ({args.pg_steps} steps, lr "
                  f"{args.pg_lr:g}, batch {args.pg_batch}, states of "
                  f"{args.pg_state_policies} elites' episodes)"}[args.operator]
    what += f", {args.parents} parents"
    k = len(distances)
    print(f"{what} on {args.map} ({len(archive)} elites; scenario "
          f"{task.get('scenario', 'N')}, task {task.get('task_kwargs', {})}): {k} children, "
          f"new cells "
          f"{new} ({new / k:.3f} a child), improved {improved} ({improved / k:.3f}); median "
          f"child {np.median(walked):.2f} m, {np.mean(walked >= 5):.0%} walk >= 5 m; "
          f"evaluation {seconds:.1f} s ({seconds / k:.3f} s a child)")
    return 0


def episode_states(archive: GridArchive, actor: nn.Module, domain: ModuleType,
                   envs: list, policies: int, *, generator: torch.Generator) -> torch.Tensor:
    """The observations of one noise-free episode of each of ``policies`` random elites."""
    import torch

    from mmprl_rl.evaluation import evaluate_actors

    out: list[torch.Tensor] = []
    for start in range(0, policies, len(envs)):
        n = min(len(envs), policies - start)
        params = archive.sample(n, generator=generator).snapshots["actor"]
        episodes = evaluate_actors(actor, params, envs[:n], domain,
                                   transitions=True).transitions
        out += [episode["observation"] for episode in episodes]
    return torch.cat(out)


def policy_gradient_children(parents: TensorDictBase, network_config: NetworkConfig,
                             states: torch.Tensor, *, steps: int, lr: float, batch: int,
                             generator: torch.Generator) -> TensorDictBase:
    """Each parent's actor after ``steps`` Adam steps on ``-Q(s, mu(s))`` of its own
    critic (:func:`~mmprl_rl.emitters.policy_gradient_actors`), each step on ``batch``
    states drawn from ``states``."""
    import torch

    from mmprl_rl.emitters import policy_gradient_actors

    m = parents.batch_size[0]
    rows = torch.randint(len(states), (steps, m, batch), generator=generator)
    return policy_gradient_actors(parents["actor"], parents["critic"], network_config,
                                  states[rows], lr=lr)


if __name__ == "__main__":
    raise SystemExit(main())
