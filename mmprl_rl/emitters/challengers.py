"""Challengers: a candidate measures itself before it may evict a measured elite.

With ``remeasure.top > 0`` the map's top elites hold the median of fresh episodes
(:mod:`mmprl_rl.emitters.remeasure`), while every new candidate is one episode, the best
of whatever luck it had. Compared as they are, a lucky episode evicts a walker that was
measured: in the Walker2D demo with 16 one-episode children a round, 171 of 860
re-measured elites gave their cell to a candidate that re-measured lower, and the
re-evaluated best fell from 18.6 to 13.3 m (docs/results.md, "Re-measuring the top of the
map"). The comparison is unfair, not the measure.

With ``remeasure.challengers = C > 0`` the rule is made fair. At the end of a round's
``ask``, every one-episode candidate whose cell holds a measured elite (one measured
before the round, or re-measured in it) and whose episode beats that elite's median is a
*challenger*: it is taken out of the round's candidates and held, the ``C`` best of them
by their episode (the rest are dropped; on the map they would have needed a measure they
cannot get). The next round it runs ``remeasure.episodes`` fresh episodes, in the same
lockstep run as that round's children and re-measures, and is offered after the round's
other candidates as its median episode (rank ``ceil(K / 2)``, with that episode's
descriptor), stored with ``remeasured_episodes = K`` when it enters. Its entry episode is
left out of the median: it was chosen for being good. A measured candidate is compared
as it is, median against median, and it is not held again.

A challenger counts as a map update when it is offered, after its measure, so a round
offers ``agents + children - held + measured`` candidates. The rule is a form of the
re-sampling of MAP-Elites with re-sampling (Justesen et al. 2019) spent only where a
measured elite is at stake.

Measured, it does not pay in the 2-core Walker2D demo: with the top 50 re-measured and
at most 4 challengers, a round cost 1.45 times as much (the measures nearly double the
children's episodes in the driver), and at equal run time the map held 718 elites with a
re-evaluated best of 15.2 m against 901 and 20.3 m without (docs/results.md,
"Challengers of measured elites"). Off (``C = 0``) in every preset.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from mmprl_rl.envs import (
    BatchedDomainEnv,
    load_domain,
    restore_simulation_rngs,
    simulation_rngs,
    simulation_seed,
)
from mmprl_rl.evaluation import EvaluationResult, MedianJob
from mmprl_rl.networks import build_actor, run_network
from mmprl_rl.qd.emitter import Candidates, Remeasured

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.emitters.remeasure import RemeasureConfig
    from mmprl_rl.qd.config import RunConfig

__all__ = ["Challengers", "measured_cell_bests"]


def measured_cell_bests(archive: GridArchive, remeasured: Remeasured | None) -> np.ndarray:
    """The median each measured cell's elite holds, flat over the grid (NaN where the
    cell is empty or its elite is one entry episode), after the round's re-measures
    ``remeasured`` are stored."""
    best = np.full(archive.num_cells, np.nan)
    columns = archive.as_columns()
    shape = archive.grid_shape
    measured = columns["remeasured_episodes"] > 0
    if np.any(measured):
        flat = np.ravel_multi_index(tuple(columns["cell"][measured].T), shape)
        best[flat] = columns["performance"][measured]
    if remeasured is not None and len(remeasured):
        flat = np.ravel_multi_index(tuple(np.asarray(remeasured.cells, np.int64).T), shape)
        best[flat] = remeasured.performance
    return best


def _rows(candidates: Candidates, rows: np.ndarray) -> dict[str, Any]:
    """The per-candidate fields of ``candidates`` at ``rows``."""
    index = torch.as_tensor(rows, dtype=torch.long)
    return {"snapshots": candidates.snapshots[index].clone(),
            "performance": candidates.performance[rows].copy(),
            "raw_descriptor": candidates.raw_descriptor[rows].copy(),
            "episode_return": candidates.episode_return[rows].copy(),
            "agent_id": candidates.agent_id[rows].copy(),
            "iteration": candidates.iteration[rows].copy()}


class Challengers:
    """Holds the round's challengers and measures them the next round (module
    docstring).

    Challenger ``i`` runs its episodes in simulations ``i * episodes ..`` of its own,
    seeded apart from every other, so the map depends on the seed only.

    Args:
        run: The run's configuration (its domain, scenario, task and networks).
        config: ``challengers`` (held at most a round) and ``episodes`` (each).
    """

    def __init__(self, run: RunConfig, config: RemeasureConfig) -> None:
        if config.challengers < 1:
            raise ValueError(f"Challengers needs remeasure.challengers >= 1, got "
                             f"{config.challengers}")
        self.capacity = config.challengers
        self.episodes = config.episodes
        self.domain = load_domain(run.domain)
        self.actor_template = build_actor(run_network(run))
        self.envs = BatchedDomainEnv(run.domain, self.capacity * self.episodes,
                                     scenario=run.scenario,
                                     seed=simulation_seed(run.seed, "challengers"),
                                     **run.task_kwargs).envs
        self.held: dict[str, Any] | None = None

    def __len__(self) -> int:
        return 0 if self.held is None else len(self.held["performance"])

    def hold(self, candidates: Candidates, archive: GridArchive
             ) -> tuple[Candidates, dict[str, float]]:
        """Takes the challengers out of the round's ``candidates`` (read against
        ``archive``, the map as it stood before the round, and the round's re-measures).

        Returns:
            ``(kept, stats)``: the other candidates, in their order; the round's
            ``challengers_held`` and ``challengers_dropped`` counts.

        Raises:
            RuntimeError: If the last round's challengers were not measured yet.
        """
        if self.held is not None:
            raise RuntimeError("Challengers.hold: the last round's challengers are still held")
        n = len(candidates)
        if n == 0:
            return candidates, {"challengers_held": 0.0, "challengers_dropped": 0.0}
        one_episode = (np.ones(n, bool) if candidates.measured_episodes is None
                       else np.asarray(candidates.measured_episodes) == 0)
        coords = archive.descriptor_space.index(candidates.raw_descriptor)
        cells = np.ravel_multi_index(tuple(coords.T), archive.grid_shape)
        bar = measured_cell_bests(archive, candidates.remeasured)[cells]
        challenging = one_episode & ~np.isnan(bar) & (candidates.performance > np.nan_to_num(bar))
        rows = np.flatnonzero(challenging)
        # The best first (a stable sort: among equals the earlier candidate).
        held = rows[np.argsort(-candidates.performance[rows], kind="stable")[:self.capacity]]
        held.sort()
        stats = {"challengers_held": float(held.size),
                 "challengers_dropped": float(rows.size - held.size)}
        if not rows.size:
            return candidates, stats
        if held.size:
            self.held = _rows(candidates, held)
        keep = np.flatnonzero(~challenging)
        kept_fields = _rows(candidates, keep)
        measured = (None if candidates.measured_episodes is None
                    else np.asarray(candidates.measured_episodes)[keep].copy())
        kept = dataclasses.replace(candidates, **kept_fields, measured_episodes=measured,
                                   train_stats=dict(candidates.train_stats))
        return kept, stats

    def job(self) -> MedianJob | None:
        """The held challengers' fresh episodes as one job of a lockstep run (None when
        none are held)."""
        if self.held is None:
            return None
        k = len(self)
        return MedianJob(self.held["snapshots"]["actor"], self.envs[:k * self.episodes],
                         self.episodes)

    def offer(self, evaluated: tuple[EvaluationResult, EvaluationResult] | None
              ) -> tuple[Candidates | None, dict[str, float]]:
        """The measured challengers as candidates, from :meth:`job`'s ``(median, every)``
        (None when there was no job), and forgets them.

        Returns:
            ``(candidates, stats)``: each challenger as its median episode with
            ``measured_episodes = episodes`` (None when none were held); the round's
            ``challengers_measured`` count and, when there were any, ``challenger_drop``,
            the mean of entry minus median distance (m).
        """
        if self.held is None or evaluated is None:
            return None, {"challengers_measured": 0.0}
        median, every = evaluated
        held, self.held = self.held, None
        k = len(held["performance"])
        stats = {"challengers_measured": float(k),
                 "challenger_drop": float(np.mean(held["performance"] - median.performance))}
        out = Candidates(snapshots=held["snapshots"], performance=median.performance.copy(),
                         raw_descriptor=median.raw_descriptor.copy(),
                         episode_return=median.episode_return.copy(),
                         env_steps=int(every.steps.sum()), agent_id=held["agent_id"],
                         iteration=held["iteration"],
                         train_stats={"physics_errors": float(every.physics_errors)},
                         measured_episodes=np.full(k, self.episodes, dtype=np.int64))
        return out, stats

    def state_dict(self) -> dict[str, Any]:
        """Every simulation's RNG and the held challengers."""
        return {"env_rng": simulation_rngs(self.envs),
                "held": self.held}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: If the checkpoint measured its challengers in another number of
                simulations (another ``challengers`` or ``episodes``).
        """
        restore_simulation_rngs(self.envs, state["env_rng"], what="measures its challengers",
                                settings=f"remeasure.challengers {self.capacity}, episodes "
                                         f"{self.episodes}")
        self.held = state["held"]
