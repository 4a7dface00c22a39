"""The library's expected errors as one line, for every command line of the project.

A user's mistake (a bad scenario name, a damaged or foreign map, a busy, read-only or full
disk) ends a program with one line that names what is wrong; a bug keeps its traceback.
The map-creation command (:mod:`mmprl_rl.cli`), the adaptation commands
(:mod:`mmprl_rl.adaptation.session_cli`, :mod:`mmprl_rl.adaptation.eval_cli`) and the
recipes share these helpers. They live apart from the commands so that a command imports
them without the map-creation stack (presets, emitters, the QD loop). docs/failures.md
lists what the user sees.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
from collections.abc import Iterator, Sequence
from pathlib import Path

from domains.common import UnknownScenarioError
from mmprl_rl.archive import ArchiveFormatError
from mmprl_rl.checkpoint import CheckpointError, RunDirBusyError
from mmprl_rl.config import ConfigError
from mmprl_rl.emitters.ddpg_policies import BaselineFormatError

__all__ = ["DISK_ERRNOS", "LIBRARY_ERRORS", "check_scenarios", "library_errors_as_one_line",
           "run_errors_as_one_line"]

LIBRARY_ERRORS = (ArchiveFormatError, BaselineFormatError, CheckpointError, ConfigError,
                  UnknownScenarioError)
"""The library's errors about a user's input (a file, a name, a value): one line each."""

DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO,
               errno.EFBIG, errno.ENOTDIR, errno.EEXIST)
"""The ``errno`` values of an ``OSError`` about the disk or the output path (full, over
quota, read-only, not allowed, a file in the way): one line each."""


@contextlib.contextmanager
def library_errors_as_one_line(parser: argparse.ArgumentParser) -> Iterator[None]:
    """:data:`LIBRARY_ERRORS` as ``<prog>: error: <message>``, exit status 2.

    The library's ``FileNotFoundError`` (no map, a listed file missing) carries no
    filename and becomes one line too; one from the operating system does, and keeps
    its traceback like every other unexpected error.
    """
    try:
        yield
    except (*LIBRARY_ERRORS, FileNotFoundError) as err:
        if isinstance(err, FileNotFoundError) and err.filename is not None:
            raise
        parser.exit(2, f"{parser.prog}: error: {err}\n")


@contextlib.contextmanager
def run_errors_as_one_line(out: Path) -> Iterator[None]:
    """The errors of a run writing into ``out`` as ``error: <message>``, exit status 1.

    One line for a configuration or checkpoint refused, a run directory held by another
    run, a damaged map, and an ``OSError`` of :data:`DISK_ERRNOS` (named by its file, or
    by ``out``); unexpected errors keep their traceback.
    """
    try:
        yield
    except (ConfigError, RunDirBusyError, CheckpointError, ArchiveFormatError) as err:
        raise SystemExit(f"error: {err}") from None
    except OSError as err:
        if err.errno not in DISK_ERRNOS:
            raise
        where = err.filename if err.filename is not None else f"writing in {out}"
        raise SystemExit(f"error: {where}: {err.strerror}") from None


def check_scenarios(parser: argparse.ArgumentParser, domain: str, names: Sequence[str]
                    ) -> None:
    """Parses every scenario name of ``domain`` before any work; a bad one ends the program
    with ``--scenario NAME: <why>`` (argparse's error, exit status 2)."""
    from domains.common import load_domain

    registry = load_domain(domain).SCENARIOS
    for name in names:
        try:
            registry.parse(name)
        except ValueError as err:  # UnknownScenarioError and the domain's range checks
            parser.error(f"--scenario {name!r}: {err}")
