"""Versioned, crash-safe on-disk format of a behaviour-performance map (issue 4).

A saved archive is a directory::

    <path>/
      current.json            pointer: {"magic", "format_version", "current": "<version dir>"}
      .lock                   advisory lock file (fcntl.flock) held while saving
      v000007-1a2b3c4d/       one complete, immutable version
        meta.json             format version, grid shape, descriptor space (with its
                              version), domain, network config, snapshot layout, user
                              config, counts, and the size and CRC-32 of every file
        elites.npz            per-elite arrays in slot order: cell, performance,
                              raw_descriptor, agent_id, iteration, map_update, wall_time
        snapshots/00000/ ...  tensordict memory-map directories (TensorDictBase.memmap),
                              one per storage chunk: {"float32": (rows, width)}, one row
                              per elite (the layout in meta.json unflattens it)

Why a pointer file: renaming a directory onto a non-empty directory fails on POSIX, and
tensordict's ``memmap(atomic=True)`` moves the old directory away before moving the new
one in, so a crash between the two renames leaves no directory at the path. Here a save

1. takes an exclusive ``flock`` on ``.lock`` and removes leftovers of interrupted saves
   (``.tmp-*`` directories, versions that ``current.json`` does not name);
2. writes everything into ``.tmp-<random>/``, ``meta.json`` last, then fsyncs every file
   and directory (``durable=True``);
3. renames ``.tmp-<random>`` to a new version directory name (a rename to a name that
   does not exist is atomic), fsyncs ``<path>``;
4. writes ``.current.json.tmp-<random>``, fsyncs it and ``os.replace``-s it onto
   ``current.json`` (atomic on POSIX), fsyncs ``<path>``;
5. removes the previous version.

A crash before step 4 leaves ``current.json`` naming the previous, untouched version; a
crash after it leaves the new, complete one. Loading reads only the version that
``current.json`` names and ignores everything else (the next save cleans it up).

Unchanged chunks of the previous version of the same path are hard-linked instead of
rewritten (versions are immutable: no file of a saved version is ever written again).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import secrets
import shutil
import time
import zlib
from collections.abc import Iterable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDictBase

try:  # POSIX advisory locks; absent on Windows, where saves are not serialised.
    import fcntl
except ImportError:  # pragma: no cover - not reached on Linux
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "ArchiveFormatError",
    "FORMAT_VERSION",
    "MAGIC",
    "POINTER_FILE",
    "SavedArchive",
    "read_archive",
    "write_archive",
    "ELITE_ARRAYS",
]

log = logging.getLogger(__name__)

MAGIC = "mmprl_rl.archive"
"""Identifies an mmprl_rl archive in ``current.json`` and ``meta.json``."""

FORMAT_VERSION = 1
"""Version of the on-disk format written and read by this library."""

POINTER_FILE = "current.json"
META_FILE = "meta.json"
ARRAYS_FILE = "elites.npz"
SNAPSHOT_DIR = "snapshots"
LOCK_FILE = ".lock"
_VERSION_RE = re.compile(r"^v(\d{6,})-[0-9a-f]{8}$")
_TMP_PREFIX = ".tmp-"
_POINTER_TMP_PREFIX = ".current.json.tmp-"

ELITE_ARRAYS: dict[str, np.dtype] = {
    "cell": np.dtype(np.int64),
    "performance": np.dtype(np.float64),
    "raw_descriptor": np.dtype(np.float64),
    "agent_id": np.dtype(np.int64),
    "iteration": np.dtype(np.int64),
    "map_update": np.dtype(np.int64),
    "wall_time": np.dtype(np.float64),
}
"""Per-elite arrays of ``elites.npz`` and their dtypes."""

_REQUIRED_META = {
    "magic": str, "format_version": int, "domain": str, "grid_shape": list,
    "descriptor_space": dict, "network_config": dict, "snapshot_layout": list,
    "config": dict, "qd_offset": (int, float), "num_elites": int, "map_updates": int,
    "chunks": list, "files": dict,
}


class ArchiveFormatError(ValueError):
    """A path holds no readable archive of this format (foreign, truncated, other
    version, other domain, ...). Loading never changes anything on disk."""


@dataclass
class SavedArchive:
    """What :func:`read_archive` found: validated metadata, arrays and chunk directories."""

    root: Path
    version_dir: Path
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]
    chunk_dirs: list[Path]
    chunk_rows: list[int]


# -- helpers ------------------------------------------------------------------------------

def _crc32(path: Path, block: int = 16 * 2**20) -> int:
    crc = 0
    with open(path, "rb") as handle:
        while data := handle.read(block):
            crc = zlib.crc32(data, crc)
    return crc


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # some file systems refuse fsync on directories
        _fsync_file(path)


def _fsync_tree(root: Path) -> None:
    files, dirs = [], []
    for dirpath, _, filenames in os.walk(root):
        files.extend(Path(dirpath) / name for name in filenames)
        dirs.append(Path(dirpath))
    # fsync waits on the device and releases the GIL: overlapping them cuts the latency.
    with ThreadPoolExecutor(max_workers=8) as pool:
        list(pool.map(_fsync_file, files))
        list(pool.map(_fsync_dir, dirs))


def _is_ours(name: str) -> bool:
    return (name in (POINTER_FILE, LOCK_FILE) or name.startswith(_TMP_PREFIX)
            or name.startswith(_POINTER_TMP_PREFIX) or bool(_VERSION_RE.match(name)))


@contextlib.contextmanager
def _locked(root: Path, *, exclusive: bool) -> Iterator[None]:
    if fcntl is None:
        yield
        return
    try:
        # A reader never creates the lock file: loading changes nothing on disk.
        handle = open(root / LOCK_FILE, "a+b" if exclusive else "rb")  # noqa: SIM115
    except OSError:  # no lock file yet, or a read-only location: nobody writes there
        yield
        return
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        yield
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)
        handle.close()


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ArchiveFormatError(f"{what} {str(path)!r} is missing") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ArchiveFormatError(f"cannot read {what} {str(path)!r}: {err}") from err
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ArchiveFormatError(f"{what} {str(path)!r} is not valid JSON (truncated or "
                                 f"not an archive): {err}") from err
    if not isinstance(data, dict):
        raise ArchiveFormatError(f"{what} {str(path)!r} holds {type(data).__name__}, "
                                 f"expected a JSON object")
    return data


def _check_identity(data: Mapping[str, Any], where: str) -> None:
    if data.get("magic") != MAGIC:
        raise ArchiveFormatError(f"{where} is not an mmprl_rl archive (magic "
                                 f"{data.get('magic')!r}, expected {MAGIC!r})")
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise ArchiveFormatError(f"{where} has archive format version {version!r}; this "
                                 f"library reads format version {FORMAT_VERSION} only")


def _read_pointer(root: Path) -> str | None:
    """Name of the current version directory, or None if there is no pointer."""
    pointer = root / POINTER_FILE
    if not pointer.exists():
        return None
    data = _read_json(pointer, "archive pointer")
    _check_identity(data, f"{str(pointer)!r}")
    name = data.get("current")
    if not isinstance(name, str) or not _VERSION_RE.match(name):
        raise ArchiveFormatError(f"{str(pointer)!r} names no valid version directory: "
                                 f"{name!r}")
    return name


def _record(path: Path) -> dict[str, int]:
    return {"bytes": path.stat().st_size, "crc32": _crc32(path)}


def _file_records(root: Path, rel_dir: str) -> dict[str, dict[str, int]]:
    records = {}
    for dirpath, _, filenames in os.walk(root / rel_dir):
        for name in sorted(filenames):
            path = Path(dirpath) / name
            rel = path.relative_to(root).as_posix()
            records[rel] = _record(path)
    return records


def _link_or_copy_tree(src: Path, dst: Path) -> None:
    def link(s: str, d: str) -> None:
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)
    shutil.copytree(src, dst, copy_function=link)


# -- writing ------------------------------------------------------------------------------

def write_archive(path: str | Path, *, meta: Mapping[str, Any],
                  arrays: Mapping[str, np.ndarray],
                  chunks: Iterable[tuple[int, TensorDictBase, int]],
                  reuse_from: tuple[str, Mapping[int, int]] | None = None,
                  durable: bool = True) -> str:
    """Writes one new version of an archive under ``path`` (see the module docstring).

    Args:
        path: The archive directory (created if missing). A non-empty directory that
            is not an archive is refused.
        meta: Metadata (JSON-serialisable); ``magic``, ``format_version``, ``chunks``
            and ``files`` are filled in here.
        arrays: The per-elite arrays of :data:`ELITE_ARRAYS`.
        chunks: ``(chunk id, data, rows)``: the first ``rows`` rows of each chunk.
        reuse_from: ``(version name, {chunk id: rows})`` of chunks known unchanged since
            that version of this path was written or loaded: they are hard-linked from it
            when that version is still the current one.
        durable: fsync files and directories (survives power loss, not only crashes).

    Returns:
        The name of the new version directory.
    """
    root = Path(path)
    if root.exists() and not root.is_dir():
        raise ArchiveFormatError(f"cannot save an archive to {str(root)!r}: it is a file")
    if root.exists():
        foreign = sorted(p.name for p in root.iterdir() if not _is_ours(p.name))
        if foreign and not (root / POINTER_FILE).exists():
            raise ArchiveFormatError(
                f"refusing to save into {str(root)!r}: it is not empty and holds no "
                f"archive (found {foreign[:5]}); choose a new or empty directory")
    root.mkdir(parents=True, exist_ok=True)
    with _locked(root, exclusive=True):
        previous = _read_pointer(root)
        _remove_leftovers(root, keep=previous)
        seq = int(_VERSION_RE.match(previous).group(1)) + 1 if previous else 1
        token = secrets.token_hex(4)
        tmp = root / f"{_TMP_PREFIX}{token}"
        tmp.mkdir()
        try:
            name = f"v{seq:06d}-{token}"
            _write_version(tmp, root, previous, meta=meta, arrays=arrays, chunks=chunks,
                           reuse_from=reuse_from)
            if durable:
                _fsync_tree(tmp)
            os.rename(tmp, root / name)
            if durable:
                _fsync_dir(root)
            pointer_tmp = root / f"{_POINTER_TMP_PREFIX}{token}"
            pointer_tmp.write_text(json.dumps({"magic": MAGIC, "format_version": FORMAT_VERSION,
                                               "current": name, "written_at": time.time()}))
            if durable:
                _fsync_file(pointer_tmp)
            os.replace(pointer_tmp, root / POINTER_FILE)
            if durable:
                _fsync_dir(root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            with contextlib.suppress(OSError):
                (root / f"{_POINTER_TMP_PREFIX}{token}").unlink()
            raise
        _remove_leftovers(root, keep=name)
    return name


def _remove_leftovers(root: Path, *, keep: str | None) -> None:
    for entry in root.iterdir():
        name = entry.name
        stale = (name.startswith(_TMP_PREFIX) or name.startswith(_POINTER_TMP_PREFIX)
                 or (_VERSION_RE.match(name) and name != keep))
        if not stale:
            continue
        log.info("removing %s (left by an interrupted or superseded save)", entry)
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                entry.unlink()


def _write_version(tmp: Path, root: Path, previous: str | None, *, meta: Mapping[str, Any],
                   arrays: Mapping[str, np.ndarray],
                   chunks: Iterable[tuple[int, TensorDictBase, int]],
                   reuse_from: tuple[str, Mapping[int, int]] | None) -> None:
    missing = set(ELITE_ARRAYS) - set(arrays)
    if missing:
        raise ValueError(f"write_archive needs arrays {sorted(missing)}")
    with open(tmp / ARRAYS_FILE, "wb") as handle:
        np.savez(handle, **{k: np.ascontiguousarray(arrays[k], dtype=ELITE_ARRAYS[k])
                            for k in ELITE_ARRAYS})
    files = {ARRAYS_FILE: _record(tmp / ARRAYS_FILE)}
    reusable: dict[int, int] = {}
    old_files: dict[str, Any] = {}
    if reuse_from is not None and previous == reuse_from[0]:
        try:
            old_files = dict(_read_json(root / previous / META_FILE, "archive metadata")
                             ["files"])
            reusable = dict(reuse_from[1])
        except (ArchiveFormatError, KeyError, TypeError, ValueError):
            reusable = {}  # an unreadable previous version: write everything anew
    chunk_list = []
    (tmp / SNAPSHOT_DIR).mkdir()
    for cid, data, rows in chunks:
        rel = f"{SNAPSHOT_DIR}/{cid:05d}"
        if reusable.get(cid) == rows and (root / previous / rel).is_dir():
            _link_or_copy_tree(root / previous / rel, tmp / rel)
            prefix = rel + "/"
            files.update({k: v for k, v in old_files.items() if k.startswith(prefix)})
        else:
            data[:rows].memmap(prefix=str(tmp / rel), copy_existing=True, existsok=False)
            files.update(_file_records(tmp, rel))
        chunk_list.append({"dir": rel, "rows": int(rows)})
    full = dict(meta)
    full.update({"magic": MAGIC, "format_version": FORMAT_VERSION, "chunks": chunk_list,
                 "files": files})
    # meta.json last: a version directory without it is incomplete.
    (tmp / META_FILE).write_text(json.dumps(full, indent=1, sort_keys=True))


# -- reading ------------------------------------------------------------------------------

def read_archive(path: str | Path, *, verify: bool = False) -> SavedArchive:
    """Reads and validates the current version of the archive at ``path``.

    Checks: the pointer and ``meta.json`` (magic, format version, required fields), the
    presence and byte size of every recorded file (catches truncation), the CRC-32 of the
    small files (and of the snapshot files when ``verify``), and the per-elite arrays'
    dtypes and shapes. Reads nothing else and writes nothing.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ArchiveFormatError: anything else is wrong.
    """
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"no archive at {str(root)!r}: the path does not exist")
    if not root.is_dir():
        raise ArchiveFormatError(f"{str(root)!r} is a file, not an archive directory")
    with _locked(root, exclusive=False):
        name = _read_pointer(root)
        if name is None:
            raise ArchiveFormatError(f"{str(root)!r} is not an mmprl_rl archive: no "
                                     f"{POINTER_FILE} (a foreign directory, or no save "
                                     f"ever completed there)")
        version_dir = root / name
        if not version_dir.is_dir():
            raise ArchiveFormatError(f"{POINTER_FILE} of {str(root)!r} names {name!r}, "
                                     f"which is missing")
        meta = _read_json(version_dir / META_FILE, "archive metadata")
        _check_identity(meta, f"{str(version_dir / META_FILE)!r}")
        for key, kind in _REQUIRED_META.items():
            if key not in meta or not isinstance(meta[key], kind):
                raise ArchiveFormatError(f"archive metadata {str(version_dir / META_FILE)!r}"
                                         f" lacks a valid {key!r} entry")
        _check_files(version_dir, meta["files"], verify=verify)
        arrays = _read_arrays(version_dir / ARRAYS_FILE, meta)
        chunk_dirs, chunk_rows = [], []
        for item in meta["chunks"]:
            if not (isinstance(item, dict) and isinstance(item.get("dir"), str)
                    and isinstance(item.get("rows"), int) and item["rows"] > 0):
                raise ArchiveFormatError(f"bad chunk entry in archive metadata: {item!r}")
            chunk_dir = version_dir / item["dir"]
            if not chunk_dir.is_dir():
                raise ArchiveFormatError(f"snapshot chunk {str(chunk_dir)!r} is missing")
            chunk_dirs.append(chunk_dir)
            chunk_rows.append(item["rows"])
        if sum(chunk_rows) != meta["num_elites"]:
            raise ArchiveFormatError(f"snapshot chunks hold {sum(chunk_rows)} elites, "
                                     f"metadata says {meta['num_elites']}")
    return SavedArchive(root=root, version_dir=version_dir, meta=meta, arrays=arrays,
                        chunk_dirs=chunk_dirs, chunk_rows=chunk_rows)


def _check_files(version_dir: Path, files: Mapping[str, Any], *, verify: bool) -> None:
    if ARRAYS_FILE not in files:
        raise ArchiveFormatError(f"archive metadata records no {ARRAYS_FILE}")
    for rel, record in files.items():
        path = version_dir / rel
        if not path.is_file():
            raise ArchiveFormatError(f"archive file {str(path)!r} is missing")
        size = path.stat().st_size
        if size != record.get("bytes"):
            raise ArchiveFormatError(f"archive file {str(path)!r} has {size} bytes, expected "
                                     f"{record.get('bytes')} (truncated or modified)")
        small = not rel.endswith(".memmap")
        if (small or verify) and _crc32(path) != record.get("crc32"):
            raise ArchiveFormatError(f"archive file {str(path)!r} fails its CRC-32 check "
                                     f"(corrupted or modified)")


def _read_arrays(path: Path, meta: Mapping[str, Any]) -> dict[str, np.ndarray]:
    n = meta["num_elites"]
    ndim = len(meta["grid_shape"])
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in ELITE_ARRAYS if key in data.files}
    except Exception as err:  # zipfile / numpy raise many types on damaged files
        raise ArchiveFormatError(f"cannot read {str(path)!r}: {err}") from err
    for key, dtype in ELITE_ARRAYS.items():
        if key not in arrays:
            raise ArchiveFormatError(f"{str(path)!r} lacks the array {key!r}")
        shape = (n, ndim) if key == "raw_descriptor" else (n,)
        if arrays[key].dtype != dtype or arrays[key].shape != shape:
            raise ArchiveFormatError(f"array {key!r} of {str(path)!r} has dtype "
                                     f"{arrays[key].dtype} and shape {arrays[key].shape}, "
                                     f"expected {dtype} and {shape}")
    return arrays
