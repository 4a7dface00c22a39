"""The command line of an adaptation session on a real robot: ``mmprl-adapt`` (Sec. II-B-2).

One program run per step of :class:`~mmprl_rl.adaptation.session.AdaptationSession`, so a
person at the robot types one short command per trial::

    mmprl-adapt start --map runs/mmprl_walker2d_demo/map --session adapt/L3
    mmprl-adapt next --session adapt/L3          # which elite to run, and its policy file
    mmprl-adapt tell 1.73 --session adapt/L3     # the distance it walked (m)
    mmprl-adapt status --session adapt/L3        # trials, best, stopping rule
    mmprl-adapt undo --session adapt/L3          # a mistyped distance: take it back
    mmprl-adapt export-best --session adapt/L3 --out best_policy

``recipes/adapt_session.py`` is the same program. Every command prints a few lines (or
one JSON object with ``--json``). A bad value or a command the session cannot take now
ends with one line, ``mmprl-adapt <command>: error: <why>`` (exit status 2); another
command holding the session, or a full or read-only disk, with one line and status 1.
docs/real_robot.md is the guide.

The arguments are checked before anything heavy is imported, and ``next`` (unless it
exports), ``status``, ``undo`` and a refused ``tell`` read the session file alone: none of
them imports torch, GPyTorch, MuJoCo, Ray or TensorDict, so the robot-side commands answer
about as fast as Python starts. The GP (torch and GPyTorch) runs in ``start`` and in a
``tell`` that records: M-BOA conditions on the new distance and records the suggestion
that the following ``next`` hands out. A ``next`` that exports needs the export's
libraries (torch included); a session file of before those records is replayed by
``next`` with the GP.
``start --plugin X`` records ``X`` in the session; the commands that export a policy
(``next``, ``export-best``) import the recorded plugins unless ``--plugin`` is given again,
which then replaces them for that command.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

__all__ = ["build_parser", "main"]

_EXPORT_FORMATS = ("torch_export", "onnx")  # mmprl_rl.export.FORMATS (a test checks)


def _distance(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a number (the distance walked in metres, e.g. 1.73; "
            f"negative if it went backwards)") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not allowed (the distance walked in metres must be finite)")
    return value


def _max_trials(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed (an integer >= 1)")
    return value


def _alpha(text: str) -> float | None:
    if text.lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed (a number in (0, 1], or "
                                         f"'none' to stop only after --max-trials)")
    return value


def _add_formats(parser: argparse.ArgumentParser) -> None:
    """``--formats`` (``--format`` too), as ``recipes/export_policy.py``'s."""
    from mmprl_rl.cli_flags import ListAction

    parser.add_argument("--formats", "--format", action=ListAction, allowed=_EXPORT_FORMATS,
                        default=None, dest="formats",
                        help="model files to write, space- or comma-separated (default: "
                             "all: torch_export and onnx; onnx needs pip install "
                             "'.[export]')")


def build_parser() -> argparse.ArgumentParser:
    """The ``mmprl-adapt`` parser and its subcommands."""
    from mmprl_rl.adaptation.config import PRESETS
    from mmprl_rl.cli_flags import MAP_HELP, add_plugin_argument

    parser = argparse.ArgumentParser(
        prog="mmprl-adapt",
        description="M-BOA adaptation on a real robot, one command per step (paper Sec. "
                    "II-B-2): start a session on a map, then next / tell per trial.")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--session", type=Path, required=True, metavar="DIR",
                        help="the session directory (all its state)")
    common.add_argument("--json", action="store_true", help="print one JSON object")
    add_plugin_argument(common, examples="the map's domain, when a plugin defines it")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    start = sub.add_parser("start", parents=[common], help="start a session on a map")
    start.add_argument("--map", type=Path, required=True, metavar="DIR",
                       help=MAP_HELP)
    start.add_argument("--preset", default="paper", choices=sorted(PRESETS),
                       help="M-BOA options: paper (default; alpha 0.95, max 50 trials) or "
                            "ite (the IT&E code: alpha 0.9, max 20 trials)")
    start.add_argument("--max-trials", type=_max_trials, default=None, metavar="N",
                       help="stop after N trials at the latest (default: the preset's)")
    start.add_argument("--alpha", type=_alpha, default=argparse.SUPPRESS, metavar="A",
                       help="stop once the best trial reaches A x the best predicted "
                            "distance; 'none': only --max-trials stops")

    nxt = sub.add_parser("next", parents=[common], help="the elite to try next")
    nxt.add_argument("--no-export", action="store_true",
                     help="do not export the elite's policy files (fast: no export "
                          "libraries; e.g. for a map exported beforehand with "
                          "export_policy.py --all)")
    _add_formats(nxt)

    tell = sub.add_parser("tell", parents=[common],
                          help="the distance the pending suggestion walked")
    tell.add_argument("distance", type=_distance, metavar="DISTANCE",
                      help="metres walked (negative: backwards)")
    tell.add_argument("--force", action="store_true",
                      help="record a distance of more than 3 times the map's best too "
                           "(refused otherwise: most likely cm or mm)")

    sub.add_parser("status", parents=[common], help="trials, best, stopping rule")
    sub.add_parser("undo", parents=[common],
                   help="take back the last tell (its suggestion is pending again)")

    best = sub.add_parser("export-best", parents=[common],
                          help="export the best tested elite's policy")
    best.add_argument("--out", type=Path, required=True, metavar="DIR",
                      help="the export directory (replaced if it exists)")
    _add_formats(best)
    for name, command in sub.choices.items():
        command.set_defaults(command_parser=command, command=name)
    return parser


# -- text ---------------------------------------------------------------------------------

def _m(value: float) -> str:
    return f"{value:.3f} m"


def _rule(status: Any) -> str:
    cfg = status.config
    cap = f"after {cfg.max_trials} trials"
    if status.threshold is None:
        return f"stop {cap}"
    return (f"stop when the best reaches {cfg.alpha:g} x {_m(status.max_mean)} = "
            f"{_m(status.threshold)}, or {cap}")


def _stopped(status: Any, session: Path) -> str:
    best = status.best
    why = ("the best trial reached alpha x the best predicted distance"
           if status.stop_reason == "alpha" else
           f"{status.config.max_trials} trials done" if status.stop_reason == "max_trials"
           else status.stop_reason)
    return (f"M-BOA stops after {len(status.trials)} trials ({status.stop_reason}: {why}): "
            f"use cell {best.cell}, {_m(best.distance)} (trial {best.trial})\n"
            f"  export it: mmprl-adapt export-best --session {session} --out DIR")


def _policy_lines(policy: dict[str, Path]) -> list[str]:
    return [f"  {name}: {path}" for name, path in policy.items()]


def _print(args: argparse.Namespace, data: dict[str, Any], text: str) -> None:
    print(json.dumps(data, indent=1, sort_keys=True) if args.json else text)


# -- plugins ------------------------------------------------------------------------------

def _recorded(plugin: str) -> str:
    """A ``--plugin`` as ``start`` records it: a ``.py`` file by its absolute path (later
    commands may run in another directory), a module by its name."""
    return str(Path(plugin).resolve()) if plugin.endswith(".py") else plugin


def _import_session_plugins(args: argparse.Namespace, parser: argparse.ArgumentParser,
                            session: Any) -> None:
    """Imports the plugins ``start`` recorded, unless ``--plugin`` was given (then those
    were imported instead), before an export needs the map's domain."""
    if not args.plugin:
        from mmprl_rl.cli_flags import import_plugins

        import_plugins(parser, session.plugins)


@contextlib.contextmanager
def _export_errors_as_one_line(parser: argparse.ArgumentParser) -> Iterator[None]:
    """An export's refusal (:class:`mmprl_rl.export.ExportError`) and the library's
    errors as one line, exit status 2 (imports the export module: enter it only where a
    policy is exported)."""
    from mmprl_rl.errors import library_errors_as_one_line
    from mmprl_rl.export import ExportError

    try:
        with library_errors_as_one_line(parser):
            yield
    except ExportError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")


# -- commands -----------------------------------------------------------------------------

def _start(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    from mmprl_rl.adaptation.config import MBOAConfig
    from mmprl_rl.adaptation.session import AdaptationSession

    overrides: dict[str, Any] = {}
    if args.max_trials is not None:
        overrides["max_trials"] = args.max_trials
    if "alpha" in vars(args):
        overrides["alpha"] = args.alpha
    try:
        MBOAConfig.from_preset(args.preset, **overrides)
    except (TypeError, ValueError) as err:
        parser.error(str(err))
    from mmprl_rl.map_files import map_path, record_files

    try:
        record_files(map_path(args.map))  # no map there: one line before torch is imported
    except (FileNotFoundError, ValueError) as err:
        parser.error(f"--map: {err}")
    from mmprl_rl.errors import library_errors_as_one_line

    with library_errors_as_one_line(parser):
        session = AdaptationSession.start(map_path(args.map), args.session,
                                          preset=args.preset,
                                          plugins=[_recorded(p) for p in args.plugin],
                                          **overrides)
    status = session.status()
    cfg = status.config
    seconds = status.episode_seconds
    timing = "" if seconds is None else f"; one trial runs {seconds:g} s"
    text = (f"session {args.session}: map {status.map_path} ({status.num_elites} elites), "
            f"M-BOA preset {args.preset} (kappa {cfg.kappa:g}, alpha {cfg.alpha}, rho "
            f"{cfg.rho:g}, at most {cfg.max_trials} trials){timing}\n"
            f"  first trial: mmprl-adapt next --session {args.session}")
    _print(args, status.to_dict(), text)


def _next(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    from mmprl_rl.adaptation.session import AdaptationSession

    session = AdaptationSession(args.session)
    if args.no_export:
        suggestion = session.next(export=False)
    else:
        with contextlib.ExitStack() as errors:  # a reused export imports none of it

            def before_export() -> None:
                _import_session_plugins(args, parser, session)
                errors.enter_context(_export_errors_as_one_line(parser))

            suggestion = session.next(formats=args.formats or _EXPORT_FORMATS,
                                      before_export=before_export)
    seconds = session.status().episode_seconds
    run = f"run it for {seconds:g} s" if seconds is not None else "run it for one episode"
    lines = [f"trial {suggestion.trial}: try cell {suggestion.cell} (map "
             f"{_m(suggestion.map_performance)}); M-BOA predicts "
             f"{suggestion.predicted:.3f} +- {_m(suggestion.std)}",
             *_policy_lines(suggestion.policy),
             f"  {run}, measure the distance walked, then: mmprl-adapt tell DISTANCE "
             f"--session {args.session}"]
    _print(args, suggestion.to_dict(), "\n".join(lines))


def _tell(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    from mmprl_rl.adaptation.session import AdaptationSession

    session = AdaptationSession(args.session)
    trial = session.tell(args.distance, force=args.force)
    status = session.status()
    text = (f"trial {trial.trial}: cell {trial.cell} walked {_m(trial.distance)} "
            f"(predicted {trial.predicted:.3f} +- {_m(trial.std)}); best so far "
            f"{_m(status.best.distance)} (trial {status.best.trial})\n")
    if status.done:
        text += _stopped(status, args.session)
    else:
        text += f"  {_rule(status)}\n  next trial: mmprl-adapt next --session {args.session}"
    _print(args, {"trial": trial.to_dict(), "status": status.to_dict()}, text)


def _status(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    from mmprl_rl.adaptation.session import AdaptationSession

    status = AdaptationSession(args.session).status()
    lines = [f"session {args.session}: map {status.map_path} ({status.num_elites} elites), "
             f"trials told: {len(status.trials)}"]
    lines += [f"  trial {t.trial:>2}: cell {t.cell}  {_m(t.distance)}  (predicted "
              f"{t.predicted:.3f} +- {_m(t.std)})" for t in status.trials]
    if status.best is not None:
        lines.append(f"best so far: cell {status.best.cell}, {_m(status.best.distance)} "
                     f"(trial {status.best.trial})")
    lines.append(f"posterior's best: cell {status.posterior_best_cell}, "
                 f"{status.posterior_best_mean:.3f} +- {_m(status.posterior_best_std)}")
    if status.done:
        lines.append(_stopped(status, args.session))
    else:
        lines.append(f"M-BOA goes on: {_rule(status)}")
        if status.pending is not None:
            lines.append(f"pending: trial {status.pending.trial}, cell {status.pending.cell}"
                         f": run it, then mmprl-adapt tell DISTANCE --session "
                         f"{args.session}")
    _print(args, status.to_dict(), "\n".join(lines))


def _undo(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    from mmprl_rl.adaptation.session import AdaptationSession

    removed = AdaptationSession(args.session).undo()
    text = (f"removed trial {removed.trial} (cell {removed.cell}, {_m(removed.distance)}); "
            f"it is pending again: mmprl-adapt tell DISTANCE --session {args.session}")
    _print(args, {"removed": removed.to_dict()}, text)


def _export_best(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    from mmprl_rl.adaptation.session import AdaptationSession

    session = AdaptationSession(args.session)
    _import_session_plugins(args, parser, session)
    with _export_errors_as_one_line(parser):
        files = session.export_best(args.out, formats=args.formats)
    best = session.status().best
    lines = [f"exported cell {best.cell} (trial {best.trial}, {_m(best.distance)}) to "
             f"{args.out}", *_policy_lines(files)]
    _print(args, {"cell": list(best.cell), "trial": best.trial, "distance": best.distance,
                  "files": {k: str(v) for k, v in files.items()}}, "\n".join(lines))


_COMMANDS: dict[str, Callable[[argparse.Namespace, argparse.ArgumentParser], None]] = {
    "start": _start, "next": _next, "tell": _tell, "status": _status, "undo": _undo,
    "export-best": _export_best,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one ``mmprl-adapt`` command; returns 0 (errors exit with one line)."""
    from mmprl_rl.mujoco_gl import prepare_mujoco_gl

    prepare_mujoco_gl()  # headless; a bad value is not fatal (nothing renders); before MuJoCo
    parser = build_parser()
    args = parser.parse_args(argv)
    sub = args.command_parser  # its prog names the command in error lines
    if args.plugin:  # else: no domain registry to import (status, tell, undo stay light)
        from mmprl_rl.cli_flags import import_plugins

        import_plugins(sub, args.plugin)
    from mmprl_rl.adaptation.session import SessionBusyError, SessionError

    try:
        _COMMANDS[args.command](args, sub)
    except SessionError as err:
        sub.exit(1 if isinstance(err, SessionBusyError) else 2, f"{sub.prog}: error: {err}\n")
    except OSError as err:  # a full, read-only or failing disk: every write is atomic
        from mmprl_rl.errors import DISK_ERRNOS

        if err.errno not in DISK_ERRNOS:
            raise
        where = err.filename if err.filename is not None else args.session
        sub.exit(1, f"{sub.prog}: error: {where}: {err.strerror}; the session and its "
                    f"earlier files are as they were (free space, then run it again)\n")
    except KeyboardInterrupt:  # Ctrl-C: the session's file is written whole or not at all
        sub.exit(130, f"{sub.prog}: interrupted; the session file is whole, see what it "
                      f"holds with mmprl-adapt status --session {args.session}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
