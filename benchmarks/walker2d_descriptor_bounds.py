"""Measures where Walker2D descriptors land, to choose and check the descriptor bounds.

The paper (III-A-2) quantises each of the six joint-angle sums "uniformly to 5 values
between the min and max value of the entry" without giving the values. This script runs
families of controllers in scenario N and reports, per family, the spread of the raw
descriptor, the fraction inside ``domains.walker2d.DESCRIPTOR_SPACE`` and how the grid
cells spread:

* ``random``: uniform random actions in [-1, 1]^6 (falls within a few dozen steps);
* ``sine``: open-loop sine torques, random amplitude / frequency / phase / offset;
* ``pd_cem``: closed-loop PD tracking of sine joint targets with torso-pitch feedback on
  the hips, parameters found by a small cross-entropy search for survival + distance
  (the search is part of this script, seeded, so the numbers are reproducible);
* ``pd_variants``: random perturbations of the ``pd_cem`` gaits (amplitude, phase, offset,
  frequency, each leg separately), i.e. many different gaits, most of which keep walking.

Every run is seeded (``--seed``) and deterministic. ``--json`` saves every episode's
steps, distance and raw descriptor; ``--rescore`` scores such a file against the current
``DESCRIPTOR_SPACE`` (e.g. after changing the bounds) without re-running anything.

Usage::

    .venv/bin/python benchmarks/walker2d_descriptor_bounds.py --json out.json  # ~5 min
    .venv/bin/python benchmarks/walker2d_descriptor_bounds.py --rescore out.json
    .venv/bin/python benchmarks/walker2d_descriptor_bounds.py --quick  # seconds
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from domains.walker2d import (  # noqa: E402
    CONTROL_TIMESTEP,
    DESCRIPTOR_LABELS,
    DESCRIPTOR_SPACE,
    load,
    raw_descriptor,
)

Controller = Callable[[int, np.ndarray], np.ndarray]

# PD gait parameter vector: right-leg offsets b(3), amplitudes A(3), phases ph(3) (the left
# leg is the same half a period later), frequency f, kp, kd, torso gain kt, torso rate kdt.
PD_LOW = np.array([-1, -1, -0.4, 0, 0, 0, 0, 0, 0, 0.5, 0.5, 0, -5, -1], dtype=float)
PD_HIGH = np.array([0, 0, 0.4, 0.6, 0.6, 0.6, *(3 * [2 * np.pi]), 2.0, 5, 0.5, 5, 1],
                   dtype=float)


def pd_gait(v: np.ndarray, *, left: np.ndarray | None = None) -> Controller:
    """PD tracking of sine joint targets; ``left`` optionally gives the left leg its own
    (b, A, ph) instead of the right leg's shifted by half a period."""
    b3, a3, ph3 = v[0:3], v[3:6], v[6:9]
    if left is None:
        left = np.concatenate([b3, a3, ph3 + np.pi])
    b = np.concatenate([b3, left[0:3]])
    amp = np.concatenate([a3, left[3:6]])
    ph = np.concatenate([ph3, left[6:9]])
    f, kp, kd, kt, kdt = v[9:14]

    def act(n: int, obs: np.ndarray) -> np.ndarray:
        q, qd, ang, angv = obs[2:8], obs[11:17], obs[1], obs[10]
        target = b + amp * np.sin(2 * np.pi * f * n * CONTROL_TIMESTEP + ph)
        a = kp * (target - q) - kd * qd
        a[[0, 3]] += kt * ang + kdt * angv
        return np.clip(a, -1.0, 1.0)

    return act


def open_loop_sine(amp: np.ndarray, f: float, ph: np.ndarray, b: np.ndarray) -> Controller:
    def act(n: int, obs: np.ndarray) -> np.ndarray:
        return np.clip(amp * np.sin(2 * np.pi * f * n * CONTROL_TIMESTEP + ph) + b, -1, 1)

    return act


def random_actions(rng: np.random.Generator) -> Controller:
    def act(n: int, obs: np.ndarray) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, 6)

    return act


class Runner:
    """Runs one episode of a controller in scenario N; returns (steps, distance, raw)."""

    def __init__(self) -> None:
        self.env = load("walk", scenario="N", random=0)

    def __call__(self, controller: Controller, seed: int) -> tuple[int, float, np.ndarray]:
        self.env.task.random.seed(seed)  # the reset noise of episode
        ts = self.env.reset()
        x0 = float(ts.observation["x_position"][0])
        behavior, n = [], 0
        while not ts.last() or n == 0:
            ts = self.env.step(controller(n, ts.observation["observation"]))
            behavior.append(ts.observation["behavior"])
            n += 1
        return n, float(ts.observation["x_position"][0]) - x0, raw_descriptor(np.stack(behavior))


def cem(run: Runner, rng: np.random.Generator, *, generations: int, popsize: int = 40,
        elites: int = 8, distance_weight: float = 300.0) -> np.ndarray:
    """Cross-entropy search of a PD gait for steps + distance_weight * distance."""
    mu, sd = (PD_LOW + PD_HIGH) / 2, (PD_HIGH - PD_LOW) / 3
    for _ in range(generations):
        pop = np.clip(mu + sd * rng.standard_normal((popsize, mu.size)), PD_LOW, PD_HIGH)
        fit = []
        for v in pop:
            steps, dx, _ = run(pd_gait(v), seed=0)
            fit.append(steps + distance_weight * dx)
        best = pop[np.argsort(fit)[-elites:]]
        mu, sd = best.mean(axis=0), best.std(axis=0) + 0.02 * (PD_HIGH - PD_LOW)
    return mu


def perturb(v: np.ndarray, rng: np.random.Generator) -> Controller:
    """A different gait near ``v``: each leg gets its own scaled amplitude, offset and
    phase shifts; the frequency changes by up to +-30 %."""
    w = v.copy()
    w[9] = np.clip(v[9] * rng.uniform(0.7, 1.3), PD_LOW[9], PD_HIGH[9])
    legs = []
    for shift in (0.0, np.pi):
        b = np.clip(v[0:3] + rng.uniform(-0.3, 0.3, 3), PD_LOW[0:3], PD_HIGH[0:3])
        amp = np.clip(v[3:6] * rng.uniform(0.3, 1.7, 3), 0.0, 1.0)
        ph = v[6:9] + shift + rng.uniform(-0.6, 0.6, 3)
        legs.append(np.concatenate([b, amp, ph]))
    w[0:9] = legs[0]
    return pd_gait(w, left=legs[1])


def summarise(name: str, rows: list[tuple[int, float, np.ndarray]]) -> dict:
    steps = np.array([r[0] for r in rows])
    dist = np.array([r[1] for r in rows])
    raw = np.stack([r[2] for r in rows])
    low, high = np.asarray(DESCRIPTOR_SPACE.low), np.asarray(DESCRIPTOR_SPACE.high)
    inside = (raw >= low) & (raw <= high)
    idx = DESCRIPTOR_SPACE.index(raw)
    full = steps == 1000
    bins = DESCRIPTOR_SPACE.bins[0]
    return {
        "family": name,
        "episodes": len(rows),
        "steps_mean": float(steps.mean()),
        "steps_median": float(np.median(steps)),
        "full_length_fraction": float(np.mean(steps == 1000)),
        "distance_mean": float(dist.mean()),
        "distance_max": float(dist.max()),
        "raw_percentiles": {
            label: [float(np.percentile(raw[:, i], p)) for p in (0, 5, 50, 95, 100)]
            for i, label in enumerate(DESCRIPTOR_LABELS)},
        "raw_percentiles_full_length": {
            label: [float(np.percentile(raw[full, i], p)) for p in (0, 5, 50, 95, 100)]
            for i, label in enumerate(DESCRIPTOR_LABELS)} if full.any() else {},
        "raw_per_step_max": [float(x) for x in (raw / steps[:, None]).max(axis=0)],
        "inside_per_entry": [float(x) for x in inside.mean(axis=0)],
        "inside_all": float(inside.all(axis=1).mean()),
        "bin_counts_per_entry": [np.bincount(idx[:, i], minlength=bins).tolist()
                                 for i in range(DESCRIPTOR_SPACE.ndim)],
        "distinct_cells": int(len({tuple(r) for r in idx})),
        "distinct_cells_full_length": int(len({tuple(r) for r in idx[full]})),
        "inside_all_full_length": float(inside[full].all(axis=1).mean()) if full.any() else None,
        "bin_counts_full_length": [np.bincount(idx[full, i], minlength=bins).tolist()
                                   for i in range(DESCRIPTOR_SPACE.ndim)],
        "steps": steps.tolist(),
        "distance": dist.tolist(),
        "raw": raw.tolist(),
    }


def print_summary(s: dict) -> None:
    print(f"\n== {s['family']}: {s['episodes']} episodes, steps mean {s['steps_mean']:.0f} "
          f"median {s['steps_median']:.0f}, {100 * s['full_length_fraction']:.0f}% reach "
          f"1000, distance mean {s['distance_mean']:.2f} m max {s['distance_max']:.2f} m")
    print("   entry    min     p5    p50    p95    max | inside | cells per bin 0..4")
    for i, label in enumerate(DESCRIPTOR_LABELS):
        p = s["raw_percentiles"][label]
        print(f"   {label:7s}" + "".join(f"{x:7.0f}" for x in p)
              + f" | {100 * s['inside_per_entry'][i]:5.1f}% | {s['bin_counts_per_entry'][i]}")
    print(f"   all six inside: {100 * s['inside_all']:.1f}%; distinct cells: "
          f"{s['distinct_cells']} (of {np.prod(DESCRIPTOR_SPACE.grid_shape)})")
    if s["raw_percentiles_full_length"]:
        n_full = round(s["full_length_fraction"] * s["episodes"])
        print(f"   -- the {n_full} episodes that reach 1000 steps --")
        for i, label in enumerate(DESCRIPTOR_LABELS):
            p = s["raw_percentiles_full_length"][label]
            print(f"   {label:7s}" + "".join(f"{x:7.0f}" for x in p)
                  + f" |        | {s['bin_counts_full_length'][i]}")
        print(f"   all six inside: {100 * s['inside_all_full_length']:.1f}%; distinct cells: "
              f"{s['distinct_cells_full_length']}")


def report(families: dict[str, list[tuple[int, float, np.ndarray]]]) -> list[dict]:
    """Prints and returns the summaries, plus the two PD families pooled."""
    families = dict(families)
    families["pd_all"] = families["pd_cem"] + families["pd_variants"]
    summaries = [summarise(name, rows) for name, rows in families.items()]
    for s in summaries:
        print_summary(s)
    return summaries


def rescore(path: Path) -> dict[str, list[tuple[int, float, np.ndarray]]]:
    """Episodes saved by ``--json``, to score them against the current bounds."""
    data = json.loads(path.read_text())
    return {f["family"]: [(int(n), float(dx), np.asarray(raw)) for n, dx, raw
                          in zip(f["steps"], f["distance"], f["raw"], strict=True)]
            for f in data["families"] if f["family"] != "pd_all"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random-episodes", type=int, default=200)
    parser.add_argument("--sine-episodes", type=int, default=100)
    parser.add_argument("--cem-seeds", type=int, default=3)
    parser.add_argument("--cem-generations", type=int, default=25)
    parser.add_argument("--variants", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="tiny budgets (a smoke run)")
    parser.add_argument("--json", type=Path, default=None,
                        help="write the summaries and every episode's raw descriptor here")
    parser.add_argument("--rescore", type=Path, default=None,
                        help="score the episodes of a --json file against the current bounds "
                             "instead of running new ones")
    args = parser.parse_args(argv)
    if args.quick:
        args.random_episodes, args.sine_episodes, args.cem_seeds = 10, 5, 1
        args.cem_generations, args.variants = 1, 5

    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    print(f"descriptor space {DESCRIPTOR_SPACE.name} v{DESCRIPTOR_SPACE.version}: "
          f"low {DESCRIPTOR_SPACE.low} high {DESCRIPTOR_SPACE.high} bins {DESCRIPTOR_SPACE.bins}")
    if args.rescore is not None:
        report(rescore(args.rescore))
        return 0

    rng = np.random.default_rng(args.seed)
    run = Runner()
    t0 = time.perf_counter()
    episode_seed = iter(range(1_000_000))
    families: dict[str, list[tuple[int, float, np.ndarray]]] = {}
    families["random"] = [run(random_actions(rng), next(episode_seed))
                          for _ in range(args.random_episodes)]
    rows = []
    for _ in range(args.sine_episodes):
        ph3 = rng.uniform(0, 2 * np.pi, 3)
        ctrl = open_loop_sine(amp=rng.uniform(0.1, 1.0, 6), f=rng.uniform(0.3, 3.0),
                              ph=np.concatenate([ph3, ph3 + np.pi]), b=rng.uniform(-0.5, 0.5, 6))
        rows.append(run(ctrl, next(episode_seed)))
    families["sine"] = rows
    gaits = [cem(run, rng, generations=args.cem_generations) for _ in range(args.cem_seeds)]
    # each found gait from 10 reset-noise draws
    families["pd_cem"] = [run(pd_gait(v), next(episode_seed)) for v in gaits for _ in range(10)]
    families["pd_variants"] = [run(perturb(gaits[i % len(gaits)], rng), next(episode_seed))
                               for i in range(args.variants)]

    summaries = report(families)
    print(f"\nPD gaits found: {[np.round(v, 3).tolist() for v in gaits]}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    if args.json is not None:
        args.json.write_text(json.dumps(
            {"space": DESCRIPTOR_SPACE.to_dict(),
             "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
             "families": summaries}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
