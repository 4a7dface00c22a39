"""MMPRL vs MAP-Elites map creation at equal budgets (paper Sec. V-A, Fig. 3).

The paper plots both methods against the number of map updates. One map update costs the
two methods very different amounts of simulation: MMPRL's agents collect
``steps_per_iteration`` (1000) training steps and then run one evaluation episode per map
update, MAP-Elites runs one evaluation episode per map update and nothing else (its
random policies fall within tens of steps). So a comparison is made at two budgets, both
read from the runs' ``metrics.csv``:

* **equal map updates**: MAP-Elites' map after as many map updates as MMPRL's run made;
* **equal environment steps**: MAP-Elites' map after as many environment steps as MMPRL's
  run took (every step of every training and evaluation episode).

Each value is the last logged row at or below the budget (MAP-Elites logs every batch by
default); a budget the MAP-Elites run did not reach is flagged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mmprl_rl.archive.stats import DISTANCE_QD_OFFSET  # noqa: E402
from mmprl_rl.viz.plotting import save_figure  # noqa: E402

__all__ = ["BudgetComparison", "COMPARED", "DEFAULT_QD_OFFSET", "compare_at_budgets",
           "format_comparison", "plot_map_creation_by", "row_at"]

COMPARED = ("num_elites", "coverage", "qd_score", "qd_score_offset", "obj_max", "obj_mean",
            "obj_p50")
"""Columns compared at each budget (``qd_score_offset``: see :func:`compare_at_budgets`)."""

DEFAULT_QD_OFFSET = DISTANCE_QD_OFFSET
"""Offset of the re-based QD score (:data:`~mmprl_rl.archive.stats.DISTANCE_QD_OFFSET`)."""

_BUDGETS = ("map_updates", "env_steps")


def row_at(metrics: Mapping[str, np.ndarray], *, x: str, budget: float) -> dict[str, float]:
    """The last logged row whose ``x`` column is at or below ``budget``.

    Raises:
        KeyError: ``x`` is not a column.
        ValueError: No row is at or below the budget (the run's first row is beyond it).
    """
    if x not in metrics:
        raise KeyError(f"column {x!r} not in metrics; columns: {sorted(metrics)}")
    xs = np.asarray(metrics[x], dtype=np.float64)
    below = np.flatnonzero(xs <= budget)
    if below.size == 0:
        raise ValueError(f"no logged row with {x} <= {budget:g} (first row: {xs[0]:g})")
    i = int(below[-1])
    return {key: float(values[i]) for key, values in metrics.items()}


@dataclass(frozen=True)
class BudgetComparison:
    """Both methods at one budget.

    Attributes:
        budget: ``"map_updates"`` or ``"env_steps"``.
        value: The budget (MMPRL's final value of that column).
        mmprl: MMPRL's last row at or below the budget.
        map_elites: MAP-Elites' last row at or below the budget.
        reached: Whether the MAP-Elites run reached the budget (its last row is at or
            beyond it); when False its numbers are those of a smaller budget.
        note: Empty, or why MAP-Elites' row is not at the budget: ``"budget not
            reached"``, or ``"first logged row beyond the budget"`` (a budget smaller than
            one MAP-Elites batch: its first row is used).
    """

    budget: str
    value: float
    mmprl: dict[str, float]
    map_elites: dict[str, float]
    reached: bool
    note: str = ""

    def ahead(self) -> dict[str, bool]:
        """Per compared column: whether MMPRL's value is higher."""
        return {c: self.mmprl[c] > self.map_elites[c] for c in COMPARED}


def compare_at_budgets(mmprl: str | Path | Mapping[str, np.ndarray],
                       map_elites: str | Path | Mapping[str, np.ndarray], *,
                       qd_offset: float = DEFAULT_QD_OFFSET) -> list[BudgetComparison]:
    """Compares two runs at MMPRL's final map updates and at its final environment steps.

    Args:
        mmprl: MMPRL's ``metrics.csv`` (or its columns from
            :func:`~mmprl_rl.viz.plotting.read_metrics`).
        map_elites: MAP-Elites' ``metrics.csv`` (or columns).
        qd_offset: Offset of the re-based QD score added to each row as
            ``qd_score_offset = qd_score - num_elites * qd_offset`` (both runs' archives
            use the default offset 0, so their ``qd_score`` is the sum of distances).
    """
    def load(source: str | Path | Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        cols = dict(source) if isinstance(source, Mapping) else _read_metrics(source)
        cols["qd_score_offset"] = (np.asarray(cols["qd_score"], dtype=np.float64)
                                   - np.asarray(cols["num_elites"], np.float64) * qd_offset)
        return cols

    m, e = load(mmprl), load(map_elites)
    out = []
    for budget in _BUDGETS:
        value = float(m[budget][-1])
        reached = bool(float(e[budget][-1]) >= value)
        note = "" if reached else "budget not reached"
        try:
            row = row_at(e, x=budget, budget=value)
        except ValueError:
            row = {key: float(values[0]) for key, values in e.items()}
            note = "first logged row beyond the budget"
        out.append(BudgetComparison(budget=budget, value=value,
                                    mmprl=row_at(m, x=budget, budget=value), map_elites=row,
                                    reached=reached, note=note))
    return out


def format_comparison(comparisons: Sequence[BudgetComparison]) -> str:
    """A Markdown table of :func:`compare_at_budgets` (one row per budget and method)."""
    head = ("| budget | method | map updates | env steps | elites | coverage | QD score "
            "| QD score (offset) | best (m) | mean (m) | median (m) |")
    lines = [head, "|" + "---|" * 11]
    for c in comparisons:
        label = f"equal {c.budget.replace('_', ' ')} ({c.value:,.0f})"
        for name, row in (("MMPRL", c.mmprl), ("MAP-Elites", c.map_elites)):
            note = f" ({c.note})" if name == "MAP-Elites" and c.note else ""
            lines.append(
                f"| {label} | {name}{note} | {row['map_updates']:,.0f} | "
                f"{row['env_steps']:,.0f} | {row['num_elites']:,.0f} | "
                f"{100 * row['coverage']:.2f}% | {row['qd_score']:.1f} | "
                f"{row['qd_score_offset']:.1f} | "
                f"{row['obj_max']:.2f} | {row['obj_mean']:.2f} | {row['obj_p50']:.2f} |")
    return "\n".join(lines)


def _read_metrics(path: str | Path) -> dict[str, np.ndarray]:
    """A ``metrics.csv``'s columns (:func:`mmprl_rl.qd.records.read_csv`)."""
    from mmprl_rl.qd.records import read_csv  # imported on use: it loads the loop and torch

    return read_csv(path)


def plot_map_creation_by(runs: Mapping[str, str | Path], path: str | Path, *,
                         x: str = "env_steps") -> Path:
    """Fig. 3's two panels (occupancy ratio; median and 25-75% performance) against ``x``.

    :func:`mmprl_rl.viz.plotting.plot_map_creation` draws them against map updates, as the
    paper; this draws them against another logged column, e.g. environment steps.

    Args:
        runs: Label -> ``metrics.csv``.
        path: Output image.
        x: The column of the horizontal axis.
    """
    fig, (ax_cov, ax_perf) = plt.subplots(1, 2, figsize=(10, 3.6))
    for label, metrics_path in runs.items():
        m = _read_metrics(metrics_path)
        if x not in m:
            raise KeyError(f"{metrics_path}: no column {x!r}; columns: {sorted(m)}")
        ax_cov.plot(m[x], 100 * m["coverage"], label=label)
        line, = ax_perf.plot(m[x], m["obj_p50"], label=label)
        ax_perf.fill_between(m[x], m["obj_p25"], m["obj_p75"], color=line.get_color(),
                             alpha=0.25)
    xlabel = x.replace("_", " ")
    ax_cov.set(xlabel=xlabel, ylabel="occupancy ratio (%)")
    ax_perf.set(xlabel=xlabel, ylabel="performance (m): median, 25-75%")
    for ax in (ax_cov, ax_perf):
        ax.set_xscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)
