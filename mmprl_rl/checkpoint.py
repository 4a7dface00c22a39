"""Crash-safe writes: atomic files, atomic directories, and run directories built on them.

Every crash-safe write of the project goes through the two primitives here:
:func:`atomic_write_file` (write a temporary sibling, fsync, rename over the target) and
:func:`atomic_write_dir` (fill a temporary sibling directory, fsync it, swap it in). On
top of them: checkpoint directories behind an atomically replaced ``latest.json``
pointer, and ``metrics.csv`` rows that a resumed run truncates to its checkpoint.
docs/archive.md describes the protocol and what a crash leaves behind.

A run directory has one writer at a time: :func:`hold_run_dir` takes an exclusive
``flock`` on its ``.lock`` file for the run's life (the operating system releases it when
the process dies, so a killed run never blocks its own resume), and :func:`remove_debris`
clears what killed writes left, once the lock is held. A write that fails on the disk
(full, read-only) raises an :class:`OSError` naming the file and the cause, and leaves no
temporary behind. docs/failures.md describes what the user sees.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import fcntl
import io
import json
import os
import secrets
import shutil
import tempfile
import zlib
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import IO, Any

__all__ = ["CheckpointError", "RunDirBusyError", "append_metrics_row", "append_metrics_rows",
           "atomic_torch_save", "atomic_write_dir", "atomic_write_file", "atomic_write_json",
           "file_record", "hold_run_dir", "latest_checkpoint", "readable_dir", "remove_debris",
           "truncate_metrics", "unknown_entries", "verify_file_record", "write_checkpoint_dir",
           "write_file_record"]

_NEW = ".new-"  # .<name>.new-<token>: a directory being written
_OLD = ".old-"  # .<name>.old-<token>: the previous copy, moved aside during the swap


LOCK_NAME = ".lock"
"""The file in a run directory whose ``flock`` marks the run that writes there."""


_DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO, errno.EFBIG})


def _disk_error(err: BaseException, path: Path) -> OSError | None:
    """The :class:`OSError` behind ``err`` (itself, its cause or context), naming ``path``.

    ``torch.save`` reports a full disk as a ``RuntimeError`` from its zip writer with the
    ``OSError`` (``No space left on device``) only in the exception's context; this
    digs it out so the message names the cause. None when no OSError is behind ``err``.
    """
    if isinstance(err, OSError):
        if err.errno is None or err.filename is not None:
            return None  # not the disk's, or already names its file: raise it as it is
        return OSError(err.errno, os.strerror(err.errno), str(path))
    seen: set[int] = set()
    cause = err.__cause__ or err.__context__
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, OSError) and cause.errno in _DISK_ERRNOS:
            return OSError(cause.errno, os.strerror(cause.errno), str(path))
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return None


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
    ``path`` (``os.replace``, atomic on POSIX); the directory is fsynced after. The file
    gets the mode an ``open(path, "w")`` would give it (0666 less the umask), not the
    temporary's 0600, so that another user (a robot's service) can read it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        disk = _disk_error(err, path)
        if disk is not None:
            raise disk from err
        raise
    _fsync_path(path.parent)


def _read_umask() -> int:
    mask = os.umask(0)  # the only way to read it; set back at once
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once, at import: os.umask is process-wide, not thread-safe


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` through :func:`atomic_write_file`."""
    import torch  # on first use: the JSON and directory helpers load without it

    atomic_write_file(path, lambda handle: torch.save(obj, handle))


def atomic_write_json(obj: Any, path: str | os.PathLike, *, sort_keys: bool = True,
                      indent: int = 2) -> None:
    """JSON through :func:`atomic_write_file` (``sort_keys=False``: in ``obj``'s own key
    order, e.g. scenarios in the order they ran)."""
    data = json.dumps(obj, indent=indent, sort_keys=sort_keys).encode()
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
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        disk = _disk_error(err, path)
        if disk is not None:
            raise disk from err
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
    append_metrics_rows(path, [row], fieldnames)


def append_metrics_rows(path: str | os.PathLike, rows: Sequence[Mapping[str, Any]],
                        fieldnames: Sequence[str]) -> None:
    """Appends ``rows`` to a metrics CSV in one write, writing the header when the file is
    new (a line cut short by a crash is dropped by :func:`truncate_metrics`)."""
    path = Path(path)
    new = not path.exists()
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(fieldnames))
    if new:
        writer.writeheader()
    writer.writerows(rows)
    try:
        with open(path, "a", newline="") as handle:
            handle.write(text.getvalue())
    except OSError as err:
        disk = _disk_error(err, path)
        if disk is not None:
            raise disk from err
        raise


def truncate_metrics(path: str | os.PathLike, *, last_round: int,
                     fieldnames: Sequence[str]) -> list[int]:
    """Drops the rows after ``last_round`` (a resumed run logs them again, identically)
    and any row cut short; returns the rounds of the rows kept."""
    path = Path(path)
    if not path.exists():
        return []
    with open(path, newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if _round_of(r) <= last_round]
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(fieldnames))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_file(path, lambda handle: handle.write(text.getvalue().encode()))
    return [int(_round_of(r)) for r in rows]


def _round_of(row: Mapping[str, Any]) -> float:
    """A row's round; infinite (dropped) for a row cut short by a crash or a full disk."""
    if None in row or any(value is None for value in row.values()):
        return float("inf")
    try:
        return int(row["round"])
    except (KeyError, ValueError):
        return float("inf")


def latest_checkpoint(root: str | os.PathLike) -> Path | None:
    """The checkpoint directory ``root/latest.json`` points to, or None."""
    pointer = Path(root) / "latest.json"
    if not pointer.exists():
        return None
    target = Path(root) / json.loads(pointer.read_text())["dir"]
    return readable_dir(target) or target


def write_checkpoint_dir(root: str | os.PathLike, name: str, fill: Callable[[Path], Any],
                         info: Mapping[str, Any], *, keep: Collection[str] = ()) -> Path:
    """Writes checkpoint ``root/name`` and only then points ``root/latest.json`` to it.

    ``fill(directory)`` writes the checkpoint's files; the directory is written with
    :func:`atomic_write_dir`, then the pointer is replaced atomically with ``info``
    plus ``{"dir": name}``, then every other checkpoint directory in ``root`` is deleted
    (``root`` holds the checkpoints alone, and the directories named in ``keep``: the
    row files the checkpoints share, :mod:`mmprl_rl.checkpoint_rows`). A crash at any
    moment leaves a complete checkpoint in force, and what a crash leaves goes with the
    next checkpoint.
    """
    root = Path(root)
    target = atomic_write_dir(root / name, fill)
    atomic_write_json({**info, "dir": name}, root / "latest.json")
    # every other checkpoint goes: the previous one, and any that a kill left behind
    # (written but never pointed to, or half deleted); hidden temporaries are
    # remove_debris's
    for other in root.iterdir():
        if (other.is_dir() and other.name != target.name and not other.name.startswith(".")
                and other.name not in keep):
            shutil.rmtree(other, ignore_errors=True)
    return target


class CheckpointError(ValueError):
    """A checkpoint file that differs from what was written (size or CRC-32)."""


def file_record(path: str | os.PathLike, *, block: int = 16 * 2**20) -> dict[str, int]:
    """``{"bytes": size, "crc32": CRC-32}`` of the file ``path``, read in blocks.

    The one file-integrity record of the project: a checkpoint's sidecar
    (:func:`write_file_record`), a saved map's ``meta.json`` (``files``) and a baseline's
    policy files. zlib releases the GIL on large blocks, so records of several files can
    be computed in parallel threads.
    """
    crc, size = 0, 0
    with open(path, "rb") as handle:
        while data := handle.read(block):
            crc = zlib.crc32(data, crc)
            size += len(data)
    return {"bytes": size, "crc32": crc}


def write_file_record(path: Path) -> None:
    """Writes ``path``'s :func:`file_record` beside it (``<name>.json``), atomically."""
    atomic_write_json(file_record(path), path.with_name(path.name + ".json"))


def verify_file_record(path: Path, *, required: bool = False) -> None:
    """Checks ``path`` against :func:`write_file_record`'s record.

    Args:
        path: The file.
        required: Refuse a missing record (its writer always writes one); otherwise a
            file without a record (written before records existed) passes.

    Raises:
        CheckpointError: The record is missing (with ``required``) or unreadable, or the
            size or CRC-32 differs (the message names the file).
    """
    record_path = path.with_name(path.name + ".json")
    if not record_path.is_file():
        if required:
            raise CheckpointError(f"checkpoint file {str(path)!r} has lost its size/CRC-32 "
                                  f"record {record_path.name!r} (deleted or moved): it "
                                  f"cannot be checked, so it is not loaded")
        return
    try:
        record = json.loads(record_path.read_text())
        record = {"bytes": int(record["bytes"]), "crc32": int(record["crc32"])}
    except (ValueError, KeyError, TypeError, OSError) as err:
        raise CheckpointError(f"checkpoint record {str(record_path)!r} is unreadable "
                              f"({type(err).__name__}): corrupted since it was saved") from None
    now = file_record(path)
    if now["bytes"] != record["bytes"] or now["crc32"] != record["crc32"]:
        raise CheckpointError(f"checkpoint file {str(path)!r} fails its size/CRC-32 check "
                              f"(corrupted or modified since it was saved)")


class RunDirBusyError(RuntimeError):
    """Another live process holds the run directory (:func:`hold_run_dir`)."""


_HELD: dict[Path, list[int]] = {}  # resolved run directory -> [lock fd, holds]


@contextlib.contextmanager
def hold_run_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Holds the run directory ``path`` for one writer while the ``with`` block runs.

    Creates ``path`` and ``path/.lock`` and takes an exclusive, non-blocking ``flock``
    on the file. The lock belongs to the process: the operating system drops it when the
    process ends, however it ends (``kill -9`` included), so a stale lock never blocks a
    resume. Nested holds in one process are counted (the recipe holds the directory
    from before anything is built, the loop again while it runs).

    Raises:
        RunDirBusyError: If another process holds the directory.
        OSError: If the directory or its lock file cannot be created (read-only, full).
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    key = path.resolve()
    held = _HELD.get(key)
    if held is not None:
        held[1] += 1
    else:
        lock = path / LOCK_NAME
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EACCES):
                raise RunDirBusyError(
                    f"{path} is in use by another run (pid {owner}): wait for it to end, "
                    f"or choose another --out") from None
            raise
        with contextlib.suppress(OSError):  # the pid is for the message only
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        held = _HELD[key] = [fd, 1]
    try:
        yield path
    finally:
        held[1] -= 1
        if held[1] == 0:
            del _HELD[key]
            os.close(held[0])  # closing the descriptor releases the lock


def unknown_entries(directory: str | os.PathLike, known: Collection[str]) -> list[str]:
    """What ``directory`` holds besides ``known`` names: the entries a writer of those
    names did not make and must not overwrite or delete (sorted names). The temporaries
    a killed atomic write of a known name leaves (``.<name>.<random>.tmp``,
    ``.<name>.new-<token>``, ``.<name>.old-<token>``) count as known; a file where the
    directory should be is its own name; a missing directory holds nothing."""
    directory = Path(directory)
    if not directory.is_dir():
        return [directory.name] if directory.exists() else []
    prefixes = tuple(f".{name}." for name in known)
    return sorted(p.name for p in directory.iterdir()
                  if p.name not in known and not p.name.startswith(prefixes))


def remove_debris(root: str | os.PathLike) -> list[Path]:
    """Removes what killed writes left directly in ``root``; returns what was removed.

    The temporary files of :func:`atomic_write_file` (``.<name>.<random>.tmp``) and the
    temporary directories of :func:`atomic_write_dir` (``.<name>.new-<token>``). A
    previous copy moved aside (``.<name>.old-<token>``) is kept while its directory is
    missing, since :func:`readable_dir` reads it then. Call it only while holding the
    run directory (:func:`hold_run_dir`): another writer's temporaries look the same.
    """
    root = Path(root)
    if not root.is_dir():
        return []
    removed = []
    for entry in root.iterdir():
        name = entry.name
        if not name.startswith("."):
            continue
        if name.endswith(".tmp") and entry.is_file():
            entry.unlink(missing_ok=True)
        elif _NEW in name and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)
        elif _OLD in name and entry.is_dir() and (root / name[1:name.index(_OLD)]).exists():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            continue
        removed.append(entry)
    return removed
