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

The bounds it proposes are ``[l, h]`` per entry with ``l`` the ``--low-percentile`` of the
walking candidates rounded down and ``h`` their ``--high-percentile`` rounded up, both to a
multiple of ``--round-to`` (``l`` is 0 when the low percentile is 0: a sum of absolute
values is at least 0); the walking policies are the ones a map is for. ``--grid`` replays
the candidates under every pair of ``--low-percentiles`` and ``--high-percentiles`` and
prints the maps at each of ``--at`` map updates (how Walker2D's version-2 bounds were
chosen, docs/walker2d.md). Replaying a run's candidates under other
bounds is exact for those candidates; the run itself would have drawn other parents
under other bounds, so it is evidence, not a prediction of a new run.

Usage::

    .venv/bin/python benchmarks/descriptor_bounds_from_candidates.py \\
        --candidates runs/walker/candidates.csv [more.csv ...] [--domain walker2d] \\
        [--map-updates N] [--low-percentile L] [--high-percentile H] [--round-to R] \\
        [--json maps.json]
    .venv/bin/python benchmarks/descriptor_bounds_from_candidates.py \\
        --candidates runs/walker/candidates.csv --grid --low-percentiles 0 10 20 \\
        --high-percentiles 50 70 90 --at 4000 12000 --round-to 50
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
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distances ``(n,)``, raw descriptors ``(n, d)`` and map updates ``(n,)`` of the files'
    rows (of the first ``up_to`` map updates of each, when given)."""
    perf, raw, update = [], [], []
    for path in paths:
        with open(path, newline="") as handle:
            for row in csv.DictReader(handle):
                if up_to is not None and int(row["map_update"]) > up_to:
                    break
                perf.append(float(row["performance"]))
                raw.append([float(v) for v in row["raw_descriptor"].split()])
                update.append(int(row["map_update"]))
    if not perf:
        raise SystemExit(f"no candidates in {', '.join(map(str, paths))}")
    return np.asarray(perf), np.asarray(raw), np.asarray(update)


def walking_rows(perf: np.ndarray, raw: np.ndarray, walking: float) -> np.ndarray:
    """The raw descriptors of the candidates that moved at least ``walking`` metres, or of
    all of them when none did (what the proposed bounds are read from)."""
    moved = perf >= walking
    return raw[moved] if moved.any() else raw


def bounds_from(raw: np.ndarray, *, low_percentile: float, high_percentile: float,
                round_to: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per-entry ``(low, high)``: the percentiles of ``raw`` (rows are candidates), the low
    one rounded down and the high one rounded up to a multiple of ``round_to``; low is 0
    when ``low_percentile`` is 0."""
    high = np.ceil(np.percentile(raw, high_percentile, axis=0) / round_to) * round_to
    low = (np.floor(np.percentile(raw, low_percentile, axis=0) / round_to) * round_to
           if low_percentile > 0 else np.zeros(raw.shape[1]))
    if np.any(high <= low):
        raise SystemExit(f"percentiles {low_percentile:g} and {high_percentile:g} give "
                         f"low {low.tolist()} not below high {high.tolist()}; choose them "
                         f"further apart or a smaller --round-to")
    return tuple(float(x) for x in low), tuple(float(x) for x in high)


FAST = (5.0, 10.0)
"""Distances (m) at which the maps' elites are also counted: a map for adaptation needs
many different *good* walkers, which bounds that are too narrow merge into the top cells."""


def map_of(space: DescriptorSpace, perf: np.ndarray, raw: np.ndarray, offset: float, *,
           walking: float) -> dict[str, float]:
    """The map these candidates make under ``space``: elites, those that move at least
    ``walking`` metres and at least each of :data:`FAST`, best, mean, the mean of the 20
    best (what the loop re-evaluates), QD score."""
    flat = np.ravel_multi_index(tuple(space.index(raw).T), tuple(space.bins))
    best = np.full(int(np.prod(space.bins)), -np.inf)
    np.maximum.at(best, flat, perf)
    elites = best[np.isfinite(best)]
    return {"elites": len(elites), "walking_elites": int(np.sum(elites >= walking)),
            **{f"elites_{m:g}m": int(np.sum(elites >= m)) for m in FAST},
            "best": float(elites.max()), "mean": float(elites.mean()),
            "top20_mean": float(np.sort(elites)[-20:].mean()),
            "qd_score": float(np.sum(elites - offset))}


def named_spaces(domain: object) -> dict[str, DescriptorSpace]:
    """The domain's descriptor space and the earlier versions it still names
    (``DESCRIPTOR_SPACE_V<n>``), by label (``v2``, ``v1``)."""
    spaces = {f"v{domain.DESCRIPTOR_SPACE.version}": domain.DESCRIPTOR_SPACE}
    for name in sorted(dir(domain), reverse=True):
        if name.startswith("DESCRIPTOR_SPACE_V"):
            space = getattr(domain, name)
            spaces.setdefault(f"v{space.version}", space)
    return spaces


def grid(space: DescriptorSpace, perf: np.ndarray, raw: np.ndarray, update: np.ndarray, *,
         walking: float, lows: list[float], highs: list[float], at: list[int],
         round_to: float, named: dict[str, DescriptorSpace] | None = None) -> list[dict]:
    """The maps under the ``named`` spaces and under every pair of percentiles (bounds from
    all the walking candidates, or all the candidates when none walks), at each of ``at``
    map updates: one dict per space or pair and checkpoint (a named space's percentiles are
    ``None``)."""
    walk = walking_rows(perf, raw, walking)
    offset = float(perf.min())
    spaces = [(label, None, None, bounds) for label, bounds in (named or {}).items()]
    for low_q in lows:
        for high_q in highs:
            if high_q > low_q:
                low, high = bounds_from(walk, low_percentile=low_q, high_percentile=high_q,
                                        round_to=round_to)
                spaces.append((None, low_q, high_q, DescriptorSpace.uniform(
                    space.name, version=space.version + 1, low=low, high=high,
                    bins=space.bins[0], labels=space.labels)))
    rows = []
    for label, low_q, high_q, bounds in spaces:
        for n in at:
            keep = update <= n
            rows.append({"space": label, "low_percentile": low_q, "high_percentile": high_q,
                         "low": list(bounds.low), "high": list(bounds.high), "map_updates": n,
                         **map_of(bounds, perf[keep], raw[keep], offset, walking=walking)})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--candidates", type=Path, nargs="+", required=True)
    parser.add_argument("--domain", default="walker2d")
    parser.add_argument("--walking", type=float, default=2.0,
                        help="metres a candidate must move to count as walking (default 2)")
    parser.add_argument("--low-percentile", type=float, default=0.0)
    parser.add_argument("--high-percentile", type=float, default=99.0)
    parser.add_argument("--round-to", type=float, default=100.0,
                        help="round the proposed bounds to a multiple of this (default 100)")
    parser.add_argument("--map-updates", type=int, help="only each run's first N map updates")
    parser.add_argument("--grid", action="store_true",
                        help="replay under every pair of --low-percentiles and "
                             "--high-percentiles, at each of --at map updates")
    parser.add_argument("--low-percentiles", type=float, nargs="+", default=[0, 10, 20])
    parser.add_argument("--high-percentiles", type=float, nargs="+", default=[50, 70, 90])
    parser.add_argument("--at", type=int, nargs="+", help="map updates for --grid (default: "
                        "all the candidates)")
    parser.add_argument("--json", type=Path, help="also write the maps' numbers here")
    args = parser.parse_args(argv)
    if not 0 <= args.low_percentile < args.high_percentile <= 100:
        parser.error(f"need 0 <= --low-percentile < --high-percentile <= 100, got "
                     f"{args.low_percentile:g} and {args.high_percentile:g}")
    if args.round_to <= 0:
        parser.error(f"--round-to must be positive, got {args.round_to:g}")
    domain = load_domain(args.domain)
    space: DescriptorSpace = domain.DESCRIPTOR_SPACE
    perf, raw, update = read_candidates(args.candidates, up_to=args.map_updates)
    walking = perf >= args.walking
    labels = space.labels or tuple(f"b{i}" for i in range(space.ndim))
    print(f"{len(perf)} candidates, {int(walking.sum())} moved >= {args.walking:g} m; "
          f"bounds {space.name} v{space.version}: low {list(space.low)}, high {list(space.high)}")
    if args.grid:
        at = args.at or [int(update.max())]
        rows = grid(space, perf, raw, update, walking=args.walking, lows=args.low_percentiles,
                    highs=args.high_percentiles, at=at, round_to=args.round_to,
                    named=named_spaces(domain))
        fast = "".join(f" {f'>={m:g} m':>7s}" for m in FAST)
        print(f"{'bounds':>12s} {'map updates':>11s} {'elites':>7s} "
              f"{f'>={args.walking:g} m':>7s}{fast} {'top 20':>6s} {'QD':>6s}  low; high")
        for row in rows:
            name = row["space"] or f"p{row['low_percentile']:g}-p{row['high_percentile']:g}"
            counts = "".join(f" {row[f'elites_{m:g}m']:7d}" for m in FAST)
            print(f"{name:>12s} {row['map_updates']:11d} {row['elites']:7d} "
                  f"{row['walking_elites']:7d}{counts} {row['top20_mean']:6.2f} "
                  f"{row['qd_score']:6.0f}  {[int(x) for x in row['low']]}; "
                  f"{[int(x) for x in row['high']]}")
        if args.json:
            args.json.write_text(json.dumps(rows))
        return 0
    print(f"{'entry':8s} {'p50 all':>8s} {'p99 all':>8s} {'p50 walk':>9s} {'p99 walk':>9s} "
          f"{'max':>8s} {'clipped':>8s}")
    walkers = walking_rows(perf, raw, args.walking)
    for k, label in enumerate(labels):
        column, walk = raw[:, k], walkers[:, k]
        clipped = float(np.mean(column > space.high[k]))
        print(f"{label:8s} {np.percentile(column, 50):8.0f} {np.percentile(column, 99):8.0f} "
              f"{np.percentile(walk, 50):9.0f} {np.percentile(walk, 99):9.0f} "
              f"{column.max():8.0f} {clipped:8.1%}")
    low, high = bounds_from(walkers, low_percentile=args.low_percentile,
                            high_percentile=args.high_percentile, round_to=args.round_to)
    proposed = DescriptorSpace.uniform(space.name, version=space.version + 1, low=low,
                                       high=high, bins=space.bins[0], labels=space.labels)
    offset = float(perf.min())
    print(f"\nthe same candidates' map (QD score offset {offset:.2f} m):")
    maps = {"current": map_of(space, perf, raw, offset, walking=args.walking),
            "proposed": map_of(proposed, perf, raw, offset, walking=args.walking)}
    for name, m in maps.items():
        bounds = (f"v{space.version}" if name == "current"
                  else f"low {list(low)}, high {list(high)}")
        print(f"  {name} {bounds}: {m['elites']} elites ({m['walking_elites']} of at least "
              f"{args.walking:g} m), best {m['best']:.2f} m, mean "
              f"{m['mean']:.2f} m, QD score {m['qd_score']:.0f}")
    if args.json:
        args.json.write_text(json.dumps({**maps, "proposed_low": list(low),
                                         "proposed_high": list(high), "offset": offset}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
