"""Load time and size of the map report on a big map, in headless Chromium.

Builds synthetic report data (no networks, no clips) for the paper's 6-D grid of 5^6 =
15,625 cells holding ``--elites`` elites (default 10,000) with random distances,
descriptors and provenance, a run's metrics (``--rows`` rows of ``metrics.csv``) and
adaptation runs (``--scenarios`` scenarios of ``--runs`` runs of ``--trials`` tested
cells each, as ``runs.json`` with ``trial_cells``), writes the HTML with
:func:`mmprl_rl.report.write_report`, and opens it ``--loads`` times in headless Chromium
(:func:`mmprl_rl.report.browser.open_report`). Reported:

- ``ready_ms``: the page's own ``performance.now()`` when it set ``window.reportReady``
  (from the start of navigation: reading the file, parsing the data, drawing the map,
  the charts and the handlers), median and max over the loads;
- ``open_s``: the wall time from ``page.goto`` until ready, seen from Python (Chromium's
  start excluded: ``launch_s`` is Chromium's start and the page's opening together);
- ``hover_ms``: mean time of one hover (a mouse move onto a new cell until the tooltip
  shows it), over 50 cells;
- the file size, and bytes per 1,000 elites: the whole file / (elites / 1,000), and the
  increment against the same report with ``--elites`` / 10 elites.

Usage::

    python benchmarks/bench_map_report.py
    python benchmarks/bench_map_report.py --elites 15625 --loads 5
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from mmprl_rl.report import map_data, write_report
from mmprl_rl.report.browser import open_report

SHAPE = (5,) * 6
LABELS = tuple(f"stance_fraction_leg{i}" for i in range(6))


def synthetic_data(elites: int, *, rows: int, scenarios: int, runs: int, trials: int,
                   seed: int = 0) -> dict:
    """Report data of a random map of ``elites`` elites, with metrics and adaptation."""
    rng = np.random.default_rng(seed)
    cells = np.sort(rng.choice(int(np.prod(SHAPE)), size=elites, replace=False))
    columns = {"index": cells, "performance": rng.normal(1.0, 1.5, elites),
               "raw_descriptor": rng.uniform(0, 1, (elites, 6)),
               "agent_id": rng.integers(0, 8, elites),
               "iteration": rng.integers(0, 2000, elites),
               "map_update": rng.integers(1, 16000, elites),
               "wall_time": 1.8e9 + rng.uniform(0, 7200, elites)}
    data = map_data(columns, shape=SHAPE, labels=LABELS, low=(0.0,) * 6, high=(1.0,) * 6,
                    domain="hexapod", map_updates=16000, path="synthetic")
    steps = np.linspace(0, 1, rows)
    data["metrics"] = {"map_updates": (steps * 16000).round().tolist(),
                       "env_steps": (steps * 2e7).round().tolist(),
                       "wall_time": (steps * 7200).round(1).tolist(),
                       "num_elites": (steps * elites).round().tolist(),
                       "coverage": (steps * elites / 15625).tolist(),
                       "obj_max": (3 * np.sqrt(steps)).tolist(),
                       "qd_score": (steps * elites).tolist()}
    data["reevaluation"] = None
    names = [f"S{k}" for k in range(scenarios)]
    adaptation = {"path": "synthetic", "scenarios": names, "summary": {}, "config": {},
                  "curves": None, "runs": {}}
    for name in names:
        tested = [rng.choice(cells, size=trials).tolist() for _ in range(runs)]
        distances = [rng.normal(1, 1, trials).round(4).tolist() for _ in range(runs)]
        adaptation["runs"][name] = {
            "run": list(range(runs)), "seed": list(range(runs)), "trials": [trials] * runs,
            "stop": ["alpha"] * runs, "post": [max(d) for d in distances],
            "initial": [d[0] for d in distances], "best_index": [t[0] for t in tested],
            "best_so_far": [np.maximum.accumulate(d).tolist() for d in distances],
            "diverged": [0] * runs, "wall_time_s": [1.0] * runs, "sim_time_s": [1.0] * runs,
            "tested": tested, "tested_distance": distances}
    data["adaptation"] = adaptation
    data["title"] = f"synthetic map report: {elites} elites"
    return data


def measure(path: Path, *, loads: int) -> dict:
    """Loads ``path`` ``loads`` times; the timings of the module docstring."""
    ready, opened, launched, hover = [], [], [], []
    for _ in range(loads):
        start = time.perf_counter()
        with open_report(path) as report:
            launched.append(time.perf_counter() - start)
            opened.append(report.open_s)
            ready.append(report.ready_ms)
            page = report.page
            box = page.locator("#grid").bounding_box()
            n = page.evaluate("window.report.elites")
            painted = page.evaluate("window.report.countPainted()")
            assert painted == n, (painted, n)
            rng = np.random.default_rng(1)
            t = time.perf_counter()
            for x, y in rng.uniform(0.02, 0.98, (50, 2)):
                page.mouse.move(box["x"] + x * box["width"], box["y"] + y * box["height"])
                page.wait_for_function("!document.getElementById('tooltip').hidden")
            hover.append((time.perf_counter() - t) / 50 * 1000)
            assert not report.errors, report.errors
    return {"ready_ms_median": statistics.median(ready), "ready_ms_max": max(ready),
            "open_s_median": statistics.median(opened),
            "launch_s_median": statistics.median(launched), "hover_ms": statistics.mean(hover)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--elites", type=int, default=10_000)
    parser.add_argument("--rows", type=int, default=2_000, help="metrics.csv rows")
    parser.add_argument("--scenarios", type=int, default=12)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--loads", type=int, default=3)
    args = parser.parse_args(argv)
    if not 1 <= args.elites <= 15_625 or args.elites < 10:
        parser.error(f"--elites {args.elites}: must be in [10, 15625]")
    options = {"rows": args.rows, "scenarios": args.scenarios, "runs": args.runs,
               "trials": args.trials}
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        big = write_report(synthetic_data(args.elites, **options), Path(tmp) / "big.html")
        write_s = time.perf_counter() - start
        small = write_report(synthetic_data(args.elites // 10, **options),
                             Path(tmp) / "small.html")
        size, small_size = big.stat().st_size, small.stat().st_size
        result = {"elites": args.elites, "cells": 15_625, **options,
                  "write_s": round(write_s, 3), "bytes": size,
                  "bytes_per_1000_elites": round(size / (args.elites / 1000)),
                  "increment_per_1000_elites": round((size - small_size)
                                                     / ((args.elites - args.elites // 10)
                                                        / 1000)),
                  **{k: round(v, 3) for k, v in measure(big, loads=args.loads).items()}}
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
