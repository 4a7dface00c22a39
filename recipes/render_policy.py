"""Time-lapse renders of a policy's walk (paper Figs. 1 and 6), offscreen (EGL).

    python recipes/render_policy.py --map runs/mmprl_walker2d_demo --best --out best.png
    python recipes/render_policy.py --map runs/mmprl_walker2d_demo --cell 2,1,0,3,2,1 \
        --scenario L3 --overlay overlay.png --gif walk.gif
    python recipes/render_policy.py --baselines runs/ddpg_walker2d_demo --policy ddpg_seed3
    python recipes/render_policy.py --map runs/mmprl_walker2d_demo --heatmap map.png

--out: a strip of frames from the tracking camera (PNG); --overlay: the poses composited
in one wide image from a fixed side camera (PNG); --gif: an animation; --heatmap: the map
as a nested 2-D heatmap. Prints the rendered episode's distance and return.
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
    source = parser.add_argument_group("policy source")
    source.add_argument("--map", type=Path, help=MAP_HELP)
    source.add_argument("--cell", action=ListAction, item=int, extend=False, metavar="I,J,...",
                        what="integers", example="2,1,0,3,2,1",
                        help="grid coordinates of the elite, comma- or space-separated, "
                             "e.g. 2,1,0,3,2,1")
    source.add_argument("--best", action="store_true", help="the map's best elite")
    source.add_argument("--baselines", type=Path, help="a DDPG baseline directory")
    source.add_argument("--policy", help="name of the baseline policy (default: the first)")
    parser.add_argument("--scenario", default="N", help="scenario to render in (e.g. L3)")
    parser.add_argument("--seed", type=int, default=0, help="initial-state noise seed")
    parser.add_argument("--steps", type=int, default=None, help="episode cap (default: the "
                                                                "domain's 1000)")
    parser.add_argument("--frames", type=int, default=8, help="poses in the strip/overlay")
    parser.add_argument("--first", type=int, default=50, help="first step shown (paper: 50)")
    parser.add_argument("--last", type=int, default=500, help="last step shown (paper: 500)")
    parser.add_argument("--out", type=Path, default=None, help="strip PNG")
    parser.add_argument("--overlay", type=Path, default=None, help="overlay time-lapse PNG")
    parser.add_argument("--gif", type=Path, default=None, help="animated GIF")
    parser.add_argument("--gif-every", type=int, default=4, help="control steps per GIF frame")
    parser.add_argument("--heatmap", type=Path, default=None, help="map heatmap PNG (--map)")
    parser.add_argument("--width", type=int, default=320,
                        help="image width in pixels (default 320)")
    parser.add_argument("--height", type=int, default=240,
                        help="image height in pixels (default 240)")
    add_plugin_argument(parser, examples="the map's domain or a scenario form")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parses and checks the arguments; a bad one ends the recipe with one line."""
    from mmprl_rl.cli_flags import import_plugins

    parser = build_parser()
    args = parser.parse_args(argv)
    if (args.map is None) == (args.baselines is None):
        parser.error("give exactly one of --map and --baselines")
    wants_policy = any(p is not None for p in (args.out, args.overlay, args.gif))
    if args.map is not None and wants_policy and (args.cell is None) == (not args.best):
        parser.error("with --map give exactly one of --cell and --best")
    if args.heatmap is not None and args.map is None:
        parser.error("--heatmap needs --map")
    if not wants_policy and args.heatmap is None:
        args.out = Path("render.png")
    if any(p is not None for p in (args.out, args.overlay, args.gif)):
        from mmprl_rl.mujoco_gl import MujocoGLError, check_rendering

        try:
            check_rendering()  # before any work: MuJoCo renders the strip, overlay, GIF
        except MujocoGLError as err:
            parser.error(str(err))
    if not 0 <= args.seed < 2**32:
        parser.error(f"--seed {args.seed}: must be in [0, 2**32 - 1]")
    for flag, value in (("--steps", args.steps), ("--frames", args.frames),
                        ("--gif-every", args.gif_every), ("--width", args.width),
                        ("--height", args.height)):
        if value is not None and value < 1:
            parser.error(f"{flag} {value}: must be an integer >= 1")
    if not 0 <= args.first < args.last:
        parser.error(f"--first {args.first} --last {args.last}: need 0 <= first < last")
    if args.cell is not None:
        args.cell = tuple(args.cell)
    for flag, path in (("--map", args.map), ("--baselines", args.baselines)):
        if path is not None and not path.exists():
            parser.error(f"{flag} {str(path)!r}: no such file or directory")
    import_plugins(parser, args.plugin)
    args.parser = parser
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Renders; an expected library error (a damaged or foreign map or policy directory, a
    bad scenario name) ends it with one line and exit status 2, anything else keeps its
    traceback."""
    from mmprl_rl.errors import library_errors_as_one_line

    args = parse_args(argv)
    with library_errors_as_one_line(args.parser):
        return _render(args)


def _render(args: argparse.Namespace) -> int:
    import torch

    from mmprl_rl.errors import check_scenarios
    from mmprl_rl.viz.render import record_rollout, save_gif, save_overlay, save_strip

    parser = args.parser
    torch.set_num_threads(1)
    written, label, domain, actor = [], "", None, None
    if args.map is not None:
        from mmprl_rl.archive import GridArchive
        from mmprl_rl.map_files import map_path
        from mmprl_rl.networks import actor_from_params

        path = map_path(args.map)
        archive = GridArchive.load(path)
        domain = archive.domain
        check_scenarios(parser, domain, [args.scenario])
        if args.best and len(archive) == 0:
            parser.error(f"--best: the map at {str(path)!r} is empty")
        if args.cell is not None or args.best:
            cell = archive.best().cell if args.best else args.cell
            if len(cell) != len(archive.grid_shape) or any(
                    not 0 <= c < n for c, n in zip(cell, archive.grid_shape, strict=True)):
                parser.error(f"--cell {','.join(map(str, cell))}: needs "
                             f"{len(archive.grid_shape)} coordinates within grid "
                             f"{archive.grid_shape}")
            if cell not in archive:
                parser.error(f"--cell {','.join(map(str, cell))}: that cell of {path} is "
                             f"empty ({len(archive)} elites; use --best or a cell of "
                             f"archive.as_columns()['cell'])")
            elite = archive.elite(cell, with_snapshot=False)
            actor = actor_from_params(archive.network_config, archive.snapshot(cell)["actor"])
            label = f"cell {cell}, map performance {elite.performance:.2f} m"
        if args.heatmap is not None:
            from mmprl_rl.viz.map_plots import plot_map_heatmap

            written.append(plot_map_heatmap(archive, args.heatmap))
    else:
        from mmprl_rl.emitters.ddpg_policies import load_baseline_policies, read_baseline_meta

        meta = read_baseline_meta(args.baselines)
        domain = meta["domain"]
        check_scenarios(parser, domain, [args.scenario])
        policies = dict(load_baseline_policies(args.baselines))
        name = args.policy or next(iter(policies))
        if name not in policies:
            parser.error(f"--policy {name!r}: the directory holds {sorted(policies)}")
        actor, label = policies[name], name
    summary = {"domain": domain, "scenario": args.scenario}
    if actor is not None:
        # in the scenario's own world (the hexapod's N is flat ground, not the training
        # stairs), as in the adaptation experiments
        rollout = record_rollout(actor, domain, scenario=args.scenario, seed=args.seed,
                                 max_steps=args.steps)
        title = f"{domain} {args.scenario}: {label}; this episode {rollout.performance:.2f} m"
        size = {"width": args.width, "height": args.height}
        if args.out is not None:
            written.append(save_strip(rollout, args.out, num_frames=args.frames,
                                      first=args.first, last=args.last, title=title, **size))
        if args.overlay is not None:
            written.append(save_overlay(rollout, args.overlay, num_frames=args.frames,
                                        first=args.first, last=args.last, title=title))
        if args.gif is not None:
            written.append(save_gif(rollout, args.gif, every=args.gif_every, **size))
        summary.update(policy=label, distance_m=rollout.performance,
                       episode_return=rollout.episode_return, steps=rollout.steps,
                       fell=rollout.terminated)
    print(json.dumps({**summary, "written": [str(p) for p in written]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
