"""Finished runs side by side at equal run time and at equal rounds, re-evaluated.

    python tools/compare_runs.py --run demo=runs/A --run children32=runs/B \\
        --minutes 30 40 --rounds 250 500 --figure docs/img/compare.png

Reads each run's ``metrics.csv`` and ``reevaluation.csv`` (written by
:class:`~mmprl_rl.qd.QDLoop`) and prints one row per run and budget: the last logged
round within the budget (``--minutes`` of the loop's own run time, ``wall_time``, which
leaves out re-evaluations and restarts; or ``--rounds``), its elites, QD score and stored
best, and the latest re-evaluation at or before that round (the map's best elites re-run
on fresh episodes: best median and mean of the medians, :mod:`mmprl_rl.sim.reevaluation`).
A run re-evaluated every few rounds (``--set loop.reevaluate_every=25``) gives
re-evaluated numbers close to any budget; the re-evaluation's own round is printed, so a
stale one shows. With ``--figure`` it also draws elites and the re-evaluated best of
every run against run time and env steps (:func:`mmprl_rl.viz.plotting.plot_quality_comparison`).

Run times compare only between runs on one machine in one session, with nothing heavy
beside them: the speed of a shared machine moves by a quarter between sessions.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mmprl_rl.viz.plotting import plot_quality_comparison, read_run


class BudgetRow(NamedTuple):
    """One run's map at a budget: its last logged round within it, and the latest
    re-evaluation at or before that round (``None`` fields when there is none)."""

    round: int
    minutes: float
    env_steps: float
    elites: int
    qd_score: float
    stored_best: float
    reevaluated_round: int | None
    best_median: float | None
    mean_of_medians: float | None


def at_budget(metrics: dict[str, np.ndarray], fresh: dict[str, np.ndarray] | None, *,
              minutes: float | None = None, rounds: int | None = None) -> BudgetRow | None:
    """The run at a budget of run time (minutes) or of rounds; ``None`` if its first
    logged round is already past it.

    Raises:
        ValueError: neither or both budgets given.
    """
    if (minutes is None) == (rounds is None):
        raise ValueError("give one budget: minutes or rounds")
    within = (metrics["wall_time"] <= 60.0 * minutes if minutes is not None
              else metrics["round"] <= rounds)
    if not within.any():
        return None
    k = int(np.flatnonzero(within)[-1])
    row_round = int(metrics["round"][k])
    fresh_round = best = mean = None
    if fresh is not None and (fresh["round"] <= row_round).any():
        j = int(np.flatnonzero(fresh["round"] <= row_round)[-1])
        fresh_round = int(fresh["round"][j])
        best, mean = float(fresh["best_median"][j]), float(fresh["mean_of_medians"][j])
    return BudgetRow(round=row_round, minutes=float(metrics["wall_time"][k]) / 60.0,
                     env_steps=float(metrics["env_steps"][k]),
                     elites=int(metrics["num_elites"][k]),
                     qd_score=float(metrics["qd_score"][k]),
                     stored_best=float(metrics["obj_max"][k]),
                     reevaluated_round=fresh_round, best_median=best, mean_of_medians=mean)


def _run(text: str) -> tuple[str, Path]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"--run needs LABEL=RUN_DIR, got {text!r}")
    return label, Path(path)


def _format(label: str, budget: str, row: BudgetRow | None) -> str:
    if row is None:
        return f"| {label} | {budget} | before the first logged round | | | | | |"
    fresh = ("not re-evaluated" if row.best_median is None else
             f"{row.best_median:.2f} / {row.mean_of_medians:.2f} (round {row.reevaluated_round})")
    return (f"| {label} | {budget} | {row.round} | {row.minutes:.1f} | "
            f"{row.env_steps / 1e6:.2f} | {row.elites:,} | {row.qd_score:,.0f} | "
            f"{row.stored_best:.2f} | {fresh} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=_run, action="append", required=True,
                        help="LABEL=RUN_DIR (repeatable)")
    parser.add_argument("--minutes", type=float, nargs="*", default=[],
                        help="budgets of run time")
    parser.add_argument("--rounds", type=int, nargs="*", default=[], help="budgets of rounds")
    parser.add_argument("--figure", type=Path, default=None, help="also draw the curves here")
    args = parser.parse_args(argv)
    for value in args.minutes:
        if not value > 0:
            parser.error(f"--minutes {value}: a budget must be above 0")
    for value in args.rounds:
        if value < 1:
            parser.error(f"--rounds {value}: a budget must be at least 1")
    runs = {}
    for label, path in args.run:
        if label in runs:
            parser.error(f"--run {label}=...: the label is given twice")
        try:
            runs[label] = read_run(path)
        except (FileNotFoundError, ValueError) as error:
            parser.error(f"--run {label}={path}: {error}")
    budgets = [(f"{m:g} min", {"minutes": m}) for m in args.minutes] + \
              [(f"round {r}", {"rounds": r}) for r in args.rounds]
    if not budgets:  # the end of every run
        budgets = [("the end", {"rounds": 2**62})]
    print("| run | budget | round | run time (min) | env steps (M) | elites | QD score | "
          "stored best (m) | re-evaluated best / mean (m) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, budget in budgets:
        for label, (metrics, fresh) in runs.items():
            print(_format(label, name, at_budget(metrics, fresh, **budget)))
    if args.figure is not None:
        print(f"figure: {plot_quality_comparison({k: p for k, p in args.run}, args.figure)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
