"""Re-evaluated map statistics: the map's best elites re-run on fresh episodes.

A map keeps, per cell, the best evaluation it was ever offered (Algorithm 1's
``simu(mu')`` is one episode from a random initial state), so its stored best is the
luckiest episode of thousands and optimistic. The corrected statistics that QDax and PPGA
report re-run elites; :func:`reevaluate` does that for the ``top`` best elites by stored
distance: each is run for ``episodes`` noise-free episodes on task seeds the run never used
(:data:`REEVALUATION_SEED` onwards; training and evaluation seeds are 32-bit values drawn
from the run's seed), in the map's own task (e.g. the hexapod's stairs), and summarised by
its median (robust to the odd fall) and mean.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mmprl_rl.archive.stats import best_first

__all__ = ["REEVALUATION_SEED", "Reevaluation", "reevaluate"]

REEVALUATION_SEED = 1_000_000
"""First task seed of re-evaluation episodes (episode ``j`` uses ``seed + j``)."""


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
    from mmprl_rl.envs import load_domain, make_dm_env
    from mmprl_rl.evaluation import evaluate_actors
    from mmprl_rl.networks import build_actor

    if top < 1 or episodes < 1:
        raise ValueError(f"reevaluate: top and episodes must be >= 1, got top={top}, "
                         f"episodes={episodes}")
    if len(archive) == 0:
        raise ValueError("reevaluate: the map is empty")
    if task_kwargs is None:
        task_kwargs = dict((archive.config or {}).get("task_kwargs") or {})
    columns = archive.as_columns()
    order = best_first(columns["performance"])[:top]
    cells = columns["cell"][order]
    actors = torch.stack([archive.snapshot(tuple(int(c) for c in cell))["actor"]
                          for cell in cells]).repeat_interleave(episodes, dim=0)
    envs = [make_dm_env(archive.domain, scenario=scenario, seed=seed + j, **task_kwargs)
            for _ in cells for j in range(episodes)]
    result = evaluate_actors(build_actor(archive.network_config), actors, envs,
                             load_domain(archive.domain), max_steps=max_steps)
    return Reevaluation(cells=cells, stored=columns["performance"][order],
                        distances=np.asarray(result.performance).reshape(len(cells), episodes))
