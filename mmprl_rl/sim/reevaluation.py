"""Fresh episodes of a map's best elites: statistics to trust, and a corrected map.

A map keeps, per cell, the best evaluation it was ever offered (Algorithm 1's
``simu(mu')`` is one episode from a random initial state), so its stored best is the
luckiest episode of thousands and optimistic. Two uses of fresh noise-free episodes, in
the map's own task (e.g. the hexapod's stairs), with one seeding rule: episode ``j`` of
every elite runs on task seed ``base + j``, a seed no run uses (training and evaluation
seeds are 32-bit values drawn from the run's seed):

* :func:`reevaluate` (base :data:`REEVALUATION_SEED`): the corrected statistics that QDax
  and PPGA report, the ``top`` best elites by stored distance summarised by their median
  (robust to the odd fall) and mean; the map is not changed;
* :func:`remeasure_top` (base :data:`REMEASURE_SEED`): a finished map's top corrected in
  place, each elite's stored distance replaced by the median of its fresh episodes, for
  M-BOA, whose prior mean is the map (``recipes/remeasure_map.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mmprl_rl.archive.stats import best_first

__all__ = ["REEVALUATION_SEED", "REMEASURE_SEED", "Reevaluation", "pending_top_elites",
           "reevaluate", "remeasure_top"]

REEVALUATION_SEED = 1_000_000
"""First task seed of re-evaluation episodes (episode ``j`` uses ``seed + j``)."""

REMEASURE_SEED = 2_000_000
"""First task seed of re-measure episodes: apart from :data:`REEVALUATION_SEED`'s, so the
statistics after a correction are not measured on the episodes that made it."""


@dataclass(frozen=True)
class Reevaluation:
    """Fresh episodes of a map's best elites.

    Attributes:
        cells: Grid coordinates of the re-run elites, by stored distance descending,
            ``(top, ndim)``.
        stored: Their stored distances ``(top,)``.
        distances: Fresh distances ``(top, episodes)``.
    """

    cells: np.ndarray
    stored: np.ndarray
    distances: np.ndarray

    @property
    def medians(self) -> np.ndarray:
        """Per elite, the median fresh distance."""
        return np.median(self.distances, axis=1)

    @property
    def means(self) -> np.ndarray:
        """Per elite, the mean fresh distance."""
        return self.distances.mean(axis=1)

    @property
    def best_median(self) -> float:
        """The highest per-elite median: the map's re-evaluated best."""
        return float(self.medians.max())

    @property
    def best_cell(self) -> tuple[int, ...]:
        """The cell of :attr:`best_median`."""
        return tuple(int(c) for c in self.cells[int(np.argmax(self.medians))])

    @property
    def mean_of_medians(self) -> float:
        """Mean over the re-run elites of their medians."""
        return float(self.medians.mean())

    @property
    def mean_of_means(self) -> float:
        """Mean over the re-run elites of their means."""
        return float(self.means.mean())

    @property
    def optimism(self) -> float:
        """Mean of stored minus median fresh distance: how optimistic the stored values are."""
        return float((self.stored - self.medians).mean())

    def summary(self) -> dict[str, Any]:
        """JSON-ready numbers: ``top``, ``episodes``, ``best_median``, ``best_cell``,
        ``mean_of_medians``, ``mean_of_means``, ``stored_best``, ``optimism``."""
        return {"top": int(len(self.cells)), "episodes": int(self.distances.shape[1]),
                "best_median": self.best_median, "best_cell": list(self.best_cell),
                "mean_of_medians": self.mean_of_medians, "mean_of_means": self.mean_of_means,
                "stored_best": float(self.stored.max()), "optimism": self.optimism}


def reevaluate(archive: Any, *, top: int = 20, episodes: int = 5,
               seed: int = REEVALUATION_SEED, max_steps: int | None = None,
               scenario: str = "N", task_kwargs: dict[str, Any] | None = None
               ) -> Reevaluation:
    """Re-runs the ``top`` best elites of ``archive`` for ``episodes`` fresh episodes each.

    Args:
        archive: A :class:`~mmprl_rl.archive.GridArchive` (with actor snapshots).
        top: Elites to re-run, by stored distance (all of them if the map holds fewer).
        episodes: Episodes per elite; episode ``j`` of every elite uses task seed
            ``seed + j`` (the same initial states for all elites).
        seed: First task seed.
        max_steps: Episode cap (None: the domain's ``EPISODE_STEPS``).
        scenario: The scenario to run them in (default: the intact robot).
        task_kwargs: The task's options (None: the map's own, from its run
            configuration, e.g. the hexapod's ``{"terrain": "stairs"}``).

    Raises:
        ValueError: ``top`` or ``episodes`` below 1, or an empty map.
    """
    if top < 1 or episodes < 1:
        raise ValueError(f"reevaluate: top and episodes must be >= 1, got top={top}, "
                         f"episodes={episodes}")
    if len(archive) == 0:
        raise ValueError("reevaluate: the map is empty")
    columns = archive.as_columns()
    order = best_first(columns["performance"])[:top]
    cells = columns["cell"][order]
    distances = fresh_distances(archive, cells, episodes=episodes, seed=seed,
                                max_steps=max_steps, scenario=scenario,
                                task_kwargs=task_kwargs)
    return Reevaluation(cells=cells, stored=columns["performance"][order], distances=distances)


def fresh_distances(archive: Any, cells: np.ndarray, *, episodes: int, seed: int,
                    max_steps: int | None = None, scenario: str = "N",
                    task_kwargs: dict[str, Any] | None = None) -> np.ndarray:
    """The distances ``(m, episodes)`` of the elites in ``cells`` on fresh episodes, all in
    one lockstep run; episode ``j`` of every elite on task seed ``seed + j`` (module
    docstring); ``task_kwargs`` None: the map's own."""
    from domains.common import load_domain
    from mmprl_rl.networks import build_actor
    from mmprl_rl.sim.envs import make_dm_env
    from mmprl_rl.sim.evaluation import evaluate_actors

    if task_kwargs is None:
        task_kwargs = dict((archive.config or {}).get("task_kwargs") or {})
    actors = torch.stack([archive.snapshot(tuple(int(c) for c in cell))["actor"]
                          for cell in cells]).repeat_interleave(episodes, dim=0)
    envs = [make_dm_env(archive.domain, scenario=scenario, seed=seed + j, **task_kwargs)
            for _ in cells for j in range(episodes)]
    result = evaluate_actors(build_actor(archive.network_config), actors, envs,
                             load_domain(archive.domain), max_steps=max_steps)
    return np.asarray(result.performance).reshape(len(cells), episodes)


def pending_top_elites(archive: Any, *, top: int, limit: int) -> np.ndarray:
    """Grid coordinates ``(m, ndim)`` of the elites among the ``top`` best by stored
    performance that were never re-measured, best first, at most ``limit`` of them
    (ties: the earlier inserted first)."""
    columns = archive.as_columns()
    order = best_first(columns["performance"])[:top]
    pending = order[columns["remeasured_episodes"][order] == 0][:limit]
    return columns["cell"][pending]


def remeasure_top(archive: Any, *, top: int = 50, episodes: int = 3, batch: int = 8,
                  seed: int = REMEASURE_SEED, scenario: str = "N",
                  task_kwargs: dict[str, Any] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Re-measures a finished map's top in place until every one of its ``top`` best
    elites is measured (a lucky elite that sinks lets the next one in), ``batch`` at a
    time: each stored distance becomes the median episode's (rank ``ceil(episodes / 2)``,
    :func:`~mmprl_rl.sim.evaluation.median_episode`) of its fresh episodes
    (:meth:`~mmprl_rl.archive.GridArchive.remeasure`).

    Returns:
        ``(cells, stored, remeasured)``: every elite measured, in the order measured, its
        stored performance before and its median after.

    Raises:
        ValueError: ``top``, ``episodes`` or ``batch`` below 1.
    """
    from mmprl_rl.sim.evaluation import median_episode

    for name, value in (("top", top), ("episodes", episodes), ("batch", batch)):
        if value < 1:
            raise ValueError(f"remeasure_top: {name} must be >= 1, got {value}")
    cells, stored, after = [], [], []
    while len(pending := pending_top_elites(archive, top=top, limit=batch)):
        distances = fresh_distances(archive, pending, episodes=episodes, seed=seed,
                                    scenario=scenario, task_kwargs=task_kwargs)
        medians = distances[np.arange(len(pending)), median_episode(distances)]
        stored += [archive.elite(tuple(int(c) for c in cell), with_snapshot=False).performance
                   for cell in pending]
        archive.remeasure(pending, medians, episodes=episodes)
        cells.append(pending)
        after.append(medians)
    ndim = len(archive.grid_shape)
    return (np.concatenate(cells) if cells else np.zeros((0, ndim), np.int64),
            np.asarray(stored, dtype=np.float64),
            np.concatenate(after) if after else np.zeros(0))
