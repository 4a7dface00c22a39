"""Statistics of a behaviour-performance map, with the quality-diversity field's names.

``coverage`` is a fraction in [0, 1] and ``qd_score = sum(performance - qd_offset)``
(pyribs' conventions; QDax adds its offset and reports coverage in percent:
:func:`qd_score_qdax`). ``obj_std`` is the population standard deviation and the
percentiles use numpy's linear interpolation; on an empty map the ``obj_*`` fields and
the best elite are None. docs/archive.md gives the definitions and the libraries' sources.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["DISTANCE_QD_OFFSET", "ArchiveStats", "best_first", "compute_stats", "qd_score_pyribs",
           "qd_score_qdax"]


def best_first(performance: np.ndarray) -> np.ndarray:
    """Indices of ``performance`` from the best down, ties the earlier first: the order of
    "the map's N best elites" (``[:N]`` of it, on ``GridArchive.as_columns()``'s slot
    order) for the re-evaluation and the re-measures alike."""
    return np.argsort(-np.asarray(performance, dtype=np.float64), kind="stable")


@dataclass(frozen=True)
class ArchiveStats:
    """Statistics of a behaviour-performance map (paper Sec. II-B-1, Fig. of map creation).

    Attributes:
        num_elites: Number of occupied cells.
        num_cells: Number of cells of the grid.
        coverage: ``num_elites / num_cells`` (a fraction, not a percentage).
        qd_score: ``sum(performance - qd_offset)`` over the elites (pyribs convention).
        norm_qd_score: ``qd_score / num_cells``.
        qd_offset: The offset used for ``qd_score``.
        obj_max: Highest performance, or None when empty.
        obj_min: Lowest performance, or None when empty.
        obj_mean: Mean performance, or None when empty.
        obj_std: Population standard deviation (ddof=0) of performance, or None.
        obj_p25: 25th percentile of performance (linear interpolation), or None.
        obj_p50: Median performance, or None.
        obj_p75: 75th percentile of performance, or None.
        best_cell: Grid coordinates of the best elite (first in insertion order among
            equals), or None.
        best_performance: Its performance (equals ``obj_max``), or None.
        map_updates: Number of candidates offered to the map so far (the paper's "map
            updates").
    """

    num_elites: int
    num_cells: int
    coverage: float
    qd_score: float
    norm_qd_score: float
    qd_offset: float
    obj_max: float | None
    obj_min: float | None
    obj_mean: float | None
    obj_std: float | None
    obj_p25: float | None
    obj_p50: float | None
    obj_p75: float | None
    best_cell: tuple[int, ...] | None
    best_performance: float | None
    map_updates: int

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for loggers; ``best_cell`` as a list)."""
        data = asdict(self)
        if self.best_cell is not None:
            data["best_cell"] = list(self.best_cell)
        return data


DISTANCE_QD_OFFSET = -20.0
"""QD-score offset for maps whose performance is a distance walked (m): below every
distance measured in our Walker2D maps (the lowest seen: -13.2 m, a MAP-Elites policy
thrown backwards; docs/baselines.md). An offset below every performance makes the QD
score grow with every new cell, which the archive's default offset 0 does not when
distances are negative (docs/archive.md). Used by the baseline comparison's re-based QD
score and by the map report."""


def qd_score_pyribs(performance: np.ndarray, offset: float = 0.0) -> float:
    """pyribs' QD score: ``sum(performance - offset)`` over the elites (offset subtracted)."""
    performance = np.asarray(performance, dtype=np.float64)
    return float(np.sum(performance - offset))


def qd_score_qdax(performance: np.ndarray, qd_offset: float = 0.0) -> float:
    """QDax's QD score: ``sum(performance) + qd_offset * num_elites`` (offset added)."""
    performance = np.asarray(performance, dtype=np.float64)
    return float(np.sum(performance) + qd_offset * performance.size)


def compute_stats(performance: np.ndarray, cells: np.ndarray, *, num_cells: int,
                  qd_offset: float, map_updates: int) -> ArchiveStats:
    """Statistics of the elites' performances.

    Args:
        performance: Performance of each elite in insertion (slot) order, shape ``(n,)``.
        cells: Grid coordinates of each elite, shape ``(n, ndim)``.
        num_cells: Number of cells of the grid.
        qd_offset: Offset subtracted from each performance in the QD score.
        map_updates: Candidates offered so far.
    """
    performance = np.asarray(performance, dtype=np.float64)
    n = int(performance.size)
    qd = qd_score_pyribs(performance, qd_offset)
    if n == 0:
        return ArchiveStats(num_elites=0, num_cells=num_cells, coverage=0.0, qd_score=0.0,
                            norm_qd_score=0.0, qd_offset=float(qd_offset), obj_max=None,
                            obj_min=None, obj_mean=None, obj_std=None, obj_p25=None,
                            obj_p50=None, obj_p75=None, best_cell=None, best_performance=None,
                            map_updates=int(map_updates))
    best = int(np.argmax(performance))  # first maximum: earliest slot among equals
    p25, p50, p75 = np.percentile(performance, [25.0, 50.0, 75.0])
    return ArchiveStats(
        num_elites=n, num_cells=int(num_cells), coverage=n / num_cells, qd_score=qd,
        norm_qd_score=qd / num_cells, qd_offset=float(qd_offset),
        obj_max=float(performance[best]), obj_min=float(performance.min()),
        obj_mean=float(performance.mean()), obj_std=float(performance.std(ddof=0)),
        obj_p25=float(p25), obj_p50=float(p50), obj_p75=float(p75),
        best_cell=tuple(int(c) for c in cells[best]), best_performance=float(performance[best]),
        map_updates=int(map_updates))
