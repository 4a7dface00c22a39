"""The map report: one self-contained HTML page to explore a map (docs/map_report.md).

    python recipes/map_report.py --map runs/mmprl_walker2d_demo --out walker_map.html
    python recipes/map_report.py --map runs/mmprl_hexapod_demo/map \
        --adapt runs/adapt_hexapod_demo --clips 4 --out hexapod_map.html
    python recipes/map_report.py --map runs/mmprl_walker2d_demo --out map.html \
        --overwrite --screenshot map.png

--map: a saved map or a run directory (its map/, else the map of its latest checkpoint;
its metrics.csv and reevaluation.csv are plotted). --adapt: an output directory of
recipes/adapt_eval.py. --clips K: clips of the K best cells and of up to K cells M-BOA
tried per scenario (0: none; rendering needs MuJoCo's EGL). --screenshot PNG: also a
screenshot of the page (needs playwright and a Chromium). A bad argument ends it with one
line naming the value, exit status 2; an existing --out or --screenshot is never replaced
without --overwrite. Prints what it wrote as JSON.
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
    from mmprl_rl.cli_flags import MAP_HELP, ListAction, add_plugin_argument

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--map", type=Path, required=True,
                        help=f"{MAP_HELP}, or a run directory whose map is in its latest "
                             f"checkpoint")
    parser.add_argument("--adapt", type=Path, default=None,
                        help="an output directory of recipes/adapt_eval.py")
    parser.add_argument("--out", type=Path, default=Path("map_report.html"),
                        help="the HTML file (default: map_report.html)")
    parser.add_argument("--clips", type=int, default=8,
                        help="clips of the best cells and of the cells M-BOA tried per "
                             "scenario (default 8; 0: none)")
    parser.add_argument("--clip-seconds", type=float, default=4.0,
                        help="episode time shown per clip (default 4 s)")
    dims = {"action": ListAction, "item": int, "extend": False, "metavar": "D,D,...",
            "what": "grid dimensions", "example": "0,2,4"}
    parser.add_argument("--x-dims", default=None, **dims,
                        help="grid dimensions across, outermost first, comma- or "
                             "space-separated (default 0,2,4)")
    parser.add_argument("--y-dims", default=None, **dims,
                        help="grid dimensions up, outermost first (default 1,3,5)")
    parser.add_argument("--screenshot", type=Path, default=None,
                        help="also save a PNG screenshot of the page (headless Chromium)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out / --screenshot (default: refuse)")
    add_plugin_argument(parser, examples="the map's domain")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parses and checks the arguments; a bad one ends the recipe with one line."""
    from mmprl_rl.cli_flags import import_plugins

    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("x_dims", "y_dims"):
        if getattr(args, name) is not None:
            setattr(args, name, tuple(getattr(args, name)))
    if args.clips < 0:
        parser.error(f"--clips {args.clips}: must be an integer >= 0")
    if not args.clip_seconds > 0:
        parser.error(f"--clip-seconds {args.clip_seconds}: must be > 0")
    if args.clips > 0:
        from mmprl_rl.mujoco_gl import MujocoGLError, check_rendering

        try:
            check_rendering()  # before any work: MuJoCo renders the clips
        except MujocoGLError as err:
            parser.error(f"--clips {args.clips}: {err} (or --clips 0)")
    if not args.map.exists():
        parser.error(f"--map {str(args.map)!r}: no such file or directory")
    if args.adapt is not None and not args.adapt.is_dir():
        parser.error(f"--adapt {str(args.adapt)!r}: no such directory")
    for flag, path in (("--out", args.out), ("--screenshot", args.screenshot)):
        if path is not None and path.is_dir():
            parser.error(f"{flag} {str(path)!r}: is a directory")
        if path is not None and path.exists() and not args.overwrite:
            parser.error(f"{flag} {str(path)!r}: exists (pass --overwrite to replace it)")
    if args.screenshot is not None:
        from mmprl_rl.report.browser import find_chromium

        try:
            import playwright  # noqa: F401
        except ImportError:
            parser.error(f"--screenshot {str(args.screenshot)!r}: needs the playwright "
                         f"package (pip install '.[report]')")
        if find_chromium() is None:
            parser.error(f"--screenshot {str(args.screenshot)!r}: no Chromium found "
                         f"(apt-get install chromium, or set MMPRL_CHROMIUM)")
    import_plugins(parser, args.plugin)
    args.parser = parser
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Writes the report; an expected error (a missing, damaged or foreign map, adaptation
    runs of another map) ends it with one line and exit status 2, anything else keeps its
    traceback."""
    from mmprl_rl.errors import library_errors_as_one_line

    args = parse_args(argv)
    with library_errors_as_one_line(args.parser):
        return _report(args)


def _report(args) -> int:
    import torch

    from mmprl_rl.archive import ArchiveFormatError
    from mmprl_rl.report import ReportError, make_report

    torch.set_num_threads(1)
    parser = args.parser
    try:
        written = make_report(args.map, args.out, adapt=args.adapt, clips=args.clips,
                              overwrite=args.overwrite, clip_seconds=args.clip_seconds,
                              x_dims=args.x_dims, y_dims=args.y_dims,
                              progress=lambda line: print(line, file=sys.stderr))
    except ReportError as err:
        parser.error(f"--{err.source} {err.path!r}: {err}")
    except ArchiveFormatError as err:  # a damaged or foreign map: its message names the file
        parser.error(f"--map {str(args.map)!r}: {err}")
    if args.screenshot is not None:
        from mmprl_rl.report.browser import save_screenshot

        written["screenshot"] = str(save_screenshot(args.out, args.screenshot))
    print(json.dumps(written, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
