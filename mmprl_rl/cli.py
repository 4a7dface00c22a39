"""The command line of every map-making recipe: a preset, overrides, the loop, a summary.

The ``mmprl-map`` console script (:mod:`mmprl_rl.map_cli`, which ``recipes/mmprl_*.py`` call)
and ``recipes/ddpg_baselines.py`` call :func:`main` with their method. The configuration
is resolved in this order, and saved as the run's ``config.json``:

1. ``--preset`` (``PRESETS[method][domain][name]``, :mod:`mmprl_rl.presets`);
2. ``--config FILE`` (JSON or YAML, any part of the configuration);
3. ``--set key=value`` (repeatable, dotted: ``--set emitter.ddpg.batch_size=128``);
4. ``--seed``, ``--map-updates``, ``--env-steps``.

The recipe checks its arguments before it builds anything: a value out of range ends it
with one line naming the flag, the value and what is allowed (exit status 2, argparse's
``error``). It then holds ``--out`` for the run's life
(:func:`mmprl_rl.checkpoint.hold_run_dir`), so a second run into the same directory is
refused at once, and records the recipe and preset in ``recipe.json``. ``--resume``
continues the saved run: a ``--preset``, ``--seed``, ``--config`` or ``--set`` that
contradicts it is refused, and so is a budget below what is done. Expected errors
(configuration, a busy, read-only or full disk) end the program with one line; unexpected
ones keep their traceback (:mod:`mmprl_rl.errors`, shared with the other command
lines). docs/failures.md lists what the user sees.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mmprl_rl.checkpoint import atomic_write_json, hold_run_dir
from mmprl_rl.cli_flags import (
    add_domain_argument,
    add_plugin_argument,
    check_domain,
    import_plugins,
)
from mmprl_rl.config import ConfigError, apply_overrides, load_file, merge
from mmprl_rl.errors import run_errors_as_one_line
from mmprl_rl.presets import PRESETS, preset
from mmprl_rl.qd import RunConfig
from mmprl_rl.qd.records import CHECKPOINTS_DIR, foreign_entries, read_config

__all__ = ["BACKENDS", "DEFAULT_DOMAIN", "build_parser", "describe", "domain_preset", "main",
           "resolve_backend", "resolve_config"]

_TITLES = {"mmprl": "MMPRL map creation (paper Algorithm 1)",
           "map_elites": "MAP-Elites, the map-creation baseline (paper Sec. IV-E-1)",
           "ddpg": "Standalone DDPG policies, the adaptation baseline (paper Sec. IV-E-2)"}


MAX_SEED = 2**32 - 1
"""The largest seed (NumPy's and MuJoCo's seeds are unsigned 32-bit integers)."""

DEFAULT_DOMAIN = "walker2d"
"""The robot of the map recipes when neither the recipe nor ``--domain`` names one."""

PRESET_TEMPLATE_DOMAIN = "walker2d"
"""Whose presets a registered domain without presets of its own starts from
(:func:`domain_preset`)."""

RECIPE_FILE = "recipe.json"
"""The run directory's record of the recipe and preset that started the run."""


def _integer(text: str, low: int, high: int | None, allowed: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer ({allowed})") from None
    if value < low or (high is not None and value > high):
        raise argparse.ArgumentTypeError(f"{value} is not allowed ({allowed})")
    return value


def _seed(text: str) -> int:
    return _integer(text, 0, MAX_SEED, f"a seed is an integer from 0 to {MAX_SEED}")


def _count(text: str) -> int:
    return _integer(text, 1, None, "a positive integer")


BACKENDS = ("auto", "local", "ray")
"""The ``--backend`` choices of the DDPG recipes (``auto`` resolves with
:func:`resolve_backend`)."""


def resolve_backend(requested: str, *, preset: str | None, cpu_count: int | None = None,
                    ray_installed: bool | None = None) -> str:
    """The backend a run uses: ``"local"`` or ``"ray"``.

    ``auto`` picks Ray (both cores of a laptop, the same map as the local backend) when
    Ray is installed, the machine has more than one CPU and the preset is not ``smoke``
    (a run of seconds, which Ray's start of a few seconds would dominate); otherwise
    ``local``.

    Args:
        requested: ``"auto"``, ``"local"`` or ``"ray"``.

    Keyword Args:
        preset: The run's preset name (``None``: the default, ``demo``).
        cpu_count: CPUs of this machine (default: ``os.cpu_count()``).
        ray_installed: Whether Ray can be imported (default: looked up).
    """
    if requested not in BACKENDS:
        raise ConfigError(f"backend {requested!r} is not one of {', '.join(BACKENDS)}")
    if requested != "auto":
        return requested
    if cpu_count is None:
        cpu_count = os.cpu_count() or 1
    if ray_installed is None:
        ray_installed = importlib.util.find_spec("ray") is not None
    return "ray" if ray_installed and cpu_count > 1 and preset != "smoke" else "local"


# Run times of the presets on a 2-core machine (docs/results.md): MMPRL's maps per robot.
_DURATIONS = {("mmprl", "walker2d"): ("about 30 minutes", "about 2 hours"),
              ("mmprl", "hexapod"): ("about 35 minutes", "about 2.5 hours")}


def _preset_help(method: str, domain: str | None) -> str:
    """The --preset help with the run times of ``domain``'s presets where measured."""
    demo, long = _DURATIONS.get((method, domain), ("half an hour or so", "hours"))
    where = f" ({domain}, docs/results.md)" if (method, domain) in _DURATIONS else ""
    quick = "; quick: a first look, a map worth exploring in about 5 minutes" \
        if method == "mmprl" else ""
    longer = f"; long: {long}" if method == "mmprl" else ""
    return (f"smoke: seconds{quick}; demo (default): a useful result on a 2-core laptop in "
            f"{demo}{longer}{where}; paper: the paper's values and budget (with --resume: "
            f"the saved run's)")


def build_parser(method: str, *, domain: str | None = None,
                 parents: Sequence[argparse.ArgumentParser] = ()) -> argparse.ArgumentParser:
    """The arguments of ``method``'s recipe, after those of ``parents`` (``mmprl-map``'s
    ``--method``).

    Args:
        method: ``"mmprl"``, ``"map_elites"`` or ``"ddpg"``.

    Keyword Args:
        domain: The robot when ``--domain`` is left out (default: walker2d); ``--domain``
            takes any registered domain, a ``--plugin``'s too.
        parents: Parsers whose arguments come first.
    """
    default = domain or DEFAULT_DOMAIN
    parser = argparse.ArgumentParser(description=f"{_TITLES[method]}, on the {default} "
                                                 f"domain unless --domain names another.",
                                     parents=list(parents))
    add_domain_argument(parser, default=default)
    names = sorted({name for by_domain in PRESETS[method].values() for name in by_domain})
    parser.add_argument("--preset", default=None, choices=names, help=_preset_help(method, domain))
    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="JSON or YAML file with fields to change (any part of the "
                             "run's config.json)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        dest="assignments",
                        help="change one field, e.g. --set emitter.ddpg.batch_size=128 "
                             "(repeatable; applied after --config)")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"output directory (default: runs/{method}_<domain>_<preset>)")
    parser.add_argument("--seed", type=_seed, default=None,
                        help=f"seed of everything (0 to {MAX_SEED})")
    parser.add_argument("--map-updates", type=_count, default=None,
                        help="the map-update budget (with --resume: a new stopping point, "
                             "not below the updates done)")
    parser.add_argument("--env-steps", type=_count, default=None,
                        help="also stop after this many environment steps")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint")
    add_plugin_argument(parser, examples="a custom domain (then --domain NAME), scenario "
                                         "form or emitter")
    if method != "map_elites":
        parser.add_argument("--backend", default="auto", choices=list(BACKENDS),
                            help="auto (default): ray when Ray is installed, the machine has "
                                 "more than one CPU and the preset is not smoke, else local; "
                                 "local: all agents in this process, on one core; ray: groups "
                                 "of agents as Ray actors, one per CPU (pip install .[ray]); "
                                 "the same map on every backend")
        parser.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                            help="with --backend ray: the Ray cluster to join (default: "
                                 "start Ray on this machine's CPUs)")
        parser.add_argument("--workers", type=_count, default=None,
                            help="with --backend ray: number of Ray actors (default: one "
                                 "per CPU, at most one per agent)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def _with_arguments(config: RunConfig, args: argparse.Namespace) -> RunConfig:
    """``config`` with ``--config``, ``--set`` and ``--seed`` applied, in that order."""
    if args.config is not None:
        config = merge(config, load_file(args.config))
    config = apply_overrides(config, args.assignments)
    if args.seed is not None:
        config = config.replace(seed=args.seed)
    return config


def domain_preset(method: str, domain: str, name: str) -> RunConfig:
    """``method``'s preset ``name`` for ``domain``.

    A domain with presets of its own (:data:`~mmprl_rl.presets.PRESETS`) gets them; a
    registered domain without (a ``--plugin``'s) gets the Walker2D's preset of that name
    with its ``domain`` replaced: the same emitter, loop and budget, no ``task_kwargs``,
    and the networks of the domain's ``NETWORK``. ``--config`` / ``--set`` change the rest.

    Raises:
        ConfigError: An unknown method or preset name, or a domain that is not registered
            (the message lists the known ones).
    """
    from domains.common import registry

    domains = PRESETS.get(method, {})
    if domain in domains or domain not in registry.DOMAINS:
        return preset(method, domain, name)
    return preset(method, PRESET_TEMPLATE_DOMAIN, name).replace(domain=domain, task_kwargs={})


def resolve_config(method: str, domain: str, args: argparse.Namespace) -> RunConfig:
    """The run's configuration from the preset and the overriding arguments."""
    config = _with_arguments(domain_preset(method, domain, args.preset or "demo"), args)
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


def main(method: str, argv: Sequence[str] | None = None, *, domain: str | None = None,
         parents: Sequence[argparse.ArgumentParser] = ()) -> int:
    """Runs ``method``'s recipe with command-line arguments ``argv``; returns 0.

    Bad arguments (a ``--domain`` no ``--plugin`` registered among them) end the program
    with one line that names the bad value (exit status 2); a refused resume, a busy
    ``--out`` and a disk error with one line (status 1).

    Keyword Args:
        domain: The robot when ``--domain`` is left out (``recipes/mmprl_<robot>.py``);
            default walker2d.
        parents: Parsers whose arguments come first (``mmprl-map``'s ``--method``).
    """
    import torch

    from mmprl_rl.qd import QDLoop

    parser = build_parser(method, domain=domain, parents=parents)
    args = parser.parse_args(argv)
    requested = getattr(args, "backend", "local")
    for flag in ("address", "workers"):
        if requested != "ray" and getattr(args, flag, None) is not None:
            parser.error(f"argument --{flag}: {getattr(args, flag)} needs --backend ray")
    import_plugins(parser, args.plugin)
    check_domain(parser, args.domain)
    domain = args.domain
    torch.set_num_threads(1)
    out = args.out or Path("runs") / f"{method}_{domain}_{args.preset or 'demo'}"

    backend = "local"

    def build_emitter(config: RunConfig):
        if backend != "ray":
            return config.emitter.build(config)
        from mmprl_rl.emitters.ray_backend import RayBackend

        return config.emitter.build(config, backend=lambda run: RayBackend(
            run, address=args.address, num_workers=args.workers, plugins=args.plugin))

    with run_errors_as_one_line(out):
        config = None if args.resume else resolve_config(method, domain, args)
        with hold_run_dir(out):
            chosen = _check_resume(method, domain, args, out) if args.resume else (
                args.preset or "demo")
            backend = resolve_backend(requested, preset=chosen)
            if args.resume:
                loop = QDLoop.resume(out, emitter=build_emitter,
                                     total_map_updates=args.map_updates,
                                     total_env_steps=args.env_steps)
            else:
                _check_fresh_out(out)
                atomic_write_json({"method": method, "preset": chosen}, out / RECIPE_FILE)
                loop = QDLoop(config, out_dir=out, emitter=build_emitter)
            # what runs, on stderr with the progress bar: stdout stays the JSON summary
            print(describe(loop.config, loop.emitter.network_config, preset=chosen,
                           backend=backend), file=sys.stderr, flush=True)
            try:
                loop.run(progress=not args.no_progress)
            except KeyboardInterrupt:
                print(_interrupted(out, round_=loop.round), file=sys.stderr)
                return 130
    print(json.dumps({"method": method, "preset": chosen, **loop.summary()}, indent=2))
    return 0


def _check_fresh_out(out: Path) -> None:
    """Refuses to start a new run in ``out`` when it holds a checkpointed run (continued
    with ``--resume``) or anything a run did not write: a user's files are never
    overwritten or deleted. A run killed before its first checkpoint starts again."""
    if (out / CHECKPOINTS_DIR / "latest.json").exists():
        raise ConfigError(f"{out} already holds a run: pass --resume to continue it, or "
                          f"choose another --out (nothing was overwritten)")
    foreign = foreign_entries(out)
    if foreign:
        listed = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        raise ConfigError(f"--out {out} holds files that are not a run's ({listed}): choose "
                          f"an empty or new directory (nothing was overwritten)")


def _interrupted(out: Path, *, round_: int) -> str:
    """The one line of a run stopped by Ctrl-C: where it stopped and how to go on."""
    pointer = out / CHECKPOINTS_DIR / "latest.json"  # replaced atomically: whole or absent
    if not pointer.is_file():
        return (f"interrupted after round {round_}, before the first checkpoint; running the "
                f"command again starts the run in {out} anew")
    saved = json.loads(pointer.read_text())["round"]
    return (f"interrupted after round {round_}; --resume --out {out} continues from the "
            f"checkpoint of round {saved}")


def describe(config: RunConfig, network: Any, *, preset: str,
             backend: str | None = None) -> str:
    """One line saying what a run runs: each emitter in its own words
    (:meth:`~mmprl_rl.qd.EmitterConfig.describe`), networks, task, budget and, when
    given, the backend (printed by the recipes before the first round)."""
    parts = [f"{config.domain}, preset {preset}, seed {config.seed}: emitter "
             f"{type(config.emitter).kind}", config.emitter.describe()]
    parts += [f"beside it {name}: {side.describe()}"
              for name, side in config.side_emitters.items()]
    parts.append(f"actor {list(network.actor_hidden)}, critic "
                 f"{network.critic_obs_units}+{network.critic_action_units} -> "
                 f"{list(network.critic_hidden)}")
    if config.task_kwargs:
        parts.append("task " + ", ".join(f"{k}={v}" for k, v in config.task_kwargs.items()))
    parts.append(f"budget {config.loop.total_map_updates:,} map updates")
    if backend is not None:
        parts.append(f"backend {backend}")
    return "; ".join(parts)


def _check_resume(method: str, domain: str, args: argparse.Namespace, out: Path) -> str | None:
    """Refuses flags that contradict the run saved in ``out``; returns its preset."""
    if not (out / "config.json").is_file():
        if not (out / "checkpoints" / "latest.json").is_file():
            raise ConfigError(f"{out} holds no run to resume (no config.json, no "
                              f"checkpoints/latest.json): leave out --resume to start one")
        return args.preset
    recipe = {}
    if (out / RECIPE_FILE).is_file():
        recipe = json.loads((out / RECIPE_FILE).read_text())
    if recipe.get("method", method) != method:
        raise ConfigError(f"{out} holds a {recipe['method']} run, this recipe runs {method}")
    saved_preset = recipe.get("preset")
    if args.preset is not None and saved_preset is not None and args.preset != saved_preset:
        raise ConfigError(f"--resume continues the run with its saved configuration: "
                          f"--preset {args.preset} contradicts its preset {saved_preset} "
                          f"(leave --preset out)")
    saved = read_config(out)
    if saved.domain != domain:
        raise ConfigError(f"{out} holds a run on domain {saved.domain!r}, this recipe runs "
                          f"{domain!r}")
    changed = _differences(saved.to_dict(), _with_arguments(saved, args).to_dict())
    if changed:
        key, (was, now) = next(iter(changed.items()))
        more = f" and {len(changed) - 1} more" if len(changed) > 1 else ""
        raise ConfigError(f"--resume continues the run with its saved configuration: "
                          f"--seed/--config/--set change {key} from {was!r} to "
                          f"{now!r}{more} (leave them out; --map-updates and --env-steps "
                          f"extend the budget)")
    return saved_preset if saved_preset is not None else args.preset


def _differences(a: Mapping[str, Any], b: Mapping[str, Any],
                 prefix: str = "") -> dict[str, tuple[Any, Any]]:
    """The dotted keys whose values differ between two nested dicts."""
    out: dict[str, tuple[Any, Any]] = {}
    for key in sorted(set(a) | set(b), key=str):
        x, y = a.get(key), b.get(key)
        if isinstance(x, Mapping) and isinstance(y, Mapping):
            out.update(_differences(x, y, f"{prefix}{key}."))
        elif x != y:
            out[f"{prefix}{key}"] = (x, y)
    return out
