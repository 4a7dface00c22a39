"""Who made a map's elites: the agents or the children? Read from candidates.csv.

    python tools/candidate_origins.py --candidates runs/RUN/candidates.csv
    python tools/candidate_origins.py --candidates runs/RUN/candidates.csv --until 4000

Replays the run's offers in order (a cell keeps the highest distance, the earliest among
equal ones, as :class:`~mmprl_rl.archive.GridArchive` does) and prints, per producer
(``agents``: ``agent_id >= 0``; ``children``: ``agent_id == -1``, iso+line; ``pg``: -2,
policy-gradient children; ``greedy``: -3, the shared critic's greedy actor): the cells it filled
first, the elites it replaced (split by whose elite it replaced), the final map's elites it
owns, and how many of the ``--top`` best elites by stored distance are its. With
``--cell`` it also says who holds that cell at the end.
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter
from pathlib import Path


def origin(agent_id: int) -> str:
    """``"agents"`` for an agent's candidate, ``"children"`` for an iso+line child's,
    ``"pg"`` for a policy-gradient child's, ``"greedy"`` for the greedy actor's."""
    return {-1: "children", -2: "pg", -3: "greedy"}.get(agent_id, "agents")


POSSESSIVE = {"agents": "agents'", "children": "children's", "pg": "pg children's",
              "greedy": "greedy actor's"}


def replay(path: Path, *, until: int | None = None
           ) -> tuple[dict[str, tuple[str, float]], Counter]:
    """The owner and distance per cell after the run's offers (up to map update
    ``until``), and the counts of new and replaced cells."""
    owner: dict[str, tuple[str, float]] = {}
    counts: Counter = Counter()
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if until is not None and int(row["map_update"]) > until:
                break
            who, distance, cell = origin(int(row["agent_id"])), float(row["performance"]), \
                row["cell"]
            if cell not in owner:
                counts[f"{who}: new cells"] += 1
            elif distance > owner[cell][1]:
                counts[f"{who}: replaced {POSSESSIVE[owner[cell][0]]} elites"] += 1
            else:
                continue
            owner[cell] = (who, distance)
    return owner, counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=Path, required=True)
    parser.add_argument("--top", type=int, default=20)
    parser.add_argument("--until", type=int, default=None,
                        help="stop after this many map updates (default: the whole run)")
    parser.add_argument("--cell", default=None, help="a cell as in the CSV, e.g. '4 2 2 4 2 4'")
    args = parser.parse_args(argv)
    if not args.candidates.is_file():
        parser.error(f"--candidates {args.candidates}: no such file")
    owner, counts = replay(args.candidates, until=args.until)
    for key in sorted(counts):
        print(f"{key}: {counts[key]}")
    elites = Counter(who for who, _ in owner.values())
    best = sorted(owner.values(), key=lambda item: -item[1])[:args.top]
    top = Counter(who for who, _ in best)
    print(f"elites: {len(owner)} ({', '.join(f'{w} {n}' for w, n in sorted(elites.items()))})")
    print(f"the {args.top} best by stored distance: "
          f"{', '.join(f'{w} {n}' for w, n in sorted(top.items()))}; the last at "
          f"{best[-1][1]:.2f} m" if best else "the map is empty")
    if args.cell is not None:
        held = owner.get(args.cell)
        print(f"cell {args.cell}: " + ("empty" if held is None else
                                       f"{held[0]}, {held[1]:.2f} m"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
