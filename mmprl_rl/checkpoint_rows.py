"""Run checkpoints that write what changed: append-only row files behind a small manifest.

A run's checkpoint (:meth:`mmprl_rl.qd.QDLoop.checkpoint`) is a small directory
``checkpoints/round_<r>/`` behind the atomically replaced ``checkpoints/latest.json``
(:func:`mmprl_rl.checkpoint.write_checkpoint_dir`)::

    round_<r>/manifest.json   the valid length of every row file below, and their layouts
    round_<r>/elites.npz      the map's per-elite fields, each elite's row and its CRC-32
    round_<r>/state.pt        the loop's counters and the emitter's state, without the
                              replay buffers' transitions (and its size/CRC-32 record)

The bulk lives in row files under ``checkpoints/rows/`` that checkpoints share:

* ``map.rows``: one row per elite snapshot (its stored form,
  :meth:`~mmprl_rl.archive.GridArchive.snapshot_rows`). A checkpoint writes only the
  snapshots written since the previous checkpoint, each into a row that the checkpoint in
  force does not use (one a replaced elite left, else a new one at the end).
* ``<stream>/g<generation>-<segment>.rows``: each replay buffer (a :class:`RingRows` in the
  emitter's state) as an append-only stream of transitions, transition ``w`` in segment
  ``w // segment_rows``. A checkpoint appends the transitions written since the previous
  one; the segments the buffer no longer holds are deleted once the next checkpoint is in
  force.

Nothing the checkpoint in force uses is ever written to, so a run killed at any moment
(while it writes a checkpoint included) resumes from the checkpoint in force, and what was
written after it (rows past the manifest's lengths, or not named by it) is ignored, then
cut off or reused by the next checkpoint. :class:`CheckpointRows` is the one writer and
reader of this format; docs/design.md ("Checkpoints") gives the decision and
docs/checkpoints.md the measurements.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from mmprl_rl.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    verify_file_record,
    write_file_record,
)

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive

__all__ = ["ELITES_FILE", "MANIFEST_FILE", "ROWS_DIR", "STATE_FILE", "CheckpointRows",
           "RingRows", "RingRowsRef", "full_rings", "load_checkpoint_map", "trim_rings"]

ROWS_DIR = "rows"
"""The directory of the row files, beside the checkpoint directories."""
MANIFEST_FILE = "manifest.json"
ELITES_FILE = "elites.npz"
STATE_FILE = "state.pt"
MAGIC = "mmprl_rl.checkpoint_rows"
VERSION = 1
"""Version of the manifest written; only this one is read."""

_MAP_FILE = "map.rows"
_SEGMENT_BYTES = 64 * 2**20  # target size of one stream segment
_BATCH_BYTES = 64 * 2**20    # rows encoded or decoded at a time
_NAME = re.compile(r"[^A-Za-z0-9_.-]")


class RingRows(dict):
    """A ring buffer's columns, which a checkpoint writes as an append-only stream.

    A dict of column name -> tensor whose first dimension is the ring's capacity ``C``
    (what TorchRL's storage ``state_dict`` holds), plus ``written``: the rows written so
    far. Row ``w`` (numbered from 0) sits at position ``w % C``; the ring holds rows
    ``max(0, written - C) .. written - 1``. An emitter's state may hold any number of them
    (one per replay buffer); :class:`CheckpointRows` writes each as a stream and gives it
    back on resume with the held rows in place (the other positions zero).

    A ring that has not wrapped yet may be *trimmed* (:meth:`trimmed`): its columns hold
    only positions ``0 .. written - 1``, and ``capacity`` says the rest. A Ray worker sends
    its buffers so: the positions never written are no bytes to pickle, ship and hold
    (a 1 M-transition buffer with 70 k transitions in it is 7 % of its size).

    Args:
        columns: Column name -> ``(C, *shape)`` tensor (not copied), or ``(R, *shape)``
            with ``min(written, C) <= R <= C`` when ``capacity`` is given. The
            ``_metadata`` of a ``state_dict`` (a TensorDict's batch sizes) is kept.
        written: Rows written so far.
        capacity: The ring's capacity ``C`` (default: the columns' first dimension).

    Raises:
        ValueError: If the columns hold fewer positions than the ring has written, or
            more than its capacity.
    """

    def __init__(self, columns: Mapping[str, torch.Tensor], *, written: int,
                 capacity: int | None = None) -> None:
        super().__init__(columns)
        self.written = int(written)
        rows = int(next(iter(self.values())).shape[0]) if self else 0
        self._capacity = rows if capacity is None else int(capacity)
        if self and not min(self.written, self._capacity) <= rows <= self._capacity:
            raise ValueError(f"a ring of capacity {self._capacity} with {self.written} rows "
                             f"written cannot hold {rows} positions")
        if hasattr(columns, "_metadata"):
            self._metadata = columns._metadata

    @property
    def capacity(self) -> int:
        """The ring's capacity ``C`` (0 without columns)."""
        return self._capacity if self else 0

    def _like(self, columns: Mapping[str, torch.Tensor]) -> RingRows:
        ring = RingRows(columns, written=self.written, capacity=self._capacity)
        if hasattr(self, "_metadata"):
            ring._metadata = self._metadata
        return ring

    def trimmed(self) -> RingRows:
        """The ring with only its written positions (copies of them), or itself where
        every position was written."""
        held = min(self.written, self._capacity)
        if not self or len(next(iter(self.values()))) == held:
            return self
        return self._like({key: value[:held].clone() for key, value in self.items()})

    def full(self) -> RingRows:
        """The ring with all ``C`` positions (zeros where none was written), as TorchRL's
        storage loads it, or itself where it has them."""
        if not self or len(next(iter(self.values()))) == self._capacity:
            return self
        columns = {}
        for key, value in self.items():
            columns[key] = torch.zeros((self._capacity, *value.shape[1:]), dtype=value.dtype)
            columns[key][:len(value)] = value
        return self._like(columns)


def trim_rings(state: Any) -> Any:
    """``state`` with every :class:`RingRows` in it :meth:`~RingRows.trimmed`."""
    return _replace(state, RingRows, lambda ring, _: ring.trimmed())


def full_rings(state: Any) -> Any:
    """``state`` with every :class:`RingRows` in it :meth:`~RingRows.full`."""
    return _replace(state, RingRows, lambda ring, _: ring.full())


@dataclass(frozen=True)
class RingRowsRef:
    """What ``state.pt`` holds in place of a :class:`RingRows`: its stream's name and the
    ring's ``_metadata`` (None without)."""

    stream: str
    metadata: Any = None


class _Codec:
    """Byte rows of named columns: row ``i`` is every column's row ``i``, concatenated."""

    def __init__(self, columns: Sequence[tuple[str, tuple[int, ...], torch.dtype]]) -> None:
        self.columns = [(str(k), tuple(int(s) for s in shape), dtype)
                        for k, shape, dtype in columns]
        self.widths = [int(np.prod(shape, dtype=np.int64)) * torch.empty((), dtype=dtype)
                       .element_size() for _, shape, dtype in self.columns]
        self.row_bytes = sum(self.widths)

    @classmethod
    def of(cls, tensors: Mapping[str, torch.Tensor]) -> _Codec:
        return cls([(k, tuple(v.shape[1:]), v.dtype) for k, v in tensors.items()])

    def to_json(self) -> list[list[Any]]:
        return [[k, list(shape), str(dtype).removeprefix("torch.")]
                for k, shape, dtype in self.columns]

    @classmethod
    def from_json(cls, data: Sequence[Sequence[Any]]) -> _Codec:
        columns = []
        for key, shape, name in data:
            dtype = getattr(torch, str(name), None)
            if not isinstance(dtype, torch.dtype):
                raise CheckpointError(f"unknown dtype {name!r} in a checkpoint manifest")
            columns.append((key, tuple(shape), dtype))
        return cls(columns)

    def batch(self) -> int:
        return max(1, _BATCH_BYTES // max(1, self.row_bytes))

    def encode(self, tensors: Mapping[str, torch.Tensor], index: torch.Tensor) -> np.ndarray:
        """Rows ``index`` of ``tensors`` as a ``(len(index), row_bytes)`` uint8 array."""
        parts = [tensors[k].index_select(0, index).reshape(len(index), -1).contiguous()
                 .view(torch.uint8) for k, _, _ in self.columns]
        return torch.cat(parts, dim=1).numpy()

    def decode(self, rows: np.ndarray) -> dict[str, torch.Tensor]:
        """Inverse of :meth:`encode` (copies)."""
        data, out, start = torch.from_numpy(np.ascontiguousarray(rows)), {}, 0
        for (key, shape, dtype), width in zip(self.columns, self.widths, strict=True):
            part = data[:, start:start + width].contiguous()
            out[key] = part.view(dtype).reshape(len(rows), *shape)
            start += width
        return out


def _pwrite(fd: int, data: np.ndarray, offset: int) -> None:
    view = memoryview(data).cast("B")
    while view:
        done = os.pwrite(fd, view, offset)
        view, offset = view[done:], offset + done


def _write_rows(path: Path, rows: np.ndarray, data: np.ndarray, row_bytes: int) -> None:
    """Writes ``data[i]`` at row ``rows[i]`` of ``path`` (runs of rows in one write)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o666)
    try:
        start = 0
        breaks = np.flatnonzero(np.diff(rows) != 1) + 1
        for stop in [*breaks.tolist(), len(rows)]:
            _pwrite(fd, data[start:stop], int(rows[start]) * row_bytes)
            start = stop
        os.fsync(fd)
    finally:
        os.close(fd)


def _read_rows(path: Path, rows: np.ndarray, row_bytes: int, *, valid: int,
               manifest: Path) -> np.ndarray:
    """Rows ``rows`` of ``path`` (copies), refusing a file shorter than ``valid`` rows."""
    size = path.stat().st_size if path.is_file() else -1
    if size < valid * row_bytes:
        held = "is missing" if size < 0 else f"holds {size} bytes"
        raise CheckpointError(f"{path} {held}, but {manifest} needs {valid * row_bytes} "
                              f"(truncated or replaced): the run cannot be resumed from it")
    if len(rows) == 0:
        return np.zeros((0, row_bytes), np.uint8)
    mapped = np.memmap(path, dtype=np.uint8, mode="r", shape=(valid, row_bytes))
    return np.asarray(mapped[rows])


def _crc(rows: np.ndarray) -> np.ndarray:
    return np.fromiter((zlib.crc32(row) for row in rows), np.int64, len(rows))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class CheckpointRows:
    """Writes and reads a run's checkpoints in this format (module docstring).

    One per run directory and writer. It remembers the checkpoint in force (read from
    ``root/latest.json`` when it is of this format) and which map and replay buffers it
    holds, so that the next :meth:`write` adds only what changed since.

    Args:
        root: The run's ``checkpoints/`` directory.
        in_force: Read the checkpoint in force (False: only to read a given one).
    """

    def __init__(self, root: str | os.PathLike, *, in_force: bool = True) -> None:
        self.root = Path(root)
        self.rows_dir = self.root / ROWS_DIR
        self._manifest: dict[str, Any] | None = None   # the checkpoint in force
        self._map_rows = np.zeros(0, np.int64)          # its slot -> row
        self._map_crc = np.zeros(0, np.int64)
        self._synced: tuple[GridArchive, int] | None = None  # its archive and version
        self._streams_synced = False  # whether the live buffers continue its streams
        self._pending: tuple[Any, ...] | None = None
        latest = (latest_checkpoint(self.root)
                  if in_force and (self.root / "latest.json").exists() else None)
        if latest is not None and (latest / MANIFEST_FILE).is_file():
            self._manifest = self._read_manifest(latest)
            elites = self._read_elites(latest)
            self._map_rows, self._map_crc = elites["row"], elites["row_crc32"]

    # -- writing ----------------------------------------------------------------------
    def write(self, target: Path, *, archive: GridArchive, state: Any) -> None:
        """Writes a checkpoint of ``archive`` and ``state`` into the directory ``target``.

        Appends the new map rows and stream rows (fsynced) and writes ``manifest.json``,
        ``elites.npz`` and ``state.pt`` (``state`` with each :class:`RingRows` replaced by
        a :class:`RingRowsRef`) into ``target``, the temporary directory of an atomic
        write. Call :meth:`settle` when the checkpoint's write has ended, however.
        """
        self._pending = None
        self.rows_dir.mkdir(parents=True, exist_ok=True)
        map_entry, rows, crc = self._write_map(archive)
        streams: dict[str, dict[str, Any]] = {}
        small = _replace(state, RingRows, lambda ring, path: self._write_stream(
            ring, path, streams))
        _fsync_dir(self.rows_dir)
        manifest = {"magic": MAGIC, "version": VERSION, "id": secrets.token_hex(8),
                    "map": map_entry, "streams": streams}
        np.savez(target / ELITES_FILE, **archive.elite_arrays(), row=rows, row_crc32=crc)
        with open(target / STATE_FILE, "wb") as handle:  # a full disk: an OSError, named
            torch.save(small, handle)
        write_file_record(target / STATE_FILE)
        (target / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1, sort_keys=True))
        self._pending = (manifest, rows, crc, archive, archive.version)

    def settle(self) -> None:
        """Call after the write of a checkpoint ended, whether it succeeded or failed.

        If ``latest.json`` names the checkpoint of the last :meth:`write`, it is taken as
        the one in force; either way, what the checkpoint in force does not use is
        deleted (the segments the buffers no longer hold, or all that a failed write
        added: a full disk leaves nothing behind).
        """
        pending, self._pending = self._pending, None
        if pending is not None and self._id_in_force() == pending[0]["id"]:
            self._manifest, self._map_rows, self._map_crc, archive, version = pending
            self._synced, self._streams_synced = (archive, version), True
        self._remove_unused()

    def _id_in_force(self) -> str | None:
        try:
            latest = latest_checkpoint(self.root)
            return None if latest is None else self._read_manifest(latest).get("id")
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def _write_map(self, archive: GridArchive) -> tuple[dict[str, Any], np.ndarray,
                                                         np.ndarray]:
        layout = archive.layout
        codec = _Codec([(g, (layout.widths[g],), layout.dtypes[g]) for g in layout.groups])
        path = self.rows_dir / _MAP_FILE
        old = self._manifest["map"] if self._manifest else None
        if old is not None and old["columns"] != codec.to_json():
            raise CheckpointError(f"{self.root} holds checkpoints of another map layout: "
                                  f"choose another run directory")
        valid = int(old["rows"]) if old else 0
        if path.exists() and path.stat().st_size > valid * codec.row_bytes:
            os.truncate(path, valid * codec.row_bytes)  # rows past the manifest's length
        n = len(archive)
        rows = np.full(n, -1, np.int64)
        crc = np.zeros(n, np.int64)
        if self._synced is not None and self._synced[0] is archive:
            kept = min(n, len(self._map_rows))
            rows[:kept], crc[:kept] = self._map_rows[:kept], self._map_crc[:kept]
            rows[archive.written_since(self._synced[1])] = -1
        todo = np.flatnonzero(rows < 0)
        # new rows: those the checkpoint in force does not use, then new ones at the end
        free = np.setdiff1d(np.arange(valid), self._map_rows, assume_unique=True)
        extra = np.arange(valid, valid + max(0, len(todo) - len(free)))
        rows[todo] = np.concatenate([free, extra])[:len(todo)]
        for start in range(0, len(todo), codec.batch()):
            slots = todo[start:start + codec.batch()]
            data = codec.encode(archive.snapshot_rows(slots), torch.arange(len(slots)))
            crc[slots] = _crc(data)
            _write_rows(path, rows[slots], data, codec.row_bytes)
        file_rows = max(valid, int(rows.max()) + 1 if n else 0)
        entry = {"file": _MAP_FILE, "rows": file_rows, "columns": codec.to_json(),
                 "elites": n, "map_updates": archive.map_updates, "domain": archive.domain,
                 "descriptor_space": archive.descriptor_space.to_dict(),
                 "network_config": archive.network_config.to_dict(),
                 "parts": list(archive.parts), "qd_offset": archive.qd_offset}
        return entry, rows, crc

    def _write_stream(self, ring: RingRows, path: tuple[str, ...],
                      streams: dict[str, dict[str, Any]]) -> RingRowsRef:
        """Appends ``ring``'s new rows to its stream (named by its place in the state);
        records the stream in ``streams``."""
        name = _NAME.sub("_", ".".join(path)) or "stream"
        if name in streams:
            raise ValueError(f"two replay buffers of the state map to the stream {name!r}")
        codec = _Codec.of(ring)
        written, capacity = ring.written, ring.capacity
        held = max(0, written - capacity)
        old = (self._manifest or {}).get("streams", {}).get(name)
        if (self._streams_synced and old is not None and old["capacity"] == capacity
                and old["columns"] == codec.to_json() and old["written"] <= written):
            generation, start, segment = old["generation"], max(held, old["written"]), \
                old["segment_rows"]
            # the CRC-32 of each piece written, but those in segments the ring left
            pieces = [p for p in old["crc32"] if p[0] // segment >= held // segment]
        else:  # a new stream (or one that does not continue the one in force)
            generation = old["generation"] + 1 if old is not None else 0
            start, segment = held, max(1, _SEGMENT_BYTES // max(1, codec.row_bytes))
            pieces = []
            for stale in self._segments(name):
                if stale[0] == generation:  # files of a write never in force
                    stale[2].unlink()
        directory = self.rows_dir / name
        directory.mkdir(exist_ok=True)
        for first in range(start, written, codec.batch()):
            numbers = torch.arange(first, min(written, first + codec.batch()))
            data = codec.encode(ring, numbers % capacity)
            for seg in np.unique(numbers.numpy() // segment):
                inside = (numbers.numpy() // segment) == seg
                local = numbers.numpy()[inside] - seg * segment
                piece = data[inside]
                _write_rows(directory / f"g{generation:04d}-{int(seg):08d}.rows", local,
                            piece, codec.row_bytes)
                first_row = int(numbers[inside][0])
                pieces.append([first_row, first_row + len(piece), zlib.crc32(piece)])
        _fsync_dir(directory)
        streams[name] = {"generation": generation, "written": written, "capacity": capacity,
                         "segment_rows": segment, "columns": codec.to_json(),
                         "crc32": pieces}
        return RingRowsRef(name, getattr(ring, "_metadata", None))

    def _segments(self, name: str) -> Iterator[tuple[int, int, Path]]:
        directory = self.rows_dir / name
        if not directory.is_dir():
            return
        for entry in directory.iterdir():
            match = re.fullmatch(r"g(\d+)-(\d+)\.rows", entry.name)
            if match:
                yield int(match[1]), int(match[2]), entry

    def _remove_unused(self) -> None:
        """Deletes what the checkpoint in force does not use: other streams, other
        generations, segments outside each stream's rows, the map file's rows past its
        length (all of ``rows/`` when no checkpoint of this format is in force)."""
        if self._manifest is None:
            shutil.rmtree(self.rows_dir, ignore_errors=True)
            return
        streams = self._manifest["streams"]
        if not self.rows_dir.is_dir():
            return
        layout = _Codec.from_json(self._manifest["map"]["columns"])
        path = self.rows_dir / self._manifest["map"]["file"]
        valid = int(self._manifest["map"]["rows"]) * layout.row_bytes
        if path.exists() and path.stat().st_size > valid:
            os.truncate(path, valid)
        for entry in self.rows_dir.iterdir():
            if entry.is_dir() and entry.name not in streams:
                shutil.rmtree(entry, ignore_errors=True)
        for name, info in streams.items():
            size = info["segment_rows"]
            lo = max(0, info["written"] - info["capacity"]) // size
            hi = (info["written"] - 1) // size
            for generation, seg, path in list(self._segments(name)):
                if generation != info["generation"] or not lo <= seg <= hi:
                    path.unlink(missing_ok=True)

    # -- reading ----------------------------------------------------------------------
    @staticmethod
    def _read_manifest(checkpoint: Path) -> dict[str, Any]:
        path = checkpoint / MANIFEST_FILE
        try:
            manifest = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise CheckpointError(f"cannot read {path}: {err}") from err
        if not isinstance(manifest, dict) or manifest.get("magic") != MAGIC:
            raise CheckpointError(f"{path} is not a checkpoint manifest of mmprl_rl")
        if manifest.get("version") != VERSION:
            raise CheckpointError(f"{path} has checkpoint format version "
                                  f"{manifest.get('version')!r}; this library reads "
                                  f"version {VERSION}")
        return manifest

    @staticmethod
    def _read_elites(checkpoint: Path) -> dict[str, np.ndarray]:
        path = checkpoint / ELITES_FILE
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {key: data[key] for key in data.files}
        except Exception as err:  # zipfile / numpy raise many types on damaged files
            raise CheckpointError(f"cannot read {path}: {err}") from err
        if "row" not in arrays or "row_crc32" not in arrays:
            raise CheckpointError(f"{path} names no row of its elites")
        return arrays

    def read_state(self, checkpoint: Path) -> Any:
        """The state saved by :meth:`write` in ``checkpoint`` (the checkpoint in force),
        its :class:`RingRowsRef` replaced by the :class:`RingRows` read from the streams.

        Raises:
            CheckpointError: A file fails its record, or a row file is shorter than the
                manifest says (the message names it).
        """
        path = checkpoint / STATE_FILE
        verify_file_record(path, required=True)  # this format always writes the record
        state = torch.load(path, weights_only=False)
        manifest = self._read_manifest(checkpoint)
        restored = _replace(state, RingRowsRef, lambda ref, _: self._read_stream(
            ref, manifest, checkpoint / MANIFEST_FILE))
        self._streams_synced = True  # the caller loads them into its buffers
        return restored

    def _read_stream(self, ref: RingRowsRef, manifest: Mapping[str, Any], where: Path
                     ) -> RingRows:
        name = ref.stream
        info = manifest["streams"].get(name)
        if info is None:
            raise CheckpointError(f"{where} names no stream {name!r}, which its state.pt uses")
        codec = _Codec.from_json(info["columns"])
        written, capacity, size = info["written"], info["capacity"], info["segment_rows"]
        columns = {key: torch.zeros((capacity, *shape), dtype=dtype)
                   for key, shape, dtype in codec.columns}
        held, covered = max(0, written - capacity), 0
        for first, stop, crc in info["crc32"]:  # contiguous pieces, each in one segment
            if stop <= held:
                continue
            seg = first // size
            path = self.rows_dir / name / f"g{info['generation']:04d}-{seg:08d}.rows"
            data = _read_rows(path, np.arange(first, stop) - seg * size, codec.row_bytes,
                              valid=stop - seg * size, manifest=where)
            if zlib.crc32(data) != crc:
                raise CheckpointError(f"{path} fails its CRC-32 check against {where} "
                                      f"(corrupted or modified since it was written)")
            keep = max(first, held)
            index = torch.arange(keep, stop) % capacity
            for key, value in codec.decode(data[keep - first:]).items():
                columns[key].index_copy_(0, index, value)
            covered += stop - keep
        if covered != written - held:
            raise CheckpointError(f"{where}: stream {name!r} records {covered} of its "
                                  f"{written - held} rows")
        ring = RingRows(columns, written=written)
        if ref.metadata is not None:
            ring._metadata = ref.metadata
        return ring

    def restore_map(self, checkpoint: Path, archive: GridArchive) -> None:
        """Fills the empty ``archive`` with the map of ``checkpoint`` (the checkpoint in
        force), checking each elite's row against its CRC-32.

        Raises:
            CheckpointError: A row file shorter than the manifest says, or a row that
                fails its CRC-32 (the message names the file).
        """
        manifest = self._read_manifest(checkpoint)
        entry, where = manifest["map"], checkpoint / MANIFEST_FILE
        codec = _Codec.from_json(entry["columns"])
        elites = self._read_elites(checkpoint)
        rows, crc = elites.pop("row"), elites.pop("row_crc32")
        path = self.rows_dir / entry["file"]

        def batches() -> Iterator[dict[str, torch.Tensor]]:
            for start in range(0, len(rows), codec.batch()):
                data = _read_rows(path, rows[start:start + codec.batch()], codec.row_bytes,
                                  valid=entry["rows"], manifest=where)
                if not np.array_equal(_crc(data), crc[start:start + codec.batch()]):
                    raise CheckpointError(f"{path} fails its CRC-32 check against {where} "
                                          f"(corrupted or modified since it was written)")
                yield codec.decode(data)

        if len(rows) == 0:  # the file may not exist yet; check its length all the same
            _read_rows(path, rows, codec.row_bytes, valid=entry["rows"], manifest=where)
        archive.restore(elites, batches(), map_updates=entry["map_updates"],
                        where=str(checkpoint))
        self._synced = (archive, archive.version)


def load_checkpoint_map(checkpoint: str | os.PathLike) -> GridArchive:
    """The map of a checkpoint directory of this format (in memory), e.g. to report on a
    run still going. Reads and changes nothing but the files it names.

    Raises:
        CheckpointError: ``checkpoint`` is not of this format, or a row file is short or
            fails its CRC-32.
    """
    from domains.common.descriptors import DescriptorSpace
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.networks import NetworkConfig

    checkpoint = Path(checkpoint)
    entry = CheckpointRows._read_manifest(checkpoint)["map"]
    if "descriptor_space" not in entry:
        raise CheckpointError(f"{checkpoint / MANIFEST_FILE} does not describe its map")
    archive = GridArchive(DescriptorSpace.from_dict(entry["descriptor_space"]),
                          network_config=NetworkConfig.from_dict(entry["network_config"]),
                          domain=entry["domain"], qd_offset=float(entry["qd_offset"]),
                          parts=tuple(entry["parts"]))
    CheckpointRows(checkpoint.parent, in_force=False).restore_map(checkpoint, archive)
    return archive


def _holds(node: Any, kind: type) -> bool:
    """Whether ``node`` is or holds (in dicts, lists, tuples) an instance of ``kind``."""
    if isinstance(node, kind):
        return True
    if isinstance(node, dict):
        return any(_holds(v, kind) for v in node.values())
    if isinstance(node, list | tuple):
        return any(_holds(v, kind) for v in node)
    return False


def _replace(node: Any, kind: type, change: Callable[[Any, tuple[str, ...]], Any],
             path: tuple[str, ...] = ()) -> Any:
    """``node`` with every instance of ``kind`` replaced by ``change(instance, path)``;
    only the dicts, lists and tuples on the way to one are rebuilt."""
    if isinstance(node, kind):
        return change(node, path)
    if not _holds(node, kind):
        return node
    if isinstance(node, dict):
        return type(node)((k, _replace(v, kind, change, (*path, str(k))))
                          for k, v in node.items())
    items = [_replace(v, kind, change, (*path, str(i))) for i, v in enumerate(node)]
    return items if isinstance(node, list) else tuple(items)
