"""The paper's figures, redrawn from logged results (matplotlib, headless).

- :func:`plot_map_creation`: occupancy ratio and performance (median with the 25-75
  percentile band) of the map vs the number of map updates (paper Fig. 3);
- :func:`plot_adaptation`: per scenario, boxplots of post-adaptation performance with the
  map's initial policy as a star (and standalone DDPG policies as crosses), and boxplots
  of the number of trials (paper Figs. 5 and 8);
- :func:`plot_trial_curves`: best performance so far vs trials for several rho (Fig. 7).

And the project's own map-quality curves: :func:`plot_map_quality` for one run,
:func:`plot_quality_comparison` for several side by side.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_adaptation", "save_figure", "plot_map_creation", "plot_map_quality",
           "plot_quality_comparison", "plot_trial_curves", "read_metrics", "read_run"]


def read_metrics(path: str | Path) -> dict[str, np.ndarray]:
    """Reads a run's ``metrics.csv`` into float columns (empty cells become NaN);
    :func:`mmprl_rl.qd.records.read_csv`."""
    from mmprl_rl.qd.records import read_csv  # imported on use: it loads the loop and torch

    return read_csv(path)


def read_run(run_dir: str | Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray] | None]:
    """A run's ``metrics.csv`` columns and ``reevaluation.csv`` columns (``None`` if none);
    :func:`mmprl_rl.qd.records.read_run`.

    Raises:
        FileNotFoundError: ``run_dir`` holds no ``metrics.csv``.
    """
    from mmprl_rl.qd.records import read_run as read

    return read(run_dir)


def plot_map_creation(runs: Mapping[str, str | Path], path: str | Path) -> Path:
    """Paper Fig. 3 from the ``metrics.csv`` of one or more runs (label -> file)."""
    fig, (ax_cov, ax_perf) = plt.subplots(1, 2, figsize=(10, 3.6))
    for label, metrics_path in runs.items():
        m = read_metrics(metrics_path)
        x = m["map_updates"]
        ax_cov.plot(x, 100 * m["coverage"], label=label)
        line, = ax_perf.plot(x, m["obj_p50"], label=label)
        ax_perf.fill_between(x, m["obj_p25"], m["obj_p75"], color=line.get_color(), alpha=0.25)
    ax_cov.set(xlabel="map updates", ylabel="occupancy ratio (%)")
    ax_perf.set(xlabel="map updates", ylabel="performance (m): median, 25-75%")
    for ax in (ax_cov, ax_perf):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)


def plot_map_quality(run_dir: str | Path, path: str | Path, *, title: str = "") -> Path:
    """Elites, stored best and re-evaluated best of one run against wall time and env steps.

    Reads the run's ``metrics.csv`` and ``reevaluation.csv`` (written by
    :class:`~mmprl_rl.qd.QDLoop`; the re-evaluated best is the highest median over fresh
    episodes of the map's best elites, :func:`mmprl_rl.sim.reevaluation.reevaluate`).
    """
    metrics, fresh = read_run(run_dir)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, (x, label, scale) in zip(axes, (("wall_time", "run wall time (min)", 60.0),
                                            ("env_steps", "env steps (M)", 1e6)), strict=True):
        ax.plot(metrics[x] / scale, metrics["num_elites"], color="tab:blue")
        ax.set_xlabel(label)
        ax.set_ylabel("elites", color="tab:blue")
        right = ax.twinx()
        right.plot(metrics[x] / scale, metrics["obj_max"], color="tab:orange",
                   label="stored best")
        if fresh is not None:
            right.plot(fresh[x] / scale, fresh["best_median"], "o-", color="tab:green",
                       label="re-evaluated best (median)")
            right.plot(fresh[x] / scale, fresh["mean_of_medians"], "s--", color="tab:olive",
                       label="re-evaluated mean of the best")
        right.set_ylabel("distance (m)")
        right.legend(loc="upper left", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_quality_comparison(runs: Mapping[str, str | Path], path: str | Path, *,
                            title: str = "") -> Path:
    """Elites and re-evaluated distances of several runs (label -> run directory).

    Four panels: elites (top) and the re-evaluated best median (solid) and mean of the
    medians (dashed) of the map's best elites (bottom), against the loop's run time
    (left) and env steps (right), one colour a run.

    Raises:
        FileNotFoundError: a run directory holds no ``metrics.csv``.
    """
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.4), sharex="col")
    for label, run_dir in runs.items():
        metrics, fresh = read_run(run_dir)
        for col, (x, scale) in enumerate((("wall_time", 60.0), ("env_steps", 1e6))):
            line, = axes[0, col].plot(metrics[x] / scale, metrics["num_elites"], label=label)
            if fresh is not None:
                axes[1, col].plot(fresh[x] / scale, fresh["best_median"], "o-", ms=3,
                                  color=line.get_color(), label=f"{label}: best")
                axes[1, col].plot(fresh[x] / scale, fresh["mean_of_medians"], "--",
                                  color=line.get_color(), label=f"{label}: mean of the best")
    for col, label in enumerate(("run wall time (min)", "env steps (M)")):
        axes[1, col].set_xlabel(label)
    axes[0, 0].set_ylabel("elites")
    axes[1, 0].set_ylabel("re-evaluated distance (m)")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_adaptation(post: Mapping[str, Sequence[float]], trials: Mapping[str, Sequence[int]],
                    path: str | Path, *, initial: Mapping[str, float] | None = None,
                    baselines: Mapping[str, Sequence[float]] | None = None,
                    title: str = "") -> Path:
    """Boxplots per scenario of post-adaptation performance and of trials (Figs. 5, 8).

    Args:
        post: Scenario -> post-adaptation performances of the runs.
        trials: Scenario -> trial counts of the runs.
        path: Output image.
        initial: Scenario -> performance of the map's initial (best) policy (a star).
        baselines: Scenario -> performances of standalone DDPG policies (crosses).
        title: Figure title.
    """
    names = list(post)
    pos = np.arange(1, len(names) + 1)
    fig, (ax_p, ax_t) = plt.subplots(2, 1, figsize=(max(6, 0.55 * len(names) + 2), 6.5),
                                     sharex=True)
    ax_p.boxplot([list(post[n]) for n in names], positions=pos, widths=0.6)
    if initial:
        ax_p.scatter(pos, [initial.get(n, np.nan) for n in names], marker="*", s=120,
                     color="tab:orange", zorder=3, label="initial policy")
    if baselines:
        for i, n in enumerate(names):
            values = list(baselines.get(n, ()))
            ax_p.scatter([pos[i]] * len(values), values, marker="x", color="tab:red",
                         zorder=3, label="DDPG" if i == 0 else None)
    ax_p.set_ylabel("distance after adaptation (m)")
    ax_p.grid(alpha=0.3)
    if initial or baselines:
        ax_p.legend(loc="best", fontsize=8)
    ax_t.boxplot([list(trials[n]) for n in names], positions=pos, widths=0.6)
    ax_t.set_ylabel("trials")
    ax_t.set_xticks(pos, names, rotation=60)
    ax_t.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_trial_curves(curves: Mapping[str, Mapping[float, Sequence[Sequence[float]]]],
                      path: str | Path) -> Path:
    """Best performance so far vs trial, mean over runs, one line per rho (Fig. 7).

    Args:
        curves: Scenario -> rho -> per-run lists of best-so-far performance.
        path: Output image.
    """
    fig, axes = plt.subplots(1, len(curves), figsize=(5 * len(curves), 3.6), squeeze=False)
    for ax, (scenario, by_rho) in zip(axes[0], curves.items(), strict=True):
        for rho, runs in sorted(by_rho.items()):
            length = max(len(r) for r in runs)
            padded = np.array([list(r) + [r[-1]] * (length - len(r)) for r in runs])
            ax.plot(np.arange(1, length + 1), padded.mean(axis=0), label=f"rho={rho:g}")
        ax.set(title=scenario, xlabel="trials", ylabel="best distance so far (m)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)


def save_figure(fig: plt.Figure, path: str | Path, *, dpi: int = 120,
                bbox_inches: str | None = None) -> Path:
    """Writes ``fig`` to ``path`` (its folder made if needed), closes it, returns the path:
    the one way every figure of the project is saved."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches=bbox_inches)
    plt.close(fig)
    return path
