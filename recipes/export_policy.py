"""Export a map's elites for a real robot: model files plus policy.json (docs/real_robot.md).

    python recipes/export_policy.py --map runs/mmprl_walker2d_demo --best --out best_policy
    python recipes/export_policy.py --map runs/mmprl_hexapod_demo/map --cell 1,2,3,0,4,1 \
        --out cell_policy --formats onnx
    python recipes/export_policy.py --map runs/mmprl_walker2d_demo --all --out exported_map

--cell / --best: one export directory (actor.pt2, actor.onnx, policy.json); --all: every
elite under OUT/cells/<i_j_k...>/ with OUT/index.json. A bad argument (a cell outside the
grid or empty, a missing or damaged map, an existing --out) ends it with one line, exit
status 2. Prints the written paths as JSON.
"""

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

FORMAT_CHOICES = ("torch_export", "onnx")  # mmprl_rl.export.FORMATS, without importing torch


def build_parser() -> argparse.ArgumentParser:
    """The recipe's arguments."""
    from mmprl_rl.cli_flags import MAP_HELP, ListAction, add_plugin_argument

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map", type=Path, required=True, help=MAP_HELP)
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--cell", action=ListAction, extend=False, metavar="I,J,...",
                       help="grid coordinates of the elite, comma- or space-separated, e.g. "
                            "1,2,3,0,4,1")
    which.add_argument("--best", action="store_true", help="the map's best elite")
    which.add_argument("--all", action="store_true", help="every elite, with index.json")
    parser.add_argument("--out", type=Path, required=True, help="the export directory")
    parser.add_argument("--formats", "--format", action=ListAction, allowed=FORMAT_CHOICES,
                        default=list(FORMAT_CHOICES),
                        help="model files to write, space- or comma-separated (default: "
                             "both; onnx needs pip install '.[export]')")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out (default: refuse)")
    add_plugin_argument(parser, examples="the map's domain, when a plugin defines it")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parses and checks the arguments; a bad one ends the recipe with one line."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.map.exists():
        parser.error(f"--map {str(args.map)!r}: no such file or directory")
    from mmprl_rl.cli_flags import import_plugins

    import_plugins(parser, args.plugin)
    args.parser = parser
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Exports; an expected error (bad cell, damaged map, existing --out, missing ONNX
    package) ends it with one line and exit status 2, anything else keeps its
    traceback."""
    from mmprl_rl.errors import library_errors_as_one_line
    from mmprl_rl.export import ExportError

    args = parse_args(argv)
    parser = args.parser
    try:
        with library_errors_as_one_line(parser):
            return _export(args)
    except ExportError as err:
        flag = "--cell" if args.cell is not None else "--best" if args.best else "--all"
        parser.exit(2, f"{parser.prog}: error: {flag}: {err}\n")


def _export(args: argparse.Namespace) -> int:
    import torch

    from mmprl_rl.export import export_actor, export_best, export_map, parse_cell
    from mmprl_rl.map_files import map_path

    torch.set_num_threads(1)
    path = map_path(args.map)
    options = {"formats": tuple(args.formats), "overwrite": args.overwrite}
    if args.all:
        cells = export_map(path, args.out, **options)
        written = {"index": str(args.out / "index.json"), "cells": len(cells)}
    else:
        if args.best:
            files = export_best(path, args.out, **options)
        else:
            files = export_actor(path, parse_cell(",".join(args.cell)), args.out, **options)
        written = {name: str(p) for name, p in files.items()}
        written["cell"] = json.loads(files["policy"].read_text())["cell"]
    print(json.dumps({"map": str(path), "out": str(args.out), **written}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
