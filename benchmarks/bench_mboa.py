"""Time (and peak memory) M-BOA spends per trial, on hexapod-sized maps.

A trial inside M-BOA is: condition the GP on the newest observation, then evaluate
``mu_t + kappa * sigma_t`` on every elite and take the argmax (paper Sec. II-B-2). Three ways
of computing the posterior over all N elites are compared:

* ``incremental``: what :class:`mmprl_rl.adaptation.MBOA` uses, an exact rank-one update of
  the posterior marginals, O(N t) per trial.
* ``gpytorch-diag``: GPyTorch's exact prediction of the same model with only the diagonal
  of the test covariance built (``ExactMapGP.predict_marginals``, the test oracle in
  ``tests/mboa_oracle.py``), O(N t^2) per trial.
* ``gpytorch-full``: GPyTorch's default ``model(x).variance``, which evaluates the full
  N x N test covariance; run at N = 1,000 and 2,000 and extrapolated by (15,625 / N)^2.

``--scaling-study`` instead runs M-BOA on synthetic damaged maps (a hexapod-like best of
25 m, noisy evaluations) with performances normalised (the default) or in raw units, the
evidence for the normalisation decision in ``docs/adaptation.md``.

Every configuration runs in a fresh process so that its peak resident memory can be read.

Usage::

    python -m benchmarks.bench_mboa              # N = 2,500 and 15,625; t = 1, 10, 50
    python -m benchmarks.bench_mboa --quick      # fewer repeats
    python -m benchmarks.bench_mboa --full-at-hexapod-size   # + one 15,625 full-covariance call
    python -m benchmarks.bench_mboa --scaling-study
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing as mp
import os
import resource
import statistics
import time

import numpy as np

HEXAPOD_CELLS = 5**6  # 15,625


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def _map(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    grid = np.array(list(itertools.product(range(5), repeat=6)), dtype=np.float64) / 4.0
    rows = np.sort(rng.choice(len(grid), size=n, replace=False)) if n < len(grid) else None
    x = grid if rows is None else grid[rows]
    return x, rng.uniform(0.0, 25.0, size=len(x))


def _worker(kind: str, n: int, checkpoints: tuple[int, ...], repeats: int, queue) -> None:
    import torch

    torch.set_num_threads(1)
    from mmprl_rl.adaptation import MBOA
    from tests.mboa_oracle import exact_gp_of

    x, prior = _map(n)
    damaged = prior * np.random.default_rng(1).uniform(0.1, 1.0, size=len(prior))
    t_max = max(checkpoints)
    base = _rss_mb()
    times: dict[int, list[float]] = {t: [] for t in checkpoints}
    cpu: dict[int, list[float]] = {t: [] for t in checkpoints}
    for _ in range(repeats):
        mboa = MBOA(x, prior, alpha=None, max_trials=t_max + 1)
        gp = exact_gp_of(mboa) if kind != "incremental" else None
        for t in range(1, t_max + 1):
            s = mboa.suggest()
            if kind == "incremental":
                start, start_cpu = time.perf_counter(), time.process_time()
                mboa.observe(float(damaged[s.index]))
                mboa.suggest()
                elapsed = time.perf_counter() - start
            else:
                mboa.observe(float(damaged[s.index]))
                # the exact GP's training data = M-BOA's trials (GPyTorch's caches reset)
                gp.set_observations([o.index for o in mboa.history],
                                    [o.performance / mboa.performance_scale
                                     for o in mboa.history])
                start, start_cpu = time.perf_counter(), time.process_time()
                if kind == "gpytorch-diag":
                    mean, var = gp.predict_marginals()
                else:
                    with torch.no_grad():
                        post = gp(gp.inputs)
                        mean, var = post.mean, post.variance
                int(torch.argmax(mean + mboa.config.kappa * var.clamp_min(0).sqrt()))
                elapsed = time.perf_counter() - start
            elapsed_cpu = time.process_time() - start_cpu
            if t in times:
                times[t].append(elapsed)
                cpu[t].append(elapsed_cpu)
    queue.put({"kind": kind, "n": n,
               "ms": {t: 1e3 * statistics.median(v) for t, v in times.items()},
               "cpu_ms": {t: 1e3 * statistics.median(v) for t, v in cpu.items()},
               "extra_peak_mb": _peak_mb() - base})


def _run(kind: str, n: int, checkpoints: tuple[int, ...], repeats: int) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_worker, args=(kind, n, checkpoints, repeats, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def _damaged_world(seed: int, *, penalty: float, best: float = 25.0):
    """70% of a 5^4 grid; a broad best region on the high side of one axis, a smaller one on
    the low side; the damage multiplies performance by ``penalty`` on the high side."""
    rng = np.random.default_rng(seed)
    grid = np.array(list(itertools.product(range(5), repeat=4))) / 4.0
    x = grid[rng.random(len(grid)) < 0.7]
    axis = int(rng.integers(4))
    c0, c1 = rng.uniform(0.2, 0.8, size=(2, 4))
    c0[axis], c1[axis] = rng.uniform(0.75, 1.0), rng.uniform(0.0, 0.25)
    bump0 = np.exp(-((x - c0) ** 2).sum(-1) / (2 * 0.35**2))
    bump1 = np.exp(-((x - c1) ** 2).sum(-1) / (2 * 0.2**2))
    prior = 10 * bump0 + 7 * bump1 + rng.normal(0.0, 0.2, size=len(x))
    truth = prior * np.where(x[:, axis] > 0.5, penalty, 1.0)
    factor = best / prior.max()
    return x, prior * factor, truth * factor, rng


def scaling_study(seeds: int = 100, eval_noise: float = 0.25) -> None:
    """Normalised vs raw-unit GP on synthetic damaged maps (noisy evaluations, in metres)."""
    import torch

    torch.set_num_threads(1)
    from mmprl_rl.adaptation import MBOA, run_adaptation

    print(f"{seeds} synthetic damaged maps (best map elite 25 m), evaluation noise sd "
          f"{eval_noise} m; mean over maps")
    quality_head = "true perf of best / true max"
    print(f"{'penalty':<7} {'preset':<32} {'performance_scale':<18} {'trials':>7} "
          f"{quality_head:>28} {'distinct elites tried':>22}")
    presets = {"paper": {}, "ite": {}, "paper, no alpha stop, 20 trials":
               {"alpha": None, "max_trials": 20}}
    for penalty, preset, scale in itertools.product((0.15, 0.6), presets, (None, 1.0)):
        trials, quality, distinct = [], [], []
        for seed in range(seeds):
            x, prior, truth, rng = _damaged_world(seed, penalty=penalty)
            result = run_adaptation(
                MBOA(x, prior, config=preset.split(",")[0], performance_scale=scale,
                     **presets[preset]),
                lambda i, t=truth, r=rng: float(t[i] + r.normal(0.0, eval_noise)))
            trials.append(result.num_trials)
            quality.append(truth[result.best.index] / truth.max())
            distinct.append(len({o.index for o in result.history}))
        label = "max|P| (default)" if scale is None else "1.0 (raw metres)"
        print(f"{penalty:<7} {preset:<32} {label:<18} {np.mean(trials):>7.1f} "
              f"{np.mean(quality):>28.3f} {np.mean(distinct):>22.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="1 repeat instead of 5")
    parser.add_argument("--full-at-hexapod-size", action="store_true",
                        help="also run GPyTorch's full-covariance path once at N=15,625, t=1 "
                             "(needs ~7 GB free memory)")
    parser.add_argument("--scaling-study", action="store_true",
                        help="normalised vs raw-unit GP on synthetic damaged maps")
    args = parser.parse_args()
    if args.scaling_study:
        scaling_study()
        return
    repeats = 1 if args.quick else 5
    checkpoints = (1, 10, 50)

    rows = []
    for kind in ("incremental", "gpytorch-diag"):
        for n in (2500, HEXAPOD_CELLS):
            rows.append(_run(kind, n, checkpoints, repeats))
    for n in (1000, 2000):
        rows.append(_run("gpytorch-full", n, (1, 10), 1))
    full = rows[-1]
    if args.full_at_hexapod_size:
        rows.append(_run("gpytorch-full", HEXAPOD_CELLS, (1,), 1))

    print(f"M-BOA time per trial (GP update + UCB argmax over all N elites), 1 torch thread, "
          f"median of {repeats} runs: wall time, then CPU time of the process (robust to "
          f"other jobs on the machine); extra peak RSS over the process after setup")
    head = "  ".join(f"t={t:>2} [ms]" for t in checkpoints)
    print(f"{'posterior':<15} {'N':>6}  wall {head}  cpu {head}  {'peak +MB':>8}")
    for r in rows:
        cols = []
        for key in ("ms", "cpu_ms"):
            cols.append("  ".join(f"{r[key][t]:>9.2f}" if t in r[key] else f"{'-':>9}"
                                  for t in checkpoints))
        print(f"{r['kind']:<15} {r['n']:>6}       {cols[0]}      {cols[1]}  "
              f"{r['extra_peak_mb']:>8.0f}")

    factor = (HEXAPOD_CELLS / full["n"]) ** 2
    full_ms = full["ms"][10] * factor
    inc = next(r for r in rows if r["kind"] == "incremental" and r["n"] == HEXAPOD_CELLS)
    diag = next(r for r in rows if r["kind"] == "gpytorch-diag" and r["n"] == HEXAPOD_CELLS)
    print(f"\ngpytorch-full extrapolated to N={HEXAPOD_CELLS} (x{factor:.1f}, t=10): "
          f"~{full_ms:.0f} ms per trial (rough: cache effects grow with N); one dense "
          f"N x N float64 copy is {8 * HEXAPOD_CELLS**2 / 2**30:.2f} GiB")
    print(f"ratio full/diag at N={HEXAPOD_CELLS}, t=10: ~{full_ms / diag['ms'][10]:.0f}x; "
          f"full/incremental: ~{full_ms / inc['ms'][10]:.0f}x; "
          f"diag/incremental at t=50: {diag['ms'][50] / inc['ms'][50]:.1f}x")
    print(f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
