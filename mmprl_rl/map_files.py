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

__all__ = ["ARRAYS_FILE", "META_FILE", "POINTER_FILE", "SNAPSHOT_DIR", "map_fingerprint",
           "map_path", "record_files"]

META_FILE = "meta.json"
"""Metadata, counts, and the size and CRC-32 of every other file of the map."""
ARRAYS_FILE = "elites.npz"
"""The per-elite fields (cells, performances, descriptors, provenance)."""
SNAPSHOT_DIR = "snapshots"
"""The networks, one memory-mapped directory per storage chunk."""
POINTER_FILE = "current.json"
"""Format version 1 only: names the version subdirectory holding the other files."""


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
