"""MMPRL vs MAP-Elites map creation on the Walker2D at equal budgets (paper Fig. 3).

    # from two finished runs (run directories or their metrics.csv)
    python recipes/compare_map_creation.py --mmprl runs/mmprl_walker2d_demo \
        --map-elites runs/map_elites_walker2d_demo --out runs/compare
    # or run both at a small budget first (MAP-Elites gets MMPRL's environment steps)
    python recipes/compare_map_creation.py --run --map-updates 200 --out runs/compare_small

Writes to --out: fig3_map_updates.png (the paper's axes: occupancy ratio and median
performance with the 25-75% band vs map updates), fig3_env_steps.png (the same vs
environment steps), comparison.md / comparison.json (both methods at MMPRL's final map
updates and at its final environment steps) and, when the runs' maps are found,
heatmap_mmprl.png / heatmap_map_elites.png. With --reevaluate K, each map's K best elites
are re-run for 10 fresh episodes each (reevaluation.json, and a second table in
comparison.md): a map stores the best of its noisy evaluations, so stored distances are
optimistic.
"""

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from mmprl_rl.mujoco_gl import prepare_mujoco_gl

prepare_mujoco_gl()  # before dm_control / mujoco are imported


def build_parser() -> argparse.ArgumentParser:
    """The recipe's arguments."""
    from mmprl_rl.cli_flags import MAP_HELP, add_domain_argument, add_plugin_argument

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mmprl", type=Path, help="MMPRL run directory or metrics.csv")
    parser.add_argument("--map-elites", type=Path, help="MAP-Elites run directory or "
                                                        "metrics.csv")
    parser.add_argument("--mmprl-upto", type=int, default=None,
                        help="use MMPRL's rows up to this many map updates only (the prefix "
                             "of a longer or still running run is a shorter run)")
    parser.add_argument("--mmprl-map", type=Path, default=None,
                        help=f"MMPRL's map for the heatmap / --reevaluate: {MAP_HELP} "
                             f"(default: the run directory's map/; with --mmprl-upto pass a "
                             f"checkpoint's map)")
    parser.add_argument("--map-elites-map", type=Path, default=None,
                        help=f"MAP-Elites' map: {MAP_HELP} (default: the run directory's "
                             f"map/)")
    parser.add_argument("--reevaluate", type=int, default=0, metavar="K",
                        help="re-run each map's K best elites for 10 fresh episodes each")
    parser.add_argument("--out", type=Path, default=Path("runs/compare_map_creation"),
                        help="output directory (default: runs/compare_map_creation)")
    parser.add_argument("--run", action="store_true",
                        help="run MMPRL and then MAP-Elites (at MMPRL's env steps) into "
                             "--out/mmprl and --out/map_elites first")
    parser.add_argument("--map-updates", type=int, default=200,
                        help="with --run: MMPRL's map-update budget")
    parser.add_argument("--mmprl-preset", default="demo",
                        help="with --run: MMPRL preset (its budget is --map-updates)")
    parser.add_argument("--map-elites-preset", default="demo",
                        help="with --run: MAP-Elites preset (its budget: MMPRL's env steps)")
    parser.add_argument("--random-init", type=int, default=None,
                        help="with --run: MAP-Elites' uniformly sampled policies")
    add_domain_argument(parser, default="walker2d")
    add_plugin_argument(parser, examples="a custom domain (then --domain NAME)")
    parser.add_argument("--seed", type=int, default=0,
                        help="with --run: seed of both runs (0 to 2**32 - 1)")
    parser.add_argument("--no-progress", action="store_true",
                        help="with --run: hide the progress bars")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parses and checks the arguments; a bad one ends the recipe with one line."""
    from mmprl_rl.cli_flags import check_domain, import_plugins

    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.run and (args.mmprl is None or args.map_elites is None):
        parser.error("give --mmprl and --map-elites, or --run")
    for flag, value, low in (("--mmprl-upto", args.mmprl_upto, 1),
                             ("--reevaluate", args.reevaluate, 0),
                             ("--map-updates", args.map_updates, 1),
                             ("--random-init", args.random_init, 1)):
        if value is not None and value < low:
            parser.error(f"{flag} {value}: must be an integer >= {low}")
    if not 0 <= args.seed < 2**32:
        parser.error(f"--seed {args.seed}: must be in [0, 2**32 - 1]")
    for flag, path in (("--mmprl", args.mmprl), ("--map-elites", args.map_elites),
                       ("--mmprl-map", args.mmprl_map),
                       ("--map-elites-map", args.map_elites_map)):
        if path is not None and not path.exists():
            parser.error(f"{flag} {str(path)!r}: no such file or directory")
        if flag in ("--mmprl", "--map-elites") and path is not None and not args.run \
                and not _metrics(path).is_file():
            parser.error(f"{flag} {str(path)!r}: holds no metrics.csv (give a run directory "
                         f"or its metrics.csv)")
    import_plugins(parser, args.plugin)
    if args.run:
        check_domain(parser, args.domain)
        for d in (args.out / "mmprl", args.out / "map_elites"):
            if (d / "metrics.csv").exists():
                parser.error(f"--out {str(args.out)!r}: {d} already holds a run; choose "
                             f"another --out")
        args.configs = _run_configs(parser, args)
    args.parser = parser
    return args


def _run_configs(parser, args):
    """The two runs' configs of ``--run`` (MAP-Elites' env-step budget is set later)."""
    from mmprl_rl.cli import domain_preset
    from mmprl_rl.config import ConfigError

    configs = {}
    for method, flag, name in (("mmprl", "--mmprl-preset", args.mmprl_preset),
                               ("map_elites", "--map-elites-preset", args.map_elites_preset)):
        try:
            config = domain_preset(method, args.domain, name)
        except ConfigError as err:
            parser.error(f"{flag} {name!r}: {err}")
        try:
            configs[method] = config.replace(seed=args.seed)
        except (ConfigError, TypeError, ValueError) as err:
            parser.error(f"--seed {args.seed}: {err}")
    mm = configs["mmprl"]
    configs["mmprl"] = mm.replace(loop=mm.loop.replace(total_map_updates=args.map_updates))
    if args.random_init is not None:
        me = configs["map_elites"]
        try:
            configs["map_elites"] = me.replace(emitter=me.emitter.replace(
                random_init_policies=args.random_init))
        except (ConfigError, TypeError, ValueError) as err:
            parser.error(f"--random-init {args.random_init}: {err}")
    return configs


def _metrics(path: Path) -> Path:
    path = Path(path)
    return path / "metrics.csv" if path.is_dir() else path


def _map_dir(metrics: Path) -> Path | None:
    candidate = metrics.parent / "map"
    return candidate if candidate.is_dir() else None


def _prefix(metrics: Path, upto: int, target: Path) -> Path:
    """Copies the rows of ``metrics`` with ``map_updates <= upto`` to ``target``."""
    import csv

    with open(metrics, newline="") as handle:
        reader = csv.DictReader(handle)
        rows = [r for r in reader if int(float(r["map_updates"])) <= upto]
        fields = reader.fieldnames
    if not rows:
        raise ValueError(f"--mmprl-upto {upto}: {metrics} has no row with map_updates <= "
                         f"{upto}")
    with open(target, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    return target


def run_both(args) -> tuple[Path, Path]:
    """Runs MMPRL at --map-updates, then MAP-Elites at MMPRL's environment steps.

    The same loop with two emitters: only ``config.emitter`` differs between the runs.
    """
    from mmprl_rl.qd import QDLoop

    mm_dir, me_dir = args.out / "mmprl", args.out / "map_elites"
    mm = QDLoop(args.configs["mmprl"], out_dir=mm_dir, tensorboard=False)
    mm.run(progress=not args.no_progress)
    config = args.configs["map_elites"]
    config = config.replace(loop=config.loop.replace(total_env_steps=mm.env_steps,
                                                     total_map_updates=10**12))
    QDLoop(config, out_dir=me_dir, tensorboard=False).run(progress=not args.no_progress)
    return mm_dir / "metrics.csv", me_dir / "metrics.csv"


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the recipe; an expected library error (a damaged or foreign map, a bad config
    value, no metrics row within --mmprl-upto) ends it with one line and exit status 2,
    anything else keeps its traceback."""
    from mmprl_rl.errors import library_errors_as_one_line

    args = parse_args(argv)
    with library_errors_as_one_line(args.parser):
        return _compare(args)


def _compare(args) -> int:
    import torch

    from mmprl_rl.archive import GridArchive
    from mmprl_rl.sim.reevaluation import reevaluate
    from mmprl_rl.viz.compare import (
        compare_at_budgets,
        format_comparison,
        plot_map_creation_by,
    )
    from mmprl_rl.viz.map_plots import plot_map_heatmap
    from mmprl_rl.viz.plotting import plot_map_creation

    torch.set_num_threads(1)
    if args.run:
        mm_csv, me_csv = run_both(args)
    else:
        mm_csv, me_csv = _metrics(args.mmprl), _metrics(args.map_elites)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.mmprl_upto is not None:
        try:
            mm_csv = _prefix(mm_csv, args.mmprl_upto, out / "mmprl_metrics_prefix.csv")
        except ValueError as err:
            args.parser.error(str(err))
    runs = {"MMPRL": mm_csv, "MAP-Elites": me_csv}
    written = [plot_map_creation(runs, out / "fig3_map_updates.png"),
               plot_map_creation_by(runs, out / "fig3_env_steps.png", x="env_steps")]
    comparisons = compare_at_budgets(mm_csv, me_csv)
    table = format_comparison(comparisons)
    (out / "comparison.md").write_text(table + "\n")
    (out / "comparison.json").write_text(json.dumps(
        [{"budget": c.budget, "value": c.value, "map_elites_reached": c.reached,
          "note": c.note,
          "mmprl": c.mmprl, "map_elites": c.map_elites, "mmprl_ahead": c.ahead()}
         for c in comparisons], indent=2))
    from mmprl_rl.map_files import map_path

    maps = {"mmprl": map_path(args.mmprl_map) if args.mmprl_map else (
                None if args.mmprl_upto else _map_dir(Path(mm_csv))),
            "map_elites": map_path(args.map_elites_map) if args.map_elites_map
            else _map_dir(Path(me_csv))}
    reevaluated = {}
    for label, name in (("MMPRL", "mmprl"), ("MAP-Elites", "map_elites")):
        if maps[name] is None:
            continue
        archive = GridArchive.load(maps[name])
        s = archive.stats
        title = (f"{label}: {s.num_elites} elites ({100 * s.coverage:.2f}%), best "
                 f"{s.obj_max:.2f} m, {s.map_updates:,} map updates")
        written.append(plot_map_heatmap(archive, out / f"heatmap_{name}.png", title=title))
        if args.reevaluate:
            # task seeds 10,000-10,009: the ones the recorded comparison used
            r = reevaluate(archive, top=args.reevaluate, episodes=10, seed=10_000)
            reevaluated[label] = {"map": str(maps[name]), "map_updates": s.map_updates,
                                  "cells": r.cells.tolist(),
                                  "map_performance": r.stored.tolist(),
                                  "mean": r.means.tolist(),
                                  "std": r.distances.std(axis=1).tolist()}
        archive.close()
    if reevaluated:
        lines = ["| method | map (map updates) | stored distance of the K best (mean) | "
                 "re-evaluated, 10 episodes each (mean of means) | re-evaluated best |",
                 "|---|---|---|---|---|"]
        for label, r in reevaluated.items():
            lines.append(f"| {label} | {r['map_updates']:,} | "
                         f"{sum(r['map_performance']) / len(r['mean']):.2f} | "
                         f"{sum(r['mean']) / len(r['mean']):.2f} | {max(r['mean']):.2f} |")
        table += f"\n\nK = {args.reevaluate} best elites by stored distance\n\n" + "\n".join(lines)
        (out / "comparison.md").write_text(table + "\n")
        (out / "reevaluation.json").write_text(json.dumps(reevaluated, indent=2))
    print(table)
    for path in written + [out / "comparison.md", out / "comparison.json"]:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
