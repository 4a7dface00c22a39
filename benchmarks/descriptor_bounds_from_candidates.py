"""Descriptor bounds from what trained policies reach: a run's ``candidates.csv``.

The paper (III-A-2) quantises each descriptor entry "uniformly to 5 values between the
min and max value of the entry". Which min and max is not said; a map's cells are the
distinct cells its candidates land in, so for one run's candidates this script gives,
under the domain's current bounds and under bounds read from the candidates:

* per entry, the candidates' percentiles (all of them, and those that moved at least
  ``--walking`` metres) and the share clipped into the top bin;
* the elites the same candidates would make (their distinct cells), how many of them move
  at least ``--walking`` metres, the map's best and mean elite and its QD score (distances
  offset by the candidates' minimum).

The bounds it proposes are ``[0, p]`` per entry with ``p`` the ``--high-percentile`` of the
walking candidates, rounded up to 100: a sum of absolute values is at least 0, and the
walking policies are the ones a map is for. Replaying a run's candidates under other
bounds is exact for those candidates; the run itself would have drawn other parents
under other bounds, so it is evidence, not a prediction of a new run.

Usage::

    .venv/bin/python benchmarks/descriptor_bounds_from_candidates.py \\
        --candidates runs/walker/candidates.csv [more.csv ...] [--domain walker2d] \\
        [--map-updates N] [--json maps.json]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from domains.common.descriptors import DescriptorSpace  # noqa: E402
from mmprl_rl.envs import load_domain  # noqa: E402


def read_candidates(paths: list[Path], *, up_to: int | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Distances ``(n,)`` and raw descriptors ``(n, d)`` of the files' rows (of the first
    ``up_to`` map updates of each, when given)."""
    perf, raw = [], []
    for path in paths:
        with open(path, newline="") as handle:
            for row in csv.DictReader(handle):
                if up_to is not None and int(row["map_update"]) > up_to:
                    break
                perf.append(float(row["performance"]))
                raw.append([float(v) for v in row["raw_descriptor"].split()])
    if not perf:
        raise SystemExit(f"no candidates in {', '.join(map(str, paths))}")
    return np.asarray(perf), np.asarray(raw)


def map_of(space: DescriptorSpace, perf: np.ndarray, raw: np.ndarray, offset: float, *,
           walking: float) -> dict[str, float]:
    """The map these candidates make under ``space``: elites, those that move at least
    ``walking`` metres, best, mean, QD score."""
    flat = np.ravel_multi_index(tuple(space.index(raw).T), tuple(space.bins))
    best = np.full(int(np.prod(space.bins)), -np.inf)
    np.maximum.at(best, flat, perf)
    elites = best[np.isfinite(best)]
    return {"elites": len(elites), "walking_elites": int(np.sum(elites >= walking)),
            "best": float(elites.max()), "mean": float(elites.mean()),
            "qd_score": float(np.sum(elites - offset))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--candidates", type=Path, nargs="+", required=True)
    parser.add_argument("--domain", default="walker2d")
    parser.add_argument("--walking", type=float, default=2.0,
                        help="metres a candidate must move to count as walking (default 2)")
    parser.add_argument("--high-percentile", type=float, default=99.0)
    parser.add_argument("--map-updates", type=int, help="only each run's first N map updates")
    parser.add_argument("--json", type=Path, help="also write the two maps' numbers here")
    args = parser.parse_args(argv)
    space: DescriptorSpace = load_domain(args.domain).DESCRIPTOR_SPACE
    perf, raw = read_candidates(args.candidates, up_to=args.map_updates)
    walking = perf >= args.walking
    labels = space.labels or tuple(f"b{i}" for i in range(space.ndim))
    print(f"{len(perf)} candidates, {int(walking.sum())} moved >= {args.walking:g} m; "
          f"bounds {space.name} v{space.version}: low {list(space.low)}, high {list(space.high)}")
    print(f"{'entry':8s} {'p50 all':>8s} {'p99 all':>8s} {'p50 walk':>9s} {'p99 walk':>9s} "
          f"{'max':>8s} {'clipped':>8s}")
    high = []
    for k, label in enumerate(labels):
        column = raw[:, k]
        walk = column[walking] if walking.any() else column
        clipped = float(np.mean(column > space.high[k]))
        print(f"{label:8s} {np.percentile(column, 50):8.0f} {np.percentile(column, 99):8.0f} "
              f"{np.percentile(walk, 50):9.0f} {np.percentile(walk, 99):9.0f} "
              f"{column.max():8.0f} {clipped:8.1%}")
        high.append(float(np.ceil(np.percentile(walk, args.high_percentile) / 100) * 100))
    proposed = DescriptorSpace.uniform(space.name, version=space.version + 1,
                                       low=(0.0,) * space.ndim, high=tuple(high),
                                       bins=space.bins[0], labels=space.labels)
    offset = float(perf.min())
    print(f"\nthe same candidates' map (QD score offset {offset:.2f} m):")
    maps = {"current": map_of(space, perf, raw, offset, walking=args.walking),
            "proposed": map_of(proposed, perf, raw, offset, walking=args.walking)}
    for name, m in maps.items():
        bounds = f"v{space.version}" if name == "current" else f"high {high}"
        print(f"  {name} {bounds}: {m['elites']} elites ({m['walking_elites']} of at least "
              f"{args.walking:g} m), best {m['best']:.2f} m, mean "
              f"{m['mean']:.2f} m, QD score {m['qd_score']:.0f}")
    if args.json:
        args.json.write_text(json.dumps({**maps, "proposed_high": high, "offset": offset}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
