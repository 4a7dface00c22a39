"""Re-measuring the top of the map: the elites that a single lucky episode put there.

A cell keeps the best episode it was offered (Algorithm 1's ``p' > p``), and an episode
is a noisy measure of a policy: a walker that usually falls after 3 m sometimes walks
20 m. The top of a map is therefore mostly such lucky episodes (docs/results.md: with 16
one-episode children a round, the Walker2D demo's 20 best elites by stored distance were
13 lucky children, and the walker that re-runs at 18.5 m had dropped out of them). That
misleads three readers of the map: the re-evaluated statistics (the 20 best by stored
distance), the later candidates (which must beat a lucky number to enter), and M-BOA,
whose prior mean is the map (on the Walker2D long map its first trial, the stored best,
walked 0.5 m).

Each round :class:`TopRemeasurement` takes, among the map's ``top`` elites by stored
performance, the ones whose performance is still the one they entered with
(``remeasured_episodes == 0``), at most ``per_round`` of them from the best down, and
re-runs each for ``episodes`` fresh noise-free episodes. Their median replaces the
stored performance (:meth:`~mmprl_rl.archive.GridArchive.remeasure`); the entry episode
is left out of it, since it was selected for being good. The elite keeps its cell,
descriptor and snapshot; only the number changes, and a lucky one sinks to where it
walks (but a lower number is an easier bar for the next candidate: below). This is
re-evaluation of the incumbents, the noise-aware rule of MAP-Elites with re-sampling
(Justesen et al. 2019) and the "archive re-evaluation" of Flageat et al. (2023), spent
only where it matters: at the top.

The elites are measured in the driver, beside the round's iso+line children and while
the agents run, in simulations of their own seeded apart from every other; they read the
map as it stood before the round, and the loop stores the measures before it offers the
round's candidates. So the map depends on the seed only.

Measured, it does not pay during a run: a re-measured elite holds its median, the next
candidate for its cell is a single episode, and a lucky one evicts it. In the Walker2D
demo with 16 one-episode children a round, 171 of 860 re-measured elites gave their cell
to a candidate that re-measured lower, and the re-evaluated best was 13.3 m against 18.6
m without (docs/results.md, "Re-measuring the top of the map"). With
``challengers > 0`` a candidate must measure itself before it may evict a measured elite
(:mod:`mmprl_rl.emitters.challengers`). Both stay options, off in every preset.
On a finished map no candidate follows: there :func:`remeasure_top`
(``recipes/remeasure_map.py``) only corrects.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from mmprl_rl.archive.stats import best_first
from mmprl_rl.config import Config
from mmprl_rl.envs import (
    BatchedDomainEnv,
    load_domain,
    restore_simulation_rngs,
    simulation_rngs,
    simulation_seed,
)
from mmprl_rl.evaluation import EvaluationResult, MedianJob, evaluate_median_jobs
from mmprl_rl.networks import build_actor, run_network
from mmprl_rl.qd.emitter import Remeasured

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.qd.config import RunConfig

__all__ = ["RemeasureConfig", "TopRemeasurement", "pending_top_elites", "remeasure_top"]


@dataclass(frozen=True)
class RemeasureConfig(Config):
    """Which elites are re-measured each round, and with how many episodes.

    Attributes:
        top: The map's ``top`` best elites by stored performance are watched (0: none,
            the paper's Algorithm 1).
        per_round: At most this many of them are re-measured a round, the best first.
        episodes: Fresh episodes per elite; their median (rank ``ceil(episodes / 2)``)
            becomes its stored performance. Also the episodes of each challenger.
        challengers: At most this many one-episode candidates that would evict a
            measured elite are held a round and measured the next, before they may
            (0: none, a lucky episode evicts a measured elite;
            :mod:`mmprl_rl.emitters.challengers`).
    """

    top: int = 0
    per_round: int = 2
    episodes: int = 3
    challengers: int = 0

    def __post_init__(self) -> None:
        for name, least in (("top", 0), ("per_round", 1), ("episodes", 1),
                            ("challengers", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"remeasure.{name} must be an integer >= {least}, got "
                                 f"{value!r}")
        if self.challengers and not self.top:
            raise ValueError(f"remeasure.challengers {self.challengers} needs remeasure.top "
                             f">= 1 (no elite is measured otherwise), got top 0")


def pending_top_elites(archive: GridArchive, *, top: int, limit: int) -> np.ndarray:
    """Grid coordinates ``(m, ndim)`` of the elites among the ``top`` best by stored
    performance that were never re-measured, best first, at most ``limit`` of them
    (ties: the earlier inserted first)."""
    columns = archive.as_columns()
    order = best_first(columns["performance"])[:top]
    pending = order[columns["remeasured_episodes"][order] == 0][:limit]
    return columns["cell"][pending]


class TopRemeasurement:
    """Re-measures the map's top elites that entered on their own episode (module
    docstring).

    Args:
        run: The run's configuration (its domain, scenario, task and networks).
        config: Which elites and how many episodes.
    """

    def __init__(self, run: RunConfig, config: RemeasureConfig) -> None:
        if config.top < 1:
            raise ValueError(f"TopRemeasurement needs remeasure.top >= 1, got {config.top}")
        self.config = config
        self.domain = load_domain(run.domain)
        self.actor_template = build_actor(run_network(run))
        self.envs = BatchedDomainEnv(run.domain, config.per_round * config.episodes,
                                     scenario=run.scenario,
                                     seed=simulation_seed(run.seed, "remeasure"),
                                     **run.task_kwargs).envs

    def measure(self, archive: GridArchive) -> tuple[Remeasured, dict[str, float], int]:
        """Re-runs the round's pending top elites of ``archive`` (read only).

        Returns:
            ``(remeasured, stats, env_steps)``: the measures; the round's
            ``elites_remeasured`` count and, when there were any, ``remeasure_drop``, the
            mean of stored minus re-measured performance (m), and the episodes'
            ``physics_errors``; the steps the episodes took.
        """
        cells, job = self.job(archive)
        if job is None:
            return self.result(archive, cells, None)
        return self.result(archive, cells,
                           evaluate_median_jobs(self.actor_template, [job], self.domain)[0])

    def job(self, archive: GridArchive) -> tuple[np.ndarray, MedianJob | None]:
        """The round's pending top elites (:func:`pending_top_elites`) and their episodes
        as one job of a lockstep run (None when there are none)."""
        cfg = self.config
        cells = pending_top_elites(archive, top=cfg.top, limit=cfg.per_round)
        if not len(cells):
            return cells, None
        actors = torch.stack([archive.snapshot(tuple(cell))["actor"] for cell in cells])
        return cells, MedianJob(actors, self.envs[:len(cells) * cfg.episodes], cfg.episodes)

    def result(self, archive: GridArchive, cells: np.ndarray,
               evaluated: tuple[EvaluationResult, EvaluationResult] | None
               ) -> tuple[Remeasured, dict[str, float], int]:
        """:meth:`measure`'s return for ``cells`` from :meth:`job`'s ``(median, every)``
        (None when there was no job)."""
        episodes = self.config.episodes
        stats = {"elites_remeasured": float(len(cells))}
        if evaluated is None:
            return (Remeasured(cells=cells, performance=np.zeros(0), episodes=episodes),
                    stats, 0)
        median, every = evaluated
        stored = np.array([archive.elite(tuple(cell), with_snapshot=False).performance
                           for cell in cells])
        stats["remeasure_drop"] = float(np.mean(stored - median.performance))
        stats["physics_errors"] = float(every.physics_errors)
        return (Remeasured(cells=cells, performance=median.performance.copy(),
                           episodes=episodes), stats, int(every.steps.sum()))

    def state_dict(self) -> dict[str, Any]:
        """Every simulation's RNG."""
        return {"env_rng": simulation_rngs(self.envs)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: If the checkpoint re-measured in another number of simulations
                (another ``per_round`` or ``episodes``).
        """
        cfg = self.config
        restore_simulation_rngs(self.envs, state["env_rng"], what="re-measures its elites",
                                settings=f"remeasure.per_round {cfg.per_round}, episodes "
                                         f"{cfg.episodes}")


def remeasure_top(archive: GridArchive, run: RunConfig, config: RemeasureConfig
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Re-measures a finished map's top in place until every one of its ``config.top``
    best elites is measured (a lucky elite that sinks lets the next one in), at most
    ``config.per_round`` at a time (``recipes/remeasure_map.py``).

    Args:
        archive: The map; changed in place (:meth:`~mmprl_rl.archive.GridArchive.remeasure`).
        run: The run that made it (its domain, scenario, task, networks and seed).
        config: Which elites and how many episodes each (``top >= 1``).

    Returns:
        ``(cells, stored, remeasured)``: every elite measured, in the order measured, its
        stored performance before and its median after.
    """
    measurer = TopRemeasurement(run, config)
    cells, stored, after = [], [], []
    while True:
        measured, _, _ = measurer.measure(archive)
        if not len(measured):
            break
        stored += [archive.elite(tuple(c), with_snapshot=False).performance
                   for c in measured.cells]
        archive.remeasure(measured.cells, measured.performance, episodes=measured.episodes)
        cells.append(measured.cells)
        after.append(measured.performance)
    ndim = len(archive.grid_shape)
    return (np.concatenate(cells) if cells else np.zeros((0, ndim), np.int64),
            np.asarray(stored, dtype=np.float64),
            np.concatenate(after) if after else np.zeros(0))
