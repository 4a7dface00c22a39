"""Re-measure the top of a finished map, writing a corrected copy (docs/map_creation.md).

    python recipes/remeasure_map.py --map runs/mmprl_walker2d_long/map --top 50 \
        --out runs/walker2d_long_remeasured

A cell keeps the best episode it was offered, so a map's stored top is mostly lucky
episodes, and M-BOA, whose prior mean is the map, tries them first. This runs each of the
map's ``--top`` best elites that was never re-measured for ``--episodes`` fresh
noise-free episodes in the map's own scenario and task, replaces its stored distance by
their median (an elite that sinks lets the next one into the top), and saves the result
to ``--out`` (the map there is ``OUT/map``; the input map is not changed). Prints one line
per re-measured elite and a JSON summary with the map's re-evaluated statistics before
and after (:func:`mmprl_rl.sim.reevaluation.reevaluate`: the 20 best by stored distance, 5
episodes each on task seeds no run uses; ``--no-reevaluate`` skips them). A bad argument
(a missing or damaged map, an existing ``--out``, a value below 1) ends it with one line,
exit status 2.
"""

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    """The recipe's arguments."""
    from mmprl_rl.cli_flags import MAP_HELP, add_plugin_argument

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map", type=Path, required=True, help=MAP_HELP)
    parser.add_argument("--out", type=Path, required=True,
                        help="a new directory for the corrected map (OUT/map)")
    parser.add_argument("--top", type=int, default=50, help="elites watched (default 50)")
    parser.add_argument("--episodes", type=int, default=3,
                        help="fresh episodes per elite, their median stored (default 3)")
    parser.add_argument("--batch", type=int, default=8,
                        help="elites run in lockstep (default 8)")
    parser.add_argument("--no-reevaluate", dest="reevaluate", action="store_false",
                        help="skip the re-evaluated statistics before and after")
    add_plugin_argument(parser, examples="the map's domain")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parses and checks the arguments; a bad one ends the recipe with one line."""
    from mmprl_rl.cli_flags import import_plugins

    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("top", "episodes", "batch"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.out.exists():
        parser.error(f"--out {str(args.out)!r} exists: choose a new directory")
    import_plugins(parser, args.plugin)
    args.parser = parser
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Re-measures and saves; an expected error ends it with one line, exit status 2."""
    from mmprl_rl.errors import library_errors_as_one_line

    args = parse_args(argv)
    with library_errors_as_one_line(args.parser):
        return _remeasure(args)


def _remeasure(args) -> int:
    import numpy as np
    import torch

    from mmprl_rl.archive import GridArchive
    from mmprl_rl.map_files import map_path
    from mmprl_rl.sim.reevaluation import reevaluate, remeasure_top

    torch.set_num_threads(1)
    path = map_path(args.map)
    archive = GridArchive.load(path)
    if len(archive) == 0:
        args.parser.error(f"the map at {path} is empty: nothing to re-measure")
    before = np.sort(archive.as_columns()["performance"])[::-1][:20]
    fresh_before = reevaluate(archive).summary() if args.reevaluate else None
    start = time.perf_counter()
    cells, stored, after = remeasure_top(archive, top=args.top, episodes=args.episodes,
                                         batch=args.batch)
    seconds = time.perf_counter() - start
    for cell, old, new in zip(cells, stored, after, strict=True):
        print(f"cell {' '.join(map(str, cell))}: stored {old:.2f}, re-measured {new:.2f}")
    now = np.sort(archive.as_columns()["performance"])[::-1][:20]
    fresh_after = reevaluate(archive).summary() if args.reevaluate else None
    archive.save(args.out / "map")
    print(json.dumps({"map": str(args.out / "map"), "elites": len(archive),
                      "remeasured": int(len(cells)), "episodes": args.episodes,
                      "stored_best_before": float(before[0]) if len(before) else None,
                      "stored_best_after": float(now[0]) if len(now) else None,
                      "mean_of_20_best_before": float(before.mean()) if len(before) else None,
                      "mean_of_20_best_after": float(now.mean()) if len(now) else None,
                      "seconds": round(seconds, 1), "reevaluated_before": fresh_before,
                      "reevaluated_after": fresh_after}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
