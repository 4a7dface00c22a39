"""On-disk format of a behaviour-performance map: the map's files in one directory.

A saved map (format version 2) is a directory::

    <path>/
      meta.json           magic, format version, domain, grid shape, descriptor space,
                          network config, snapshot layout, user config, counts, the
                          chunk list, and the size and CRC-32 of every other file
      elites.npz          the per-elite fields in slot order (the archive's field table)
      snapshots/00000/    one tensordict memory-map directory per storage chunk,
      snapshots/00001/    {dtype: (rows, width)}, one row per elite

:func:`write_map` only writes these files into a directory; the save is made atomic by
:func:`mmprl_rl.checkpoint.atomic_write_dir`. Maps of format version 1 (a
``current.json`` pointer naming a version subdirectory that holds the same three
entries) are still read. docs/archive.md lists the checks made on reading.
"""

from __future__ import annotations

import json
import os
import re
import zlib
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tensordict import TensorDictBase

from mmprl_rl.archive.storage import FieldDesc
from mmprl_rl.checkpoint import file_record
from mmprl_rl.map_files import ARRAYS_FILE, META_FILE, POINTER_FILE, SNAPSHOT_DIR

__all__ = ["FORMAT_VERSION", "MAGIC", "ArchiveFormatError", "SavedMap", "check_replaceable",
           "file_records", "read_map", "write_map"]

MAGIC = "mmprl_rl.archive"
"""Identifies an mmprl_rl map in ``meta.json`` (and in version 1's ``current.json``)."""

FORMAT_VERSION = 2
"""Version of the format written; versions 1 and 2 are read."""

_V1_VERSION_DIR = re.compile(r"^v(\d{6,})-[0-9a-f]{8}$")

_REQUIRED_META = {
    "magic": str, "format_version": int, "domain": str, "grid_shape": list,
    "descriptor_space": dict, "network_config": dict, "snapshot_layout": list,
    "config": dict, "qd_offset": (int, float), "num_elites": int, "map_updates": int,
    "chunks": list, "files": dict,
}


class ArchiveFormatError(ValueError):
    """A path holds no readable map of this format (foreign, truncated, other version,
    other domain, ...). Loading never changes anything on disk."""


@dataclass
class SavedMap:
    """What :func:`read_map` found: validated metadata, field arrays, chunk directories."""

    directory: Path
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]
    chunk_dirs: list[Path]
    chunk_rows: list[int]


def file_records(directory: Path, paths: list[Path]) -> dict[str, dict[str, int]]:
    """``{path relative to directory: {"bytes": size, "crc32": CRC-32}}`` of ``paths``
    (as recorded in ``meta.json``; :func:`mmprl_rl.checkpoint.file_record`). zlib releases
    the GIL on large buffers, so the files are read and checksummed in parallel threads."""
    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
        records = list(pool.map(file_record, paths))
    return {p.relative_to(directory).as_posix(): record
            for p, record in zip(paths, records, strict=True)}


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise ArchiveFormatError(f"{what} {str(path)!r} is missing") from err
    except (OSError, UnicodeDecodeError) as err:
        raise ArchiveFormatError(f"cannot read {what} {str(path)!r}: {err}") from err
    except json.JSONDecodeError as err:
        raise ArchiveFormatError(f"{what} {str(path)!r} is not valid JSON (truncated or "
                                 f"not an archive): {err}") from err
    if not isinstance(data, dict):
        raise ArchiveFormatError(f"{what} {str(path)!r} holds {type(data).__name__}, "
                                 f"expected a JSON object")
    return data


def _check_identity(data: Mapping[str, Any], where: Path, version: int) -> None:
    if data.get("magic") != MAGIC:
        raise ArchiveFormatError(f"{str(where)!r} is not an mmprl_rl archive (magic "
                                 f"{data.get('magic')!r}, expected {MAGIC!r})")
    if data.get("format_version") != version:
        raise ArchiveFormatError(f"{str(where)!r} has archive format version "
                                 f"{data.get('format_version')!r}; this library reads format "
                                 f"versions 1 and {FORMAT_VERSION}")


# -- writing ------------------------------------------------------------------------------

def check_replaceable(path: Path) -> None:
    """Raises :class:`ArchiveFormatError` unless saving a map to ``path`` may replace what
    is there: nothing, an empty directory, or a saved map (of any version)."""
    if not path.exists():
        return
    if not path.is_dir():
        raise ArchiveFormatError(f"cannot save an archive to {str(path)!r}: it is a file")
    names = sorted(p.name for p in path.iterdir())
    for marker in (META_FILE, POINTER_FILE):
        if marker in names:
            try:
                if _read_json(path / marker, "archive metadata").get("magic") == MAGIC:
                    return
            except ArchiveFormatError:
                pass
    if names:
        raise ArchiveFormatError(
            f"refusing to save into {str(path)!r}: it is not empty and holds no readable "
            f"archive (found {names[:5]}); choose a new or empty directory, or remove it")


def write_map(directory: Path, *, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray],
              chunks: Iterable[tuple[int, TensorDictBase, int]]) -> None:
    """Writes a map's files into the existing, empty ``directory`` (``meta.json`` last).

    Args:
        directory: Where to write.
        meta: JSON-serialisable metadata; ``magic``, ``format_version``, ``chunks`` and
            ``files`` are filled in here.
        arrays: The per-elite fields, in slot order.
        chunks: ``(chunk id, data, rows)``: the first ``rows`` rows of each chunk.
    """
    with open(directory / ARRAYS_FILE, "wb") as handle:
        np.savez(handle, **{k: np.ascontiguousarray(v) for k, v in arrays.items()})
    chunk_list = []
    (directory / SNAPSHOT_DIR).mkdir()
    for cid, data, rows in chunks:
        rel = f"{SNAPSHOT_DIR}/{cid:05d}"
        data[:rows].memmap(prefix=str(directory / rel), copy_existing=True, existsok=False)
        chunk_list.append({"dir": rel, "rows": int(rows)})
    paths = sorted(p for p in directory.rglob("*") if p.is_file())
    full = {**meta, "magic": MAGIC, "format_version": FORMAT_VERSION, "chunks": chunk_list,
            "files": file_records(directory, paths)}
    full = json.loads(json.dumps(full))  # as it will read back (str keys, lists)
    full[META_CHECKSUM] = _meta_checksum(full)
    (directory / META_FILE).write_text(json.dumps(full, indent=1, sort_keys=True))


META_CHECKSUM = "meta_crc32"
"""Key of ``meta.json``'s CRC-32 of its own other entries (:func:`_meta_checksum`)."""


def _meta_checksum(meta: Mapping[str, Any]) -> int:
    """CRC-32 of ``meta`` without :data:`META_CHECKSUM`, as compact sorted JSON: the file
    records guard the data files, this guards the metadata itself (the bounds, the
    network sizes, the file records)."""
    body = {k: v for k, v in meta.items() if k != META_CHECKSUM}
    return zlib.crc32(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())


def _check_meta_checksum(meta: Mapping[str, Any], where: Path) -> None:
    # a map saved before the checksum has none; it is read as before
    if META_CHECKSUM in meta and meta[META_CHECKSUM] != _meta_checksum(meta):
        raise ArchiveFormatError(f"archive metadata {str(where)!r} does not match its own "
                                 f"checksum ({META_CHECKSUM}): it changed after the map was "
                                 f"saved; restore the map from a copy")


# -- reading ------------------------------------------------------------------------------

def _map_directory(root: Path) -> tuple[Path, int]:
    """The directory holding ``meta.json`` and the format version it must have."""
    if (root / POINTER_FILE).exists():
        pointer = _read_json(root / POINTER_FILE, "archive pointer")
        _check_identity(pointer, root / POINTER_FILE, 1)
        name = pointer.get("current")
        if not isinstance(name, str) or not _V1_VERSION_DIR.match(name):
            raise ArchiveFormatError(f"{str(root / POINTER_FILE)!r} names no valid version "
                                     f"directory: {name!r}")
        if not (root / name).is_dir():
            raise ArchiveFormatError(f"{POINTER_FILE} of {str(root)!r} names {name!r}, "
                                     f"which is missing")
        return root / name, 1
    if not (root / META_FILE).exists():
        raise ArchiveFormatError(f"{str(root)!r} is not an mmprl_rl archive: no {META_FILE} "
                                 f"(a foreign directory, or no save ever completed there)")
    return root, FORMAT_VERSION


def read_map(path: Path, *, fields: Callable[[int], FieldDesc], verify: bool = True,
             optional: Mapping[str, Any] | None = None) -> SavedMap:
    """Reads and validates the map saved in the directory ``path``.

    Checks: ``meta.json`` (magic, format version, required entries), the presence and
    byte size of every recorded file (catches truncation), the CRC-32 of every file
    recorded at save (with ``verify=False`` only of the small files, not of the snapshot
    files), and the per-elite arrays against the field table ``fields(ndim)`` of the
    saved grid's ``ndim``. Reads nothing else and writes nothing. A field named in
    ``optional`` that the file lacks (a map saved before the field existed) is filled with
    the value given there.

    Raises:
        ArchiveFormatError: anything is wrong.
    """
    if not path.is_dir():
        raise ArchiveFormatError(f"{str(path)!r} is a file, not an archive directory")
    directory, version = _map_directory(path)
    meta = _read_json(directory / META_FILE, "archive metadata")
    _check_identity(meta, directory / META_FILE, version)
    _check_meta_checksum(meta, directory / META_FILE)
    for key, kind in _REQUIRED_META.items():
        if not isinstance(meta.get(key), kind):
            raise ArchiveFormatError(f"archive metadata {str(directory / META_FILE)!r} lacks "
                                     f"a valid {key!r} entry")
    _check_files(directory, meta["files"], verify=verify)
    arrays = _read_arrays(directory / ARRAYS_FILE, meta["num_elites"],
                          fields(len(meta["grid_shape"])), optional or {})
    chunk_dirs, chunk_rows = [], []
    for item in meta["chunks"]:
        if not (isinstance(item, dict) and isinstance(item.get("dir"), str)
                and isinstance(item.get("rows"), int) and item["rows"] > 0):
            raise ArchiveFormatError(f"bad chunk entry in archive metadata: {item!r}")
        chunk_dir = directory / item["dir"]
        if not chunk_dir.is_dir():
            raise ArchiveFormatError(f"snapshot chunk {str(chunk_dir)!r} is missing")
        chunk_dirs.append(chunk_dir)
        chunk_rows.append(item["rows"])
    if sum(chunk_rows) != meta["num_elites"]:
        raise ArchiveFormatError(f"snapshot chunks hold {sum(chunk_rows)} elites, metadata "
                                 f"says {meta['num_elites']}")
    return SavedMap(directory=directory, meta=meta, arrays=arrays, chunk_dirs=chunk_dirs,
                    chunk_rows=chunk_rows)


def _check_files(directory: Path, files: Mapping[str, Any], *, verify: bool) -> None:
    if ARRAYS_FILE not in files:
        raise ArchiveFormatError(f"archive metadata records no {ARRAYS_FILE}")
    to_check = []
    for rel, record in files.items():
        path = directory / rel
        if not path.is_file():
            raise ArchiveFormatError(f"archive file {str(path)!r} is missing")
        size = path.stat().st_size
        if size != record.get("bytes"):
            raise ArchiveFormatError(f"archive file {str(path)!r} has {size} bytes, expected "
                                     f"{record.get('bytes')} (truncated or modified)")
        if verify or not rel.endswith(".memmap"):
            to_check.append(path)
    for rel, record in file_records(directory, to_check).items():
        if record["crc32"] != files[rel].get("crc32"):
            raise ArchiveFormatError(f"archive file {str(directory / rel)!r} fails its CRC-32 "
                                     f"check (corrupted or modified since it was saved)")


def _read_arrays(path: Path, n: int, fields: FieldDesc, optional: Mapping[str, Any]
                 ) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in fields if key in data.files}
    except Exception as err:  # zipfile / numpy raise many types on damaged files
        raise ArchiveFormatError(f"cannot read {str(path)!r}: {err}") from err
    for key, (shape, dtype) in fields.items():
        if key not in arrays and key in optional:
            arrays[key] = np.full((n, *shape), optional[key], dtype=dtype)
        if key not in arrays:
            raise ArchiveFormatError(f"{str(path)!r} lacks the array {key!r}")
        if arrays[key].dtype != dtype or arrays[key].shape != (n, *shape):
            raise ArchiveFormatError(f"array {key!r} of {str(path)!r} has dtype "
                                     f"{arrays[key].dtype} and shape {arrays[key].shape}, "
                                     f"expected {dtype} and {(n, *shape)}")
    return arrays
