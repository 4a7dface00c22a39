"""Storage of a map's elites: per-elite arrays and snapshots, growing with the elites.

The paper's map has 5^6 = 15,625 cells but holds far fewer elites, and a hexapod elite
(actor and critic, Algorithm 1) is about 0.5 M float32 parameters, so the storage grows
with the elites, not the cells, and can live on disk.

Elites live in *slots* 0, 1, 2, ... (the archive maps cells to slots). Their small
per-elite values (performance, descriptor, provenance) are the columns of an
:class:`ArrayStore`, one growable numpy array per field of a field table. Their
snapshots live in a :class:`SnapshotStorage`: the slots are split into *chunks*, each a
:class:`~tensordict.TensorDict` with batch size ``[rows]`` holding, per dtype, one
contiguous row of all the snapshot's scalars per elite (:class:`SnapshotLayout` flattens
and unflattens), in memory or memory-mapped. Growing appends a chunk (no data is
copied); replacing an elite overwrites its slot in place. docs/archive.md gives the
design and its measurements.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import weakref
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["DEFAULT_CHUNK_BYTES", "STORAGE_KINDS", "ArrayStore", "FieldDesc", "LeafSpec",
           "SnapshotLayout", "SnapshotStorage"]

STORAGE_KINDS = ("memory", "memmap")
"""Where a :class:`SnapshotStorage` keeps its chunks."""

DEFAULT_CHUNK_BYTES = 64 * 2**20
"""Target size of one chunk (64 MiB): 1,589 Walker2D elites or 32 hexapod elites."""

_WORKDIR_MARKER = "MMPRL_ARCHIVE_STORAGE"

NestedKey = tuple[str, ...]


@dataclass(frozen=True)
class LeafSpec:
    """One tensor of a snapshot: nested key, per-elite shape, dtype."""

    key: NestedKey
    shape: tuple[int, ...]
    dtype: torch.dtype

    @property
    def numel(self) -> int:
        return math.prod(self.shape)

    @property
    def nbytes(self) -> int:
        return self.numel * torch.empty((), dtype=self.dtype).element_size()


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _dtype_from_name(name: str) -> torch.dtype:
    dtype = getattr(torch, str(name), None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"unknown torch dtype {name!r}")
    return dtype


class SnapshotLayout:
    """The structure of one elite snapshot and its flat storage form.

    An elite of the paper's map is the actor AND the critic (Algorithm 1 stores and later
    re-selects both). The snapshot is ``TensorDict({"actor": TensorDict.from_module(actor),
    "critic": TensorDict.from_module(critic)})``, so ``snapshot["actor"].to_module(actor)``
    loads it straight back.

    In storage, one elite is one contiguous row per dtype: the leaves of that dtype
    flattened and concatenated in layout order (a *group*, named by the dtype, e.g.
    ``"float32"``). One row per elite means one file per chunk and per dtype (a
    TensorDict of leaves would make ~40 files a chunk, and fsync-ing them dominated the
    save time), and reading one elite from a memory map touches one contiguous range.

    Args:
        leaves: The tensors in a fixed order (the order of ``keys(True, True)``).
    """

    def __init__(self, leaves: Sequence[LeafSpec]) -> None:
        if not leaves:
            raise ValueError("a snapshot layout needs at least one tensor")
        keys = [leaf.key for leaf in leaves]
        if len(set(keys)) != len(keys):
            raise ValueError(f"duplicate keys in snapshot layout: {keys}")
        self.leaves: tuple[LeafSpec, ...] = tuple(leaves)
        groups: dict[str, list[int]] = {}
        for i, leaf in enumerate(self.leaves):
            groups.setdefault(_dtype_name(leaf.dtype), []).append(i)
        self.groups: dict[str, tuple[int, ...]] = {g: tuple(ix) for g, ix in groups.items()}
        """Group name (dtype) -> indices of its leaves, in layout order."""
        self.widths: dict[str, int] = {g: sum(self.leaves[i].numel for i in ix)
                                       for g, ix in self.groups.items()}
        """Group name -> scalars per elite."""
        self.dtypes: dict[str, torch.dtype] = {g: self.leaves[ix[0]].dtype
                                               for g, ix in self.groups.items()}
        """Group name -> dtype."""

    @classmethod
    def from_template(cls, template: TensorDictBase) -> SnapshotLayout:
        """Layout of an unbatched TensorDict (batch size ``[]``)."""
        if template.batch_dims != 0:
            raise ValueError(f"template must be unbatched, got batch size {template.batch_size}")
        leaves = []
        for key in template.keys(include_nested=True, leaves_only=True):
            key = (key,) if isinstance(key, str) else tuple(key)
            value = template.get(key)
            leaves.append(LeafSpec(key, tuple(value.shape), value.dtype))
        return cls(leaves)

    @property
    def nbytes(self) -> int:
        """Bytes of one elite's snapshot."""
        return sum(leaf.nbytes for leaf in self.leaves)

    @property
    def numel(self) -> int:
        """Number of scalars (parameters and buffers) in one snapshot."""
        return sum(leaf.numel for leaf in self.leaves)

    def to_list(self) -> list[dict[str, Any]]:
        """JSON form, stored in an archive's ``meta.json``."""
        return [{"key": list(leaf.key), "shape": list(leaf.shape),
                 "dtype": _dtype_name(leaf.dtype)} for leaf in self.leaves]

    @classmethod
    def from_list(cls, data: Sequence[dict[str, Any]]) -> SnapshotLayout:
        """Inverse of :meth:`to_list`."""
        return cls([LeafSpec(tuple(str(k) for k in item["key"]),
                             tuple(int(s) for s in item["shape"]),
                             _dtype_from_name(item["dtype"])) for item in data])

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SnapshotLayout) and self.leaves == other.leaves

    def __hash__(self) -> int:
        return hash(self.leaves)

    def __repr__(self) -> str:
        return f"SnapshotLayout({len(self.leaves)} tensors, {self.numel} scalars)"

    def leaves_of(self, snapshots: TensorDictBase, *, batch_size: int | None
                  ) -> list[torch.Tensor]:
        """The tensors of ``snapshots`` in layout order, after checking that the structure,
        shapes and dtypes match the layout exactly.

        Args:
            snapshots: A TensorDict of snapshots.
            batch_size: The expected leading batch size, or None for one unbatched
                snapshot.

        Raises:
            TypeError: ``snapshots`` is not a TensorDict.
            ValueError: any mismatch (the message names the entry).
        """
        if not isinstance(snapshots, TensorDictBase):
            raise TypeError(f"snapshots must be a TensorDict, got {type(snapshots).__name__}")
        expected_batch = () if batch_size is None else (batch_size,)
        if tuple(snapshots.batch_size) != expected_batch:
            raise ValueError(f"snapshots must have batch size {list(expected_batch)}, got "
                             f"{list(snapshots.batch_size)}")
        found = {((k,) if isinstance(k, str) else tuple(k)): v
                 for k, v in snapshots.items(include_nested=True, leaves_only=True)}
        if len(found) != len(self.leaves) or any(leaf.key not in found for leaf in self.leaves):
            want = {leaf.key for leaf in self.leaves}
            raise ValueError(f"snapshot keys do not match the archive's networks: missing "
                             f"{sorted(want - set(found))}, unexpected "
                             f"{sorted(set(found) - want)}")
        out = []
        for leaf in self.leaves:
            value = found[leaf.key]
            if tuple(value.shape) != expected_batch + leaf.shape:
                raise ValueError(f"snapshot entry {leaf.key} has shape {list(value.shape)}, "
                                 f"expected {list(expected_batch + leaf.shape)}")
            if value.dtype != leaf.dtype:
                raise ValueError(f"snapshot entry {leaf.key} has dtype {value.dtype}, "
                                 f"expected {leaf.dtype}")
            out.append(value)
        return out

    def check(self, snapshots: TensorDictBase, *, batch_size: int | None) -> None:
        """Raises unless ``snapshots`` matches the layout exactly (see :meth:`leaves_of`)."""
        self.leaves_of(snapshots, batch_size=batch_size)

    def check_flat(self, data: TensorDictBase, rows: int) -> None:
        """Raises ``ValueError`` unless ``data`` is a stored chunk of ``rows`` elites."""
        keys = set(data.keys())
        if keys != set(self.groups):
            raise ValueError(f"chunk holds groups {sorted(keys)}, expected {sorted(self.groups)}")
        for group, width in self.widths.items():
            value = data.get(group)
            if tuple(value.shape) != (rows, width) or value.dtype != self.dtypes[group]:
                raise ValueError(f"chunk group {group!r} has shape {list(value.shape)} and "
                                 f"dtype {value.dtype}, expected {[rows, width]} and "
                                 f"{self.dtypes[group]}")

    def flatten(self, leaves: Sequence[torch.Tensor], rows: np.ndarray | None
                ) -> dict[str, torch.Tensor]:
        """Rows of a batch of snapshots as ``{group: (len(rows), width)}`` (copies).

        Args:
            leaves: The batch's tensors in layout order (:meth:`leaves_of`), each
                ``(b, *shape)``, or unbatched ``shape`` for one snapshot (then ``rows``
                must be None and the result has one row).
            rows: Which rows to take (None: all, in order).
        """
        out = {}
        index = None if rows is None else torch.from_numpy(np.asarray(rows, np.int64))
        with torch.no_grad():
            for group, ix in self.groups.items():
                parts = []
                for i in ix:
                    value = leaves[i].detach()
                    if value.dim() == len(self.leaves[i].shape):  # one unbatched snapshot
                        value = value.unsqueeze(0)
                    if index is not None:
                        value = value.index_select(0, index)
                    parts.append(value.reshape(value.shape[0], -1))
                out[group] = torch.cat(parts, dim=1) if len(parts) > 1 else parts[0].clone()
        return out

    def unflatten(self, flat: dict[str, torch.Tensor], rows: int | None) -> TensorDict:
        """Inverse of :meth:`flatten`: contiguous leaves; ``rows=None`` for one snapshot
        (then each group tensor is 1-D)."""
        tensors: list[torch.Tensor | None] = [None] * len(self.leaves)
        for group, ix in self.groups.items():
            sizes = [self.leaves[i].numel for i in ix]
            parts = torch.split(flat[group], sizes, dim=-1)
            for i, part in zip(ix, parts, strict=True):
                shape = self.leaves[i].shape if rows is None else (rows, *self.leaves[i].shape)
                tensors[i] = part.reshape(shape).clone(memory_format=torch.contiguous_format)
        batch = [] if rows is None else [rows]
        return TensorDict({leaf.key: t for leaf, t in zip(self.leaves, tensors, strict=True)},
                          batch_size=batch)

    def empty_flat(self, rows: int) -> TensorDict:
        """Uninitialised in-memory chunk ``{group: (rows, width)}``."""
        return TensorDict({g: torch.empty((rows, w), dtype=self.dtypes[g])
                           for g, w in self.widths.items()}, batch_size=[rows])

    def empty_flat_memmap(self, rows: int, prefix: Path) -> TensorDict:
        """A memory-mapped chunk (sparse files, nothing written) at ``prefix``."""
        single = TensorDict({g: torch.empty(w, dtype=self.dtypes[g])
                             for g, w in self.widths.items()}, batch_size=[])
        return single.expand(rows).memmap_like(prefix=str(prefix), existsok=False)


def _plain(tensor: torch.Tensor) -> torch.Tensor:
    """The same memory as a plain tensor (skips MemoryMappedTensor's indexing overhead)."""
    return tensor.as_subclass(torch.Tensor) if type(tensor) is not torch.Tensor else tensor


class _Chunk:
    """One chunk: its TensorDict ``{group: (rows, width)}`` and plain views of it."""

    def __init__(self, data: TensorDictBase, layout: SnapshotLayout, *, source: str) -> None:
        self.data = data
        self.rows = int(data.batch_size[0])
        self.flat = {g: _plain(data.get(g)) for g in layout.groups}
        # "memory", "memmap" (a file of this storage) or "cow" (a saved file mapped
        # copy-on-write: writes stay in this process, the file never changes).
        self.source = source


class SnapshotStorage:
    """Slot-major, chunked storage of elite snapshots.

    Args:
        layout: Structure of one snapshot.
        kind: ``"memory"`` (chunks in RAM) or ``"memmap"`` (chunks memory-mapped from
            files under ``directory``).
        directory: For ``"memmap"``: an empty or missing directory that will hold the
            chunk files. None makes a temporary directory that is removed with the
            storage. Must be None for ``"memory"``.
        chunk_size: Elites per new chunk. None: about 64 MiB a chunk.
    """

    def __init__(self, layout: SnapshotLayout, *, kind: str = "memory",
                 directory: str | Path | None = None, chunk_size: int | None = None) -> None:
        if kind not in STORAGE_KINDS:
            raise ValueError(f"storage must be one of {STORAGE_KINDS}, got {kind!r}")
        if kind == "memory" and directory is not None:
            raise ValueError("a directory is only used with storage='memmap', got "
                             f"storage='memory' and path={str(directory)!r}")
        if chunk_size is None:
            chunk_size = max(1, DEFAULT_CHUNK_BYTES // max(1, layout.nbytes))
        if int(chunk_size) < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.layout = layout
        self.kind = kind
        self.chunk_size = int(chunk_size)
        self._chunks: list[_Chunk] = []
        self._starts: list[int] = []
        self._capacity = 0
        self._directory: Path | None = None
        self._owns_directory = False
        self._finalizer: weakref.finalize | None = None
        if kind == "memmap":
            self._directory = self._claim_directory(directory)

    # -- directory handling -------------------------------------------------------------

    def _claim_directory(self, directory: str | Path | None) -> Path:
        if directory is None:
            path = Path(tempfile.mkdtemp(prefix="mmprl-archive-"))
            self._owns_directory = True
            self._finalizer = weakref.finalize(self, shutil.rmtree, str(path), True)
        else:
            path = Path(directory)
            if path.exists():
                if not path.is_dir():
                    raise ValueError(f"memmap storage path {str(path)!r} exists and is not a "
                                     f"directory")
                if any(path.iterdir()):
                    raise ValueError(f"memmap storage path {str(path)!r} is not empty: pass "
                                     f"an empty or new directory (saved archives are opened "
                                     f"with GridArchive.load)")
            path.mkdir(parents=True, exist_ok=True)
        (path / _WORKDIR_MARKER).write_text("working storage of an mmprl_rl GridArchive; "
                                            "not a saved archive (see GridArchive.save)\n")
        return path

    @property
    def directory(self) -> Path | None:
        """Directory of the chunk files (``"memmap"``), else None."""
        return self._directory

    def close(self) -> None:
        """Drops the chunks; removes the directory if the storage made it."""
        self._chunks.clear()
        self._starts.clear()
        self._capacity = 0
        if self._finalizer is not None:
            self._finalizer()

    # -- growth -------------------------------------------------------------------------

    @property
    def capacity(self) -> int:
        """Number of slots allocated."""
        return self._capacity

    @property
    def num_chunks(self) -> int:
        return len(self._chunks)

    def _new_chunk(self, rows: int) -> _Chunk:
        if self.kind == "memory":
            return _Chunk(self.layout.empty_flat(rows), self.layout, source="memory")
        assert self._directory is not None
        prefix = self._directory / f"chunk_{len(self._chunks):06d}"
        return _Chunk(self.layout.empty_flat_memmap(rows, prefix), self.layout,
                      source="memmap")

    def append_chunk(self, data: TensorDictBase, *, source: str) -> None:
        """Appends existing data (a loaded chunk) as the next chunk."""
        chunk = _Chunk(data, self.layout, source=source)
        self._starts.append(self._capacity)
        self._chunks.append(chunk)
        self._capacity += chunk.rows

    def reserve(self, slots: int) -> None:
        """Makes room for at least ``slots`` slots (appends chunks of ``chunk_size``)."""
        while self._capacity < slots:
            chunk = self._new_chunk(self.chunk_size)
            self._starts.append(self._capacity)
            self._chunks.append(chunk)
            self._capacity += chunk.rows

    # -- access -------------------------------------------------------------------------

    def _locate(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        slots = np.asarray(slots, dtype=np.int64)
        if slots.size and (slots.min() < 0 or slots.max() >= self._capacity):
            raise IndexError(f"slots out of range [0, {self._capacity}): {slots}")
        chunk_ids = np.searchsorted(np.asarray(self._starts, dtype=np.int64), slots,
                                    side="right") - 1
        offsets = slots - np.asarray(self._starts, dtype=np.int64)[chunk_ids]
        return chunk_ids, offsets

    def write(self, slots: np.ndarray, flat: dict[str, torch.Tensor]) -> None:
        """Copies row ``i`` of ``flat`` (:meth:`SnapshotLayout.flatten`) into ``slots[i]``,
        in place (the slots must be reserved)."""
        slots = np.asarray(slots, dtype=np.int64)
        if slots.size == 0:
            return
        for group, width in self.layout.widths.items():
            if tuple(flat[group].shape) != (slots.size, width):
                raise ValueError(f"flat group {group!r} has shape {list(flat[group].shape)}, "
                                 f"expected {[slots.size, width]}")
        chunk_ids, offsets = self._locate(slots)
        for cid in np.unique(chunk_ids):
            sel = np.flatnonzero(chunk_ids == cid)
            dst_idx = torch.from_numpy(offsets[sel])
            src_idx = torch.from_numpy(sel)
            chunk = self._chunks[int(cid)]
            for group, dst in chunk.flat.items():
                src = flat[group] if sel.size == slots.size else flat[group][src_idx]
                dst.index_copy_(0, dst_idx, src)

    def read(self, slots: np.ndarray) -> TensorDict:
        """Copies of the snapshots in ``slots`` as an in-memory TensorDict ``[m]``."""
        slots = np.asarray(slots, dtype=np.int64).reshape(-1)
        return self.layout.unflatten(self.read_flat(slots), slots.size)

    def read_flat(self, slots: np.ndarray) -> dict[str, torch.Tensor]:
        """Copies of the rows of ``slots`` in their stored form ``{group: (m, width)}``."""
        slots = np.asarray(slots, dtype=np.int64).reshape(-1)
        chunk_ids, offsets = self._locate(slots)
        out = {g: torch.empty((slots.size, w), dtype=self.layout.dtypes[g])
               for g, w in self.layout.widths.items()}
        for cid in np.unique(chunk_ids):
            sel = np.flatnonzero(chunk_ids == cid)
            src_idx = torch.from_numpy(offsets[sel])
            dst_idx = torch.from_numpy(sel)
            chunk = self._chunks[int(cid)]
            for group, src in chunk.flat.items():
                out[group].index_copy_(0, dst_idx, src.index_select(0, src_idx))
        return out

    def read_one(self, slot: int) -> TensorDict:
        """Copy of one snapshot (batch size ``[]``)."""
        chunk_ids, offsets = self._locate(np.asarray([slot]))
        chunk = self._chunks[int(chunk_ids[0])]
        row = int(offsets[0])
        return self.layout.unflatten({g: t[row] for g, t in chunk.flat.items()}, None)

    def used_chunks(self, used: int) -> Iterator[tuple[int, TensorDictBase, int]]:
        """Yields ``(chunk id, chunk data, rows in use)`` for the first ``used`` slots."""
        for cid, (start, chunk) in enumerate(zip(self._starts, self._chunks, strict=True)):
            rows = min(chunk.rows, used - start)
            if rows <= 0:
                break
            yield cid, chunk.data, rows

    def memory_bytes(self) -> int:
        """Bytes of snapshot data held in process memory (chunks of kind ``"memory"``)."""
        return sum(chunk.rows * self.layout.nbytes for chunk in self._chunks
                   if chunk.source == "memory")


FieldDesc = dict[str, tuple[tuple[int, ...], np.dtype]]
"""A field table: name -> (per-elite shape, dtype), in storage order."""


class ArrayStore:
    """Per-elite arrays, one per field of a field table (pyribs' ``ArrayStore`` idea).

    Slot ``i`` of every field belongs to the elite in slot ``i``; :attr:`n` slots are in
    use. The arrays grow by doubling (they are tiny next to the snapshots).

    Args:
        fields: The field table.
        capacity: Slots allocated at first.
    """

    def __init__(self, fields: FieldDesc, capacity: int = 64) -> None:
        self.fields: FieldDesc = {name: (tuple(shape), np.dtype(dtype))
                                  for name, (shape, dtype) in fields.items()}
        self.n = 0
        self._arrays = self._alloc(capacity)

    def _alloc(self, capacity: int) -> dict[str, np.ndarray]:
        return {name: np.empty((capacity, *shape), dtype)
                for name, (shape, dtype) in self.fields.items()}

    def __getitem__(self, name: str) -> np.ndarray:
        """The whole (allocated) array of a field; rows ``[:n]`` are in use."""
        return self._arrays[name]

    def reserve(self, n: int) -> None:
        """Makes room for ``n`` slots; rows in use are kept."""
        capacity = next(iter(self._arrays.values())).shape[0]
        if n <= capacity:
            return
        old, self._arrays = self._arrays, self._alloc(max(n, 2 * capacity))
        for name, array in old.items():
            self._arrays[name][: self.n] = array[: self.n]

    def write(self, slots: np.ndarray, values: dict[str, np.ndarray]) -> None:
        """``values[name][i]`` into slot ``slots[i]`` for every field (slots reserved)."""
        for name in self.fields:
            self._arrays[name][slots] = values[name]

    def view(self) -> dict[str, np.ndarray]:
        """Views of the rows in use, in field-table order."""
        return {name: array[: self.n] for name, array in self._arrays.items()}
