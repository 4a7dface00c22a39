"""Command line of the map-creation recipes (``recipes/mmprl_<domain>.py``)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from mmprl_rl.map_creation.backend import AgentBackend
from mmprl_rl.map_creation.config import PRESETS, MapCreationConfig, map_creation_preset

__all__ = ["build_parser", "main"]


def build_parser(domain: str) -> argparse.ArgumentParser:
    """The recipe's arguments: ``--preset``, ``--out``, ``--seed``, ``--backend``, ..."""
    parser = argparse.ArgumentParser(
        description=f"MMPRL map creation (paper Algorithm 1) for the {domain} domain.")
    parser.add_argument("--preset", default="demo", choices=sorted(PRESETS[domain]),
                        help="smoke: seconds; demo (default): a useful map in about 30 min "
                             "on 2 cores; paper: the paper's values and budget")
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default: runs/mmprl_<domain>_<preset>)")
    parser.add_argument("--seed", type=int, default=0, help="seed of everything")
    parser.add_argument("--map-updates", type=int, default=None,
                        help="override the preset's total number of map updates")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint")
    parser.add_argument("--plugin", action="append", default=[], metavar="MODULE_OR_PATH",
                        help="import a module (or .py file) first; repeatable")
    parser.add_argument("--backend", default="local", choices=["local", "ray"],
                        help="local (default): all agents in this process; ray: groups of "
                             "agents as Ray actors (pip install .[ray])")
    parser.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                        help="with --backend ray: the Ray cluster to join (default: start "
                             "Ray on this machine's CPUs)")
    parser.add_argument("--workers", type=int, default=None,
                        help="with --backend ray: number of Ray actors, each running a "
                             "group of agents (default: one per CPU, at most one per agent)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def main(domain: str, argv: Sequence[str] | None = None) -> int:
    """Runs map creation for ``domain`` with the recipe's arguments; returns 0."""
    import torch

    from mmprl_rl.map_creation.driver import MapCreation
    from mmprl_rl.plugins import import_plugin

    args = build_parser(domain).parse_args(argv)
    if args.backend != "ray" and (args.address is not None or args.workers is not None):
        raise SystemExit("--address needs --backend ray (and so does --workers)")
    for plugin in args.plugin:
        import_plugin(plugin)
    torch.set_num_threads(1)
    out = args.out or Path("runs") / f"mmprl_{domain}_{args.preset}"

    def ray_backend(config: MapCreationConfig) -> AgentBackend:
        from mmprl_rl.map_creation.ray_backend import RayBackend

        return RayBackend(config, address=args.address, num_workers=args.workers,
                          plugins=args.plugin)

    factory = ray_backend if args.backend == "ray" else None
    if args.resume:
        run = MapCreation.resume(out, backend_factory=factory,
                                 total_map_updates=args.map_updates)
    else:
        if (out / "checkpoints" / "latest.json").exists():
            raise SystemExit(f"{out} already holds a run: pass --resume to continue it, or "
                             f"choose another --out (nothing was overwritten)")
        overrides = {"seed": args.seed}
        if args.map_updates is not None:
            overrides["total_map_updates"] = args.map_updates
        config = map_creation_preset(domain, args.preset, **overrides)
        backend = factory(config) if factory is not None else None
        run = MapCreation(config, out_dir=out, backend=backend, close_backend=True)
    archive = run.run(progress=not args.no_progress)
    stats = archive.stats
    summary = {"domain": domain, "preset": args.preset, "out": str(out),
               "map_updates": run.map_updates, "env_steps": run.env_steps,
               "wall_time_s": round(run.wall_time, 1), "num_elites": stats.num_elites,
               "coverage": stats.coverage, "qd_score": stats.qd_score,
               "best_m": stats.obj_max, "mean_m": stats.obj_mean, "std_m": stats.obj_std}
    print(json.dumps(summary, indent=2))
    return 0
