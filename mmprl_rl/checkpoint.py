"""Crash-safe writes: atomic files, atomic directories, and run directories built on them.

Every crash-safe write of the project goes through the two primitives here:
:func:`atomic_write_file` (write a temporary sibling, fsync, rename over the target) and
:func:`atomic_write_dir` (fill a temporary sibling directory, fsync it, swap it in). On
top of them: checkpoint directories behind an atomically replaced ``latest.json``
pointer, and ``metrics.csv`` rows that a resumed run truncates to its checkpoint.
docs/archive.md describes the protocol and what a crash leaves behind.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import IO, Any

import torch

__all__ = ["append_metrics_row", "atomic_torch_save", "atomic_write_dir", "atomic_write_file",
           "atomic_write_json", "latest_checkpoint", "readable_dir", "truncate_metrics",
           "write_checkpoint_dir"]

_NEW = ".new-"  # .<name>.new-<token>: a directory being written
_OLD = ".old-"  # .<name>.old-<token>: the previous copy, moved aside during the swap


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:
        if not path.is_dir():  # some file systems refuse fsync on directories
            raise
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    paths = []
    for dirpath, _, filenames in os.walk(root):
        paths += [Path(dirpath) / name for name in filenames] + [Path(dirpath)]
    # fsync waits on the device and releases the GIL: overlapping the calls cuts latency.
    with ThreadPoolExecutor(max_workers=8) as pool:
        list(pool.map(_fsync_path, paths))


def atomic_write_file(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> None:
    """Writes a file so that ``path`` holds either its old or its new content, never half.

    ``write(handle)`` writes into a temporary sibling, which is fsynced and renamed over
    ``path`` (``os.replace``, atomic on POSIX); the directory is fsynced after.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_path(path.parent)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` through :func:`atomic_write_file`."""
    atomic_write_file(path, lambda handle: torch.save(obj, handle))


def atomic_write_json(obj: Any, path: str | os.PathLike) -> None:
    """JSON through :func:`atomic_write_file`."""
    data = json.dumps(obj, indent=2, sort_keys=True).encode()
    atomic_write_file(path, lambda handle: handle.write(data))


def _siblings(path: Path, kind: str) -> list[Path]:
    if not path.parent.is_dir():
        return []
    prefix = f".{path.name}{kind}"
    return sorted((p for p in path.parent.iterdir() if p.name.startswith(prefix)),
                  key=lambda p: p.stat().st_mtime_ns)


def atomic_write_dir(path: str | os.PathLike, fill: Callable[[Path], Any]) -> Path:
    """Writes the directory ``path`` so that a crash never leaves a half-written one.

    ``fill(directory)`` writes the files into a new sibling ``.<name>.new-<token>``, which
    is fsynced (files and directories) and renamed to ``path``. If ``path`` exists it is
    first renamed to ``.<name>.old-<token>`` and deleted after the swap. A crash while
    filling leaves ``path`` untouched; a crash between the two renames leaves no
    ``path`` but the complete previous copy aside, which :func:`readable_dir` finds. The
    next call removes the debris. One writer per path at a time.

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for debris in _siblings(path, _NEW):  # temporary directories of killed writes
        shutil.rmtree(debris, ignore_errors=True)
    token = secrets.token_hex(4)
    tmp = path.parent / f".{path.name}{_NEW}{token}"
    old = path.parent / f".{path.name}{_OLD}{token}"
    tmp.mkdir()
    try:
        fill(tmp)
        _fsync_tree(tmp)
        if path.exists():
            os.rename(path, old)
            try:
                os.rename(tmp, path)
            except BaseException:
                os.rename(old, path)
                raise
        else:
            os.rename(tmp, path)
        _fsync_path(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for previous in _siblings(path, _OLD):
        shutil.rmtree(previous, ignore_errors=True)
    return path


def readable_dir(path: str | os.PathLike) -> Path | None:
    """The complete copy of a directory written by :func:`atomic_write_dir`.

    ``path`` itself, or, when a write was killed between its two renames, the previous
    copy it had moved aside; None when there is neither. Changes nothing on disk.
    """
    path = Path(path)
    if path.exists():
        return path
    aside = _siblings(path, _OLD)
    return aside[-1] if aside else None


def append_metrics_row(path: str | os.PathLike, row: Mapping[str, Any],
                       fieldnames: Sequence[str]) -> None:
    """Appends one row to a metrics CSV, writing the header when the file is new."""
    path = Path(path)
    new = not path.exists()
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(fieldnames))
        if new:
            writer.writeheader()
        writer.writerow(row)


def truncate_metrics(path: str | os.PathLike, *, last_round: int,
                     fieldnames: Sequence[str]) -> None:
    """Drops the rows after ``last_round`` (a resumed run logs them again, identically)."""
    path = Path(path)
    if not path.exists():
        return
    with open(path, newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if int(r["round"]) <= last_round]
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(fieldnames))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_file(path, lambda handle: handle.write(text.getvalue().encode()))


def latest_checkpoint(root: str | os.PathLike) -> Path | None:
    """The checkpoint directory ``root/latest.json`` points to, or None."""
    pointer = Path(root) / "latest.json"
    if not pointer.exists():
        return None
    target = Path(root) / json.loads(pointer.read_text())["dir"]
    return readable_dir(target) or target


def write_checkpoint_dir(root: str | os.PathLike, name: str, fill: Callable[[Path], Any],
                         info: Mapping[str, Any]) -> Path:
    """Writes checkpoint ``root/name`` and only then points ``root/latest.json`` to it.

    ``fill(directory)`` writes the checkpoint's files; the directory is written with
    :func:`atomic_write_dir`, then the pointer is replaced atomically with ``info``
    plus ``{"dir": name}``, then the previous checkpoint is deleted. A crash at any
    moment leaves a complete checkpoint in force.
    """
    root = Path(root)
    target = atomic_write_dir(root / name, fill)
    previous = latest_checkpoint(root)
    atomic_write_json({**info, "dir": name}, root / "latest.json")
    if previous is not None and previous != target:
        shutil.rmtree(previous, ignore_errors=True)
    return target
