"""The names of a saved map's files and its fingerprint, without the archive's imports.

:mod:`mmprl_rl.archive.io` reads and writes maps; this module only names their record
files and hashes them, so that short-lived commands (the adaptation session run once per
trial on a robot laptop, the policy export) can tell which map they work on without
importing the archive package and its tensordict dependency.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

__all__ = ["ARRAYS_FILE", "META_FILE", "POINTER_FILE", "SNAPSHOT_DIR", "MapFileError",
           "map_fingerprint", "map_path", "record_files", "verify_elite_files"]

META_FILE = "meta.json"
"""Metadata, counts, and the size and CRC-32 of every other file of the map."""
ARRAYS_FILE = "elites.npz"
"""The per-elite fields (cells, performances, descriptors, provenance)."""
SNAPSHOT_DIR = "snapshots"
"""The networks, one memory-mapped directory per storage chunk."""
POINTER_FILE = "current.json"
"""Format version 1 only: names the version subdirectory holding the other files."""


class MapFileError(ValueError):
    """A map's file that differs from the size and CRC-32 its ``meta.json`` records (the
    message names the file)."""


def map_path(path: str | os.PathLike) -> Path:
    """A saved map's directory from what a user passes as ``--map``: the map itself, or
    the run directory that holds it as ``map/`` (every tool takes both)."""
    path = Path(path)
    inner = path / "map"
    if inner.is_dir() and not (path / META_FILE).exists() and not (path / POINTER_FILE).exists():
        return inner
    return path


def record_files(path: str | os.PathLike) -> tuple[Path, ...]:
    """The map's record files: ``(pointer?, meta.json, elites.npz)``.

    The pointer comes first and only for a format-1 map. When a save was killed between
    its two renames, the previous complete copy is read
    (:func:`mmprl_rl.checkpoint.readable_dir`).

    Raises:
        FileNotFoundError: No map directory at ``path``.
        ValueError: The directory holds no map's ``meta.json`` (or an unreadable pointer).
    """
    from mmprl_rl.checkpoint import readable_dir

    root = readable_dir(path)
    if root is None or not root.is_dir():
        raise FileNotFoundError(f"no map at {str(path)!r}: the directory does not exist")
    pointer = root / POINTER_FILE
    files: list[Path] = []
    if pointer.is_file():
        try:
            root = root / str(json.loads(pointer.read_bytes())["current"])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{str(pointer)!r} names no map version: {err}") from err
        files.append(pointer)
    if not (root / META_FILE).is_file():
        raise ValueError(f"{str(path)!r} is not an mmprl_rl map: no {META_FILE}")
    return (*files, root / META_FILE, root / ARRAYS_FILE)


def map_fingerprint(path: str | os.PathLike) -> str:
    """``"sha256:<hex>"`` of the map's pointer (format 1) and ``meta.json``.

    ``meta.json`` records the size and CRC-32 of every other file and the save's counts,
    so any save that changes the map changes the fingerprint.

    Raises:
        FileNotFoundError, ValueError: As :func:`record_files`.
    """
    digest = hashlib.sha256()
    for file in record_files(path)[:-1]:
        data = file.read_bytes()
        digest.update(file.name.encode() + b"\0" + len(data).to_bytes(8, "little") + data)
    return f"sha256:{digest.hexdigest()}"


def verify_elite_files(path: str | os.PathLike, slot: int) -> list[Path]:
    """Checks the files that hold one elite against the size and CRC-32 that the map's
    ``meta.json`` records (:func:`mmprl_rl.checkpoint.file_record`).

    These are ``elites.npz`` and every file of the snapshot chunk that holds the elite's
    networks: the files an export of that elite reads. The map's other chunks are not
    read, so checking costs one chunk (about 64 MiB) whatever the map's size.

    Args:
        path: A saved map (as :func:`record_files`).
        slot: The elite's position in the map's slot order (its row in ``elites.npz``).

    Returns:
        The files checked.

    Raises:
        MapFileError: A file is missing, or its size or CRC-32 differs from the record;
            or ``meta.json`` records no chunk for ``slot``.
        FileNotFoundError, ValueError: As :func:`record_files`.
    """
    from mmprl_rl.checkpoint import file_record

    meta_file = record_files(path)[-2]
    root = meta_file.parent
    meta = json.loads(meta_file.read_text(encoding="utf-8"))
    records = meta.get("files") or {}
    start, chunk_dir = 0, None
    for chunk in meta.get("chunks") or []:
        if start <= slot < start + int(chunk["rows"]):
            chunk_dir = str(chunk["dir"]).rstrip("/") + "/"
            break
        start += int(chunk["rows"])
    if chunk_dir is None:
        raise MapFileError(f"{str(meta_file)!r} records no snapshot chunk for elite slot "
                           f"{slot} (a map with {meta.get('num_elites')} elites)")
    names = [ARRAYS_FILE, *sorted(n for n in records if n.startswith(chunk_dir))]
    checked = []
    for name in names:
        file, record = root / name, records.get(name)
        if record is None:
            raise MapFileError(f"{str(meta_file)!r} records no size and CRC-32 for "
                               f"{name!r}: the map cannot be checked")
        try:
            now = file_record(file)
        except FileNotFoundError:
            raise MapFileError(f"map file {str(file)!r} is missing") from None
        if now["bytes"] != record.get("bytes") or now["crc32"] != record.get("crc32"):
            raise MapFileError(f"map file {str(file)!r} fails its size/CRC-32 check "
                               f"(corrupted or modified since the map was saved)")
        checked.append(file)
    return checked
