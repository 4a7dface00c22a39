"""The command line of every map-making recipe: a preset, overrides, the loop, a summary.

``recipes/mmprl_walker2d.py``, ``recipes/mmprl_hexapod.py``,
``recipes/map_elites_walker2d.py`` and ``recipes/ddpg_baselines.py`` call :func:`main` with
their method. The configuration is resolved in this order, and saved as the run's
``config.json``:

1. ``--preset`` (``PRESETS[method][domain][name]``, :mod:`mmprl_rl.presets`);
2. ``--config FILE`` (JSON or YAML, any part of the configuration);
3. ``--set key=value`` (repeatable, dotted: ``--set emitter.ddpg.batch_size=128``);
4. ``--seed``, ``--map-updates``, ``--env-steps``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from mmprl_rl.config import ConfigError, apply_overrides, load_file, merge
from mmprl_rl.presets import PRESETS, preset
from mmprl_rl.qd import RunConfig

__all__ = ["build_parser", "main", "resolve_config"]

_TITLES = {"mmprl": "MMPRL map creation (paper Algorithm 1)",
           "map_elites": "MAP-Elites, the map-creation baseline (paper Sec. IV-E-1)",
           "ddpg": "Standalone DDPG policies, the adaptation baseline (paper Sec. IV-E-2)"}


def build_parser(method: str, *, domain: str | None = None) -> argparse.ArgumentParser:
    """The arguments of ``method``'s recipe (``domain`` fixed, or chosen by ``--domain``)."""
    where = f" for the {domain} domain" if domain else ""
    parser = argparse.ArgumentParser(description=f"{_TITLES[method]}{where}.")
    if domain is None:
        domains = sorted(PRESETS[method])
        parser.add_argument("--domain", default=domains[-1] if "walker2d" not in domains
                            else "walker2d", choices=domains)
    parser.add_argument("--preset", default="demo", choices=["smoke", "demo", "paper"],
                        help="smoke: seconds; demo (default): a useful result on a 2-core "
                             "laptop; paper: the paper's values and budget")
    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="JSON or YAML file with fields to change (any part of the "
                             "run's config.json)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        dest="assignments",
                        help="change one field, e.g. --set emitter.ddpg.batch_size=128 "
                             "(repeatable; applied after --config)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"output directory (default: runs/{method}_<domain>_<preset>)")
    parser.add_argument("--seed", type=int, default=None, help="seed of everything")
    parser.add_argument("--map-updates", type=int, default=None,
                        help="the map-update budget (with --resume: a new stopping point)")
    parser.add_argument("--env-steps", type=int, default=None,
                        help="also stop after this many environment steps")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint")
    parser.add_argument("--plugin", action="append", default=[], metavar="MODULE_OR_PATH",
                        help="import a module (or .py file) first, e.g. a custom emitter "
                             "or domain; repeatable")
    if method != "map_elites":
        parser.add_argument("--backend", default="local", choices=["local", "ray"],
                            help="local (default): all agents in this process; ray: groups "
                                 "of agents as Ray actors (pip install .[ray])")
        parser.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                            help="with --backend ray: the Ray cluster to join (default: "
                                 "start Ray on this machine's CPUs)")
        parser.add_argument("--workers", type=int, default=None,
                            help="with --backend ray: number of Ray actors (default: one "
                                 "per CPU, at most one per agent)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def resolve_config(method: str, domain: str, args: argparse.Namespace) -> RunConfig:
    """The run's configuration from the preset and the overriding arguments."""
    config = preset(method, domain, args.preset)
    if args.config is not None:
        config = merge(config, load_file(args.config))
    config = apply_overrides(config, args.assignments)
    if args.seed is not None:
        config = config.replace(seed=args.seed)
    budget = {k: v for k, v in (("total_map_updates", args.map_updates),
                                ("total_env_steps", args.env_steps)) if v is not None}
    if budget:
        try:
            config = config.replace(loop=config.loop.replace(**budget))
        except ValueError as err:
            raise ConfigError(str(err)) from err
    if config.domain != domain:
        raise ConfigError(f"the configuration is for domain {config.domain!r}, this recipe "
                          f"runs {domain!r}")
    return config


def main(method: str, argv: Sequence[str] | None = None, *, domain: str | None = None) -> int:
    """Runs ``method``'s recipe with command-line arguments ``argv``; returns 0.

    Bad arguments end the program with one line that names the bad value.
    """
    import torch

    from mmprl_rl.plugins import import_plugin
    from mmprl_rl.qd import QDLoop

    args = build_parser(method, domain=domain).parse_args(argv)
    domain = domain or args.domain
    backend = getattr(args, "backend", "local")
    if backend != "ray" and (getattr(args, "address", None) is not None
                             or getattr(args, "workers", None) is not None):
        raise SystemExit("--address needs --backend ray (and so does --workers)")
    for plugin in args.plugin:
        import_plugin(plugin)
    torch.set_num_threads(1)
    out = args.out or Path("runs") / f"{method}_{domain}_{args.preset}"

    def build_emitter(config: RunConfig):
        if backend != "ray":
            return config.emitter.build(config)
        from mmprl_rl.emitters.ray_agents import RayBackend

        return config.emitter.build(config, backend=lambda run: RayBackend(
            run, address=args.address, num_workers=args.workers, plugins=args.plugin))

    try:
        if args.resume:
            if args.config is not None or args.assignments or args.seed is not None:
                raise ConfigError("--resume continues the run with its saved configuration: "
                                  "leave out --config, --set and --seed")
            loop = QDLoop.resume(out, emitter=build_emitter,
                                 total_map_updates=args.map_updates,
                                 total_env_steps=args.env_steps)
        else:
            if (out / "checkpoints" / "latest.json").exists():
                raise SystemExit(f"{out} already holds a run: pass --resume to continue it, "
                                 f"or choose another --out (nothing was overwritten)")
            loop = QDLoop(resolve_config(method, domain, args), out_dir=out,
                          emitter=build_emitter)
    except ConfigError as err:
        raise SystemExit(f"error: {err}") from None
    loop.run(progress=not args.no_progress)
    print(json.dumps({"method": method, "preset": args.preset, **loop.summary()}, indent=2))
    return 0
