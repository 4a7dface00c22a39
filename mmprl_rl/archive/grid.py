"""The behaviour-performance map: an N-dimensional grid archive of actor-critic elites.

Paper Sec. II-B-1 (MAP-Elites' map: at most one policy and its performance per
coordinate) and Algorithm 1 (MMPRL): after each DDPG iteration the new actor mu' and
critic Q' enter the cell of their behaviour descriptor x' if the cell is empty or if
their performance p' is *strictly* higher than the stored one; from time to time an
agent restarts from ``random_selection_from_map``: an elite (actor AND critic) drawn
uniformly at random. docs/archive.md gives the conventions and the on-disk format.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from importlib import metadata
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import tensordict
import torch
from tensordict import TensorDict, TensorDictBase

from domains.common.descriptors import DescriptorSpace
from mmprl_rl.archive import io as archive_io
from mmprl_rl.archive.io import ArchiveFormatError
from mmprl_rl.archive.stats import ArchiveStats, compute_stats
from mmprl_rl.archive.storage import (
    STORAGE_KINDS,
    ArrayStore,
    FieldDesc,
    SnapshotLayout,
    SnapshotStorage,
)
from mmprl_rl.checkpoint import atomic_write_dir, readable_dir
from mmprl_rl.networks import NetworkConfig, snapshot_template

SNAPSHOT_PARTS = ("actor", "critic")
"""What an elite of the paper's map holds (Algorithm 1 stores and re-selects both)."""

_KNOWN_PARTS = (SNAPSHOT_PARTS, ("actor",))  # the paper's map, and one without critics

__all__ = ["OPTIONAL_FIELDS", "PROVENANCE_FIELDS", "SNAPSHOT_PARTS", "AddResult", "AddStatus",
           "Elite", "EmptyArchiveError", "GridArchive", "Sample", "SingleAddResult", "elite_fields"]

Cell = int | Sequence[int] | np.ndarray


class AddStatus(IntEnum):
    """Outcome of offering one candidate to the map (pyribs' ``AddStatus`` values)."""

    NOT_ADDED = 0
    IMPROVE_EXISTING = 1
    NEW = 2


class EmptyArchiveError(LookupError):
    """The operation needs at least one elite and the archive has none."""


@dataclass(frozen=True)
class AddResult:
    """Per-candidate outcome of :meth:`GridArchive.add` (arrays of length ``batch``).

    Attributes:
        status: :class:`AddStatus` values (int32), as if the candidates had been offered
            one after another in batch order (see :meth:`GridArchive.add`).
        value: float64. ``NEW``: ``performance - qd_offset``; ``IMPROVE_EXISTING``:
            ``performance - previous performance of the cell``; ``NOT_ADDED``:
            ``performance - performance of the cell's elite`` (<= 0). With
            ``qd_offset = 0`` these are pyribs' values; in every case the values of the
            added candidates sum to the change of ``qd_score``.
        cell: Flat cell index of each candidate (int64).
        kept: True for the candidate that is the cell's elite after the whole batch.
    """

    status: np.ndarray
    value: np.ndarray
    cell: np.ndarray
    kept: np.ndarray


class SingleAddResult(NamedTuple):
    """Outcome of :meth:`GridArchive.add_single`."""

    status: AddStatus
    value: float
    cell: tuple[int, ...]


class Sample(NamedTuple):
    """Elites drawn by :meth:`GridArchive.sample`.

    Attributes:
        snapshots: TensorDict with batch size ``[n]``: ``snapshots[i]["actor"]`` and
            ``snapshots[i]["critic"]`` load with ``.to_module(module, inplace=True)``.
        cells: Grid coordinates, int64 array ``(n, ndim)``.
        performance: float64 array ``(n,)``.
    """

    snapshots: TensorDict
    cells: np.ndarray
    performance: np.ndarray


@dataclass(frozen=True)
class Elite:
    """One elite of the map with its provenance.

    Attributes:
        cell: Grid coordinates.
        index: Flat (row-major) cell index.
        performance: Its performance (the paper's p').
        raw_descriptor: Raw continuous behaviour descriptor (float64, before
            quantisation).
        agent_id, iteration, map_update, wall_time: Its provenance
            (:data:`PROVENANCE_FIELDS`).
        remeasured_episodes: Fresh episodes whose median replaced the performance it
            entered with (:meth:`GridArchive.remeasure`); 0: the performance as offered.
        snapshot: ``{"actor": ..., "critic": ...}`` (None when not requested).
    """

    cell: tuple[int, ...]
    index: int
    performance: float
    raw_descriptor: np.ndarray
    agent_id: int
    iteration: int
    map_update: int
    wall_time: float
    remeasured_episodes: int = 0
    snapshot: TensorDict | None = None


PROVENANCE_FIELDS: FieldDesc = {
    "agent_id": ((), np.dtype(np.int64)),
    "iteration": ((), np.dtype(np.int64)),
    "map_update": ((), np.dtype(np.int64)),
    "wall_time": ((), np.dtype(np.float64)),
}
"""Provenance of each elite: the agent that produced it (-1: not given), that agent's
Algorithm 1 iteration (-1: not given), the archive's map-update count when it was
offered (1-based) and ``time.time()`` then (or the values given to :meth:`GridArchive.add`)."""


def elite_fields(ndim: int) -> FieldDesc:
    """The archive's field table: flat cell index, performance, raw descriptor (``ndim``
    values, before quantisation), :data:`PROVENANCE_FIELDS`, then
    ``remeasured_episodes`` (:meth:`GridArchive.remeasure`)."""
    return {"cell": ((), np.dtype(np.int64)), "performance": ((), np.dtype(np.float64)),
            "raw_descriptor": ((ndim,), np.dtype(np.float64)), **PROVENANCE_FIELDS,
            "remeasured_episodes": ((), np.dtype(np.int64))}


OPTIONAL_FIELDS: dict[str, Any] = {"remeasured_episodes": 0}
"""Fields a map saved before they existed lacks, with the value its elites then take."""


def _package_version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "unknown"


def _batch_field(value: Any, batch: int, name: str, dtype: np.dtype) -> np.ndarray:
    array = np.asarray(value)
    if array.ndim == 0:
        array = np.full(batch, array)
    if array.shape != (batch,):
        raise ValueError(f"{name} must be a scalar or have shape ({batch},), got shape "
                         f"{array.shape}")
    if np.issubdtype(dtype, np.integer) and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"{name} must hold integers, got dtype {array.dtype}")
    return array.astype(dtype)


class GridArchive:
    """Behaviour-performance map whose elites are actor AND critic snapshots.

    The grid is the descriptor space's (``descriptor_space.grid_shape``; 5^6 = 15,625
    cells for both robots of the paper, any shape works). A cell holds at most one elite:
    its snapshot ``{"actor": TensorDict.from_module(actor), "critic":
    TensorDict.from_module(critic)}`` for the networks of ``network_config``, its
    performance, raw descriptor and provenance. Elites are stored in insertion order in a
    chunked storage that grows with the number of elites (in memory, or memory-mapped
    files for maps larger than RAM), next to an in-memory cell->slot index.

    Args:
        descriptor_space: Bounds and bins of the descriptor; defines the grid.
        network_config: Architecture of the actor and critic of every elite.
        domain: Name of the domain (``"walker2d"``, ``"hexapod"``); checked on load.
        storage: ``"memory"`` or ``"memmap"``.
        path: For ``"memmap"``: an empty or new directory for the working chunk files
            (None: a temporary directory removed with the archive). This is working
            storage, not a saved archive: use :meth:`save` for a durable copy.
        config: JSON-serialisable user configuration saved with the archive (e.g. the
            resolved recipe config).
        qd_offset: Offset subtracted from each performance in ``qd_score`` (pyribs'
            ``qd_score_offset`` convention) and from ``NEW`` add values.
        chunk_size: Elites per storage chunk (None: about 64 MiB a chunk).

    Not thread-safe: serialise calls (e.g. one process owns the map, as in the
    distributed map creation).
    """

    def __init__(self, descriptor_space: DescriptorSpace, *, network_config: NetworkConfig,
                 domain: str, storage: str = "memory", path: str | Path | None = None,
                 config: Mapping[str, Any] | None = None, qd_offset: float = 0.0,
                 chunk_size: int | None = None,
                 parts: Sequence[str] = SNAPSHOT_PARTS) -> None:
        if not isinstance(descriptor_space, DescriptorSpace):
            raise TypeError(f"descriptor_space must be a DescriptorSpace, got "
                            f"{type(descriptor_space).__name__}")
        if not isinstance(network_config, NetworkConfig):
            raise TypeError(f"network_config must be a NetworkConfig, got "
                            f"{type(network_config).__name__}")
        if not isinstance(domain, str) or not domain:
            raise ValueError(f"domain must be a non-empty string, got {domain!r}")
        config = dict(config or {})
        try:
            json.dumps(config)
        except (TypeError, ValueError) as err:
            raise ValueError(f"config must be JSON-serialisable (it is saved in "
                             f"meta.json): {err}") from err
        if not np.isfinite(qd_offset):
            raise ValueError(f"qd_offset must be finite, got {qd_offset}")
        self._space = descriptor_space
        self._network_config = network_config
        self._domain = domain
        self._config = config
        self._qd_offset = float(qd_offset)
        self._grid_shape = tuple(descriptor_space.grid_shape)
        self._num_cells = int(np.prod(self._grid_shape))
        parts = tuple(parts)
        if parts not in _KNOWN_PARTS:
            raise ValueError(f"parts must be ('actor', 'critic') or ('actor',) (a map "
                             f"without critics), got {parts}")
        self._parts = parts
        self._layout = SnapshotLayout.from_template(snapshot_template(network_config,
                                                                      parts=parts))
        self._cell_slot = np.full(self._num_cells, -1, dtype=np.int64)
        self._fields = ArrayStore(elite_fields(descriptor_space.ndim))
        self._map_updates = 0
        self._version = 0
        self._written_at = np.zeros(0, dtype=np.int64)  # per slot: version of its snapshot
        self._stats: ArchiveStats | None = None
        if storage not in STORAGE_KINDS:
            raise ValueError(f"storage must be one of {STORAGE_KINDS}, got {storage!r}")
        self._storage = SnapshotStorage(self._layout, kind=storage, directory=path,
                                        chunk_size=chunk_size)

    # -- properties -----------------------------------------------------------------------

    @property
    def descriptor_space(self) -> DescriptorSpace:
        return self._space

    @property
    def grid_shape(self) -> tuple[int, ...]:
        return self._grid_shape

    @property
    def num_cells(self) -> int:
        return self._num_cells

    @property
    def network_config(self) -> NetworkConfig:
        return self._network_config

    @property
    def layout(self) -> SnapshotLayout:
        """Structure of one snapshot."""
        return self._layout

    @property
    def parts(self) -> tuple[str, ...]:
        """What each elite holds: ``("actor", "critic")``, or ``("actor",)`` for a map
        made by :meth:`actors_only`."""
        return self._parts

    @property
    def domain(self) -> str:
        return self._domain

    @property
    def config(self) -> dict[str, Any]:
        """A copy of the user configuration."""
        return json.loads(json.dumps(self._config))

    @property
    def storage(self) -> str:
        """``"memory"`` or ``"memmap"``."""
        return self._storage.kind

    @property
    def qd_offset(self) -> float:
        return self._qd_offset

    @property
    def map_updates(self) -> int:
        """Candidates offered so far (the paper's "map updates")."""
        return self._map_updates

    @property
    def version(self) -> int:
        """Counts the changes of the map (an add, a remeasure, :meth:`close`)."""
        return self._version

    def written_since(self, version: int) -> np.ndarray:
        """The slots whose snapshot was written after :attr:`version` was ``version``
        (a new elite, or a better one in its cell), sorted: what a copy of the map taken
        at that version lacks. A loaded map's elites count as written at version 0."""
        return np.flatnonzero(self._written_at[: len(self)] > int(version))

    def snapshot_rows(self, slots: np.ndarray | Sequence[int]) -> dict[str, torch.Tensor]:
        """The stored form of the snapshots in ``slots``: one row per slot and dtype group
        (:class:`~mmprl_rl.archive.storage.SnapshotLayout`), ``{group: (m, width)}``
        copies, for writers of other formats (:mod:`mmprl_rl.checkpoint_rows`)."""
        slots = np.asarray(slots, dtype=np.int64).reshape(-1)
        if slots.size and (slots.min() < 0 or slots.max() >= len(self)):
            raise IndexError(f"slots out of range [0, {len(self)}): {slots}")
        return self._storage.read_flat(slots)

    def elite_arrays(self) -> dict[str, np.ndarray]:
        """Copies of the per-elite fields in slot order, as a saved map's ``elites.npz``
        holds them (:func:`elite_fields`; ``cell`` is the flat cell index)."""
        return {name: array.copy() for name, array in self._fields.view().items()}

    def restore(self, arrays: Mapping[str, np.ndarray], rows: Iterable[Mapping[str, torch.Tensor]],
                *, map_updates: int, where: str) -> None:
        """Fills this empty archive with elites saved elsewhere (a run's checkpoint).

        Args:
            arrays: The per-elite fields in slot order (:meth:`elite_arrays`).
            rows: Their snapshots' stored rows (:meth:`snapshot_rows`) in slot order, in
                batches of any size.
            map_updates: The map-update counter to take.
            where: Names the source in error messages.

        Raises:
            ArchiveFormatError: Malformed fields or rows (the archive stays empty).
            ValueError: The archive is not empty.
        """
        if len(self):
            raise ValueError("restore needs an empty archive")
        fields = self._fields.fields
        n = int(np.asarray(arrays["cell"]).shape[0])
        for name, (shape, dtype) in fields.items():
            value = arrays.get(name)
            if value is None or value.dtype != dtype or value.shape != (n, *shape):
                raise ArchiveFormatError(f"{where}: field {name!r} is missing or has the "
                                         f"wrong dtype or shape")
        self._check_arrays(arrays, n, where)
        self._storage.reserve(n)
        start = 0
        for batch in rows:
            m = int(next(iter(batch.values())).shape[0])
            if start + m > n:
                raise ArchiveFormatError(f"{where}: more snapshot rows than elites ({n})")
            self._storage.write(np.arange(start, start + m), dict(batch))
            start += m
        if start != n:
            raise ArchiveFormatError(f"{where}: {start} snapshot rows for {n} elites")
        self._fields.reserve(n)
        self._fields.n = n
        self._fields.write(np.arange(n), dict(arrays))
        self._cell_slot[arrays["cell"]] = np.arange(n, dtype=np.int64)
        self._written_at = np.zeros(n, dtype=np.int64)
        self._map_updates = int(map_updates)
        self._stats = None

    def _check_arrays(self, arrays: Mapping[str, np.ndarray], n: int, where: str) -> None:
        cells = arrays["cell"]
        if n and (cells.min() < 0 or cells.max() >= self._num_cells):
            raise ArchiveFormatError(f"archive {where!r} has cell indices outside the grid")
        if np.unique(cells).size != n:
            raise ArchiveFormatError(f"archive {where!r} has two elites in one cell")
        if not np.all(np.isfinite(arrays["performance"])):
            raise ArchiveFormatError(f"archive {where!r} has non-finite performances")

    @property
    def empty(self) -> bool:
        return self._fields.n == 0

    def __len__(self) -> int:
        return self._fields.n

    def __repr__(self) -> str:
        return (f"GridArchive(domain={self._domain!r}, grid={self._grid_shape}, "
                f"elites={len(self)}, storage={self.storage!r})")

    # -- cells ----------------------------------------------------------------------------

    def cell_of(self, descriptor: np.ndarray | Sequence[float]) -> tuple[int, ...]:
        """Grid coordinates of one raw descriptor (:meth:`DescriptorSpace.index`)."""
        index = self._space.index(np.asarray(descriptor, dtype=np.float64).reshape(-1))
        return tuple(int(i) for i in index)

    def _flat(self, cell: Cell) -> int:
        array = np.asarray(cell)
        if not np.issubdtype(array.dtype, np.integer):
            raise ValueError(f"a cell is a flat int index or {len(self._grid_shape)} grid "
                             f"coordinates, got {cell!r}")
        if array.ndim == 0:
            flat = int(array)
            if not 0 <= flat < self._num_cells:
                raise ValueError(f"flat cell index {flat} outside [0, {self._num_cells})")
            return flat
        if array.shape != (len(self._grid_shape),):
            raise ValueError(f"cell {cell!r} must have {len(self._grid_shape)} coordinates "
                             f"for grid {self._grid_shape}")
        if np.any(array < 0) or np.any(array >= np.asarray(self._grid_shape)):
            raise ValueError(f"cell {tuple(array.tolist())} outside grid {self._grid_shape}")
        return int(np.ravel_multi_index(tuple(array), self._grid_shape))

    def _coords(self, flat: np.ndarray) -> np.ndarray:
        return np.stack(np.unravel_index(np.asarray(flat, np.int64), self._grid_shape),
                        axis=-1).astype(np.int64)

    def __contains__(self, cell: Cell) -> bool:
        """Whether ``cell`` (grid coordinates or flat index) holds an elite.

        Raises:
            ValueError: ``cell`` is not a cell of this grid.
        """
        return bool(self._cell_slot[self._flat(cell)] >= 0)

    def _slot(self, cell: Cell) -> int:
        flat = self._flat(cell)
        slot = int(self._cell_slot[flat])
        if slot < 0:
            raise KeyError(f"cell {tuple(self._coords(flat).tolist())} is empty")
        return slot

    # -- adding ---------------------------------------------------------------------------

    def add(self, snapshots: TensorDictBase, performance: np.ndarray | Sequence[float],
            descriptor: np.ndarray | Sequence[Sequence[float]], *,
            agent_id: int | np.ndarray = -1, iteration: int | np.ndarray = -1,
            map_update: int | np.ndarray | None = None,
            wall_time: float | np.ndarray | None = None) -> AddResult:
        """Offers a batch of candidates to the map (Algorithm 1's map update).

        A candidate enters its cell when the cell is empty or when its performance is
        strictly higher than the elite's. The batch behaves exactly like calling
        :meth:`add_single` on the candidates one after another in batch order: statuses
        and values are relative to the map as left by the earlier candidates of the
        batch, so among several candidates for one cell the highest performance ends in
        the cell and, among equal highest ones, the earliest (a later equal one is not
        strictly better). Only that final elite's snapshot is written. New cells get
        slots in the order of their first candidate (so :meth:`sample` draws the same
        elites after a batched or a sequential fill). pyribs instead computes every
        status against the map before the batch (two candidates to one empty cell both
        get ``NEW``); the final map is the same.

        Args:
            snapshots: TensorDict with batch size ``[b]`` and the archive's snapshot
                structure (``{"actor": ..., "critic": ...}``), exactly as
                ``TensorDict.from_module`` gives them (parameters may require grad: the
                data are copied, detached).
            performance: ``(b,)`` finite performances.
            descriptor: ``(b, ndim)`` finite raw descriptors.
            agent_id: Producing agent per candidate, a scalar or ``(b,)`` (default -1);
                the provenance fields are :data:`PROVENANCE_FIELDS`.
            iteration: The producer's iteration per candidate (default -1).
            map_update: Map-update count per candidate (default: this archive's
                counter, 1-based, in batch order).
            wall_time: ``time.time()`` stamp per candidate (default: now).

        Returns:
            The per-candidate :class:`AddResult`.

        Raises:
            ValueError / TypeError: a malformed argument, e.g. a snapshot with a NaN or
                infinite parameter (nothing is changed then).
        """
        return self._add(snapshots, performance, descriptor, agent_id=agent_id,
                         iteration=iteration, map_update=map_update, wall_time=wall_time)

    def _add(self, snapshots: TensorDictBase | None, performance: Any, descriptor: Any, *,
             agent_id: Any, iteration: Any, map_update: Any, wall_time: Any,
             leaves: list[torch.Tensor] | None = None,
             unbatched: bool = False) -> AddResult:
        perf = np.asarray(performance, dtype=np.float64)
        if perf.ndim != 1:
            raise ValueError(f"performance must have shape (batch,), got {perf.shape}")
        b = perf.shape[0]
        if not np.all(np.isfinite(perf)):
            raise ValueError(f"performance must be finite, got {perf[~np.isfinite(perf)]}")
        desc = np.asarray(descriptor, dtype=np.float64)
        if desc.shape != (b, self._space.ndim):
            raise ValueError(f"descriptor must have shape ({b}, {self._space.ndim}), got "
                             f"{desc.shape}")
        leaves = self._layout.leaves_of(snapshots, batch_size=b) if leaves is None else leaves
        _check_finite_networks(leaves, b, unbatched=unbatched)
        given = {"agent_id": agent_id, "iteration": iteration,
                 "map_update": (self._map_updates + 1 + np.arange(b, dtype=np.int64)
                                if map_update is None else map_update),
                 "wall_time": time.time() if wall_time is None else wall_time}
        values = {name: _batch_field(given[name], b, name, dtype)
                  for name, (_, dtype) in PROVENANCE_FIELDS.items()}
        coords = self._space.index(desc)  # validates finiteness and shape
        if b == 0:
            empty = np.zeros(0, np.int64)
            return AddResult(status=np.zeros(0, np.int32), value=np.zeros(0), cell=empty,
                             kept=np.zeros(0, bool))
        cells = np.ravel_multi_index(tuple(coords.T), self._grid_shape).astype(np.int64)
        values.update(cell=cells, performance=perf, raw_descriptor=desc,
                      remeasured_episodes=np.zeros(b, np.int64))

        status, value, kept = self._sequential_outcome(cells, perf)
        winners = np.flatnonzero(kept)
        slots = self._cell_slot[cells[winners]]
        is_new = slots < 0
        if np.any(is_new):
            # Slots for new cells in the order of their first (status NEW) candidate.
            first_new = np.flatnonzero(status == AddStatus.NEW)
            order = {int(c): k for k, c in enumerate(cells[first_new])}
            rank = np.array([order[int(c)] for c in cells[winners[is_new]]], dtype=np.int64)
            slots = slots.copy()
            slots[is_new] = self._fields.n + rank
        n_new = int(is_new.sum())
        # Allocate first: if that fails the archive is unchanged.
        self._storage.reserve(self._fields.n + n_new)
        self._fields.reserve(self._fields.n + n_new)
        if winners.size:
            self._storage.write(slots, self._layout.flatten(leaves,
                                                            None if unbatched else winners))
        self._fields.write(slots, {name: value[winners] for name, value in values.items()})
        self._cell_slot[cells[winners]] = slots
        self._fields.n += n_new
        self._map_updates += b
        self._version += 1
        if self._written_at.size < self._fields.n:
            self._written_at = np.resize(self._written_at, max(self._fields.n,
                                                               2 * self._written_at.size))
        self._written_at[slots] = self._version
        self._stats = None
        return AddResult(status=status, value=value, cell=cells, kept=kept)

    def _sequential_outcome(self, cells: np.ndarray, perf: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Statuses/values/kept as if the candidates were offered one by one in order."""
        b = cells.shape[0]
        prev_best = self._cell_best(cells)  # before each candidate; -inf: empty then
        order = np.lexsort((np.arange(b), cells))
        sorted_cells = cells[order]
        starts = np.flatnonzero(np.r_[True, sorted_cells[1:] != sorted_cells[:-1]])
        ends = np.r_[starts[1:], b]
        kept = np.zeros(b, dtype=bool)
        for start, end in zip(starts, ends, strict=True):
            members = order[start:end]  # batch order within the cell
            if end - start == 1:
                i = members[0]
                kept[i] = perf[i] > prev_best[i]
                continue
            running = prev_best[members[0]]
            winner = -1
            for i in members:
                prev_best[i] = running
                if perf[i] > running:
                    running = perf[i]
                    winner = i
            if winner >= 0:
                kept[winner] = True
        added = perf > prev_best
        status = np.where(added, np.where(np.isneginf(prev_best), AddStatus.NEW,
                                          AddStatus.IMPROVE_EXISTING), AddStatus.NOT_ADDED)
        value = np.where(np.isneginf(prev_best), perf - self._qd_offset, perf - prev_best)
        return status.astype(np.int32), value, kept

    def _cell_best(self, cells: np.ndarray) -> np.ndarray:
        """The elite's performance in each flat cell, -inf where the cell is empty."""
        slots = self._cell_slot[cells]
        return np.where(slots >= 0, self._fields["performance"][np.maximum(slots, 0)],
                        -np.inf)

    def remeasure(self, cells: np.ndarray | Sequence[Sequence[int]],
                  performance: np.ndarray | Sequence[float], *, episodes: int) -> None:
        """Replaces the stored performance of elites by a fresh measure of them.

        A cell keeps the best episode it was offered, so the elites at the top of a map
        are mostly lucky single episodes. Code that re-runs an elite (e.g.
        :func:`~mmprl_rl.sim.reevaluation.remeasure_top`) stores the median of the fresh
        episodes here; later candidates must beat that. The elite, its cell, raw
        descriptor and provenance stay; its ``remeasured_episodes`` becomes ``episodes``.

        Args:
            cells: ``(m, ndim)`` grid coordinates of occupied cells, each at most once.
            performance: ``(m,)`` finite performances, the fresh measure of each.
            episodes: How many fresh episodes each measure is the median of (>= 1).

        Raises:
            ValueError: A malformed argument, an empty or repeated cell (nothing is
                changed then).
        """
        coords = np.asarray(cells, dtype=np.int64)
        perf = np.asarray(performance, dtype=np.float64)
        if coords.ndim != 2 or coords.shape[1] != len(self._grid_shape):
            raise ValueError(f"cells must have shape (m, {len(self._grid_shape)}), got "
                             f"{coords.shape}")
        if perf.shape != (coords.shape[0],) or not np.all(np.isfinite(perf)):
            raise ValueError(f"performance must be {coords.shape[0]} finite values, got "
                             f"{perf!r}")
        if isinstance(episodes, bool) or not isinstance(episodes, int | np.integer) \
                or episodes < 1:
            raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
        if coords.size and (np.any(coords < 0) or np.any(coords >= self._grid_shape)):
            raise ValueError(f"cells outside the grid {self._grid_shape}: {coords.tolist()}")
        flat = np.ravel_multi_index(tuple(coords.T), self._grid_shape).astype(np.int64)
        slots = self._cell_slot[flat]
        if np.any(slots < 0):
            raise ValueError(f"cannot remeasure empty cells {coords[slots < 0].tolist()}")
        if np.unique(flat).size != flat.size:
            raise ValueError(f"cells must be distinct, got {coords.tolist()}")
        self._fields["performance"][slots] = perf
        self._fields["remeasured_episodes"][slots] = int(episodes)
        self._version += 1
        self._stats = None

    def add_single(self, snapshot: TensorDictBase, performance: float,
                   descriptor: np.ndarray | Sequence[float], *, agent_id: int = -1,
                   iteration: int = -1, map_update: int | None = None,
                   wall_time: float | None = None) -> SingleAddResult:
        """Offers one candidate (an unbatched snapshot); see :meth:`add`."""
        leaves = self._layout.leaves_of(snapshot, batch_size=None)
        desc = np.asarray(descriptor, dtype=np.float64)
        if desc.shape != (self._space.ndim,):
            raise ValueError(f"descriptor must have shape ({self._space.ndim},), got "
                             f"{desc.shape}")
        result = self._add(None, np.asarray([performance], np.float64), desc[None],
                           agent_id=agent_id, iteration=iteration,
                           map_update=None if map_update is None else [map_update],
                           wall_time=wall_time, leaves=leaves, unbatched=True)
        return SingleAddResult(AddStatus(int(result.status[0])), float(result.value[0]),
                               tuple(int(c) for c in self._coords(result.cell[0])))

    # -- reading --------------------------------------------------------------------------

    def sample(self, n: int, *, generator: torch.Generator) -> Sample:
        """``n`` elites drawn uniformly at random with replacement (Algorithm 1's
        ``random_selection_from_map``).

        Args:
            n: Number of draws (>= 1).
            generator: Source of randomness (``torch.Generator``; seeded by the caller).

        Raises:
            EmptyArchiveError: the archive has no elite.
        """
        if not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        if not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got "
                            f"{type(generator).__name__}")
        if self.empty:
            raise EmptyArchiveError("cannot sample from an empty archive: add elites first")
        slots = torch.randint(0, len(self), (int(n),), generator=generator,
                              device=generator.device).cpu().numpy()
        return Sample(snapshots=self._storage.read(slots),
                      cells=self._coords(self._fields["cell"][slots]),
                      performance=self._fields["performance"][slots].copy())

    def _elite(self, slot: int, *, with_snapshot: bool) -> Elite:
        fields = self._fields
        return Elite(cell=tuple(int(c) for c in self._coords(fields["cell"][slot])),
                     index=int(fields["cell"][slot]),
                     performance=float(fields["performance"][slot]),
                     raw_descriptor=fields["raw_descriptor"][slot].copy(),
                     **{name: fields[name][slot].item() for name in PROVENANCE_FIELDS},
                     remeasured_episodes=int(fields["remeasured_episodes"][slot]),
                     snapshot=self._storage.read_one(slot) if with_snapshot else None)

    def __getitem__(self, cell: Cell) -> Elite:
        """The elite of ``cell`` with its snapshot (KeyError if the cell is empty)."""
        return self._elite(self._slot(cell), with_snapshot=True)

    def elite(self, cell: Cell, *, with_snapshot: bool = True) -> Elite:
        """The elite of ``cell`` (KeyError if the cell is empty)."""
        return self._elite(self._slot(cell), with_snapshot=with_snapshot)

    def snapshot(self, cell: Cell) -> TensorDict:
        """A copy of the snapshot ``{"actor": ..., "critic": ...}`` of ``cell``."""
        return self._storage.read_one(self._slot(cell))

    def best(self, *, with_snapshot: bool = True) -> Elite:
        """The elite of highest performance (the earliest inserted among equals).

        Raises:
            EmptyArchiveError: the archive has no elite.
        """
        if self.empty:
            raise EmptyArchiveError("an empty archive has no best elite")
        return self._elite(int(np.argmax(self._fields["performance"][: len(self)])),
                           with_snapshot=with_snapshot)

    def __iter__(self) -> Iterator[Elite]:
        """Elites in insertion (slot) order, each with its snapshot.

        Raises:
            RuntimeError: the archive changed during the iteration.
        """
        version = self._version
        for slot in range(len(self)):
            if self._version != version:
                raise RuntimeError("the archive was modified during iteration")
            yield self._elite(slot, with_snapshot=True)

    # -- stats and views ------------------------------------------------------------------

    @property
    def stats(self) -> ArchiveStats:
        """:class:`ArchiveStats` of the current map (cached until the next add)."""
        if self._stats is None:
            n = len(self)
            self._stats = compute_stats(self._fields["performance"][:n],
                                        self._coords(self._fields["cell"][:n]),
                                        num_cells=self._num_cells, qd_offset=self._qd_offset,
                                        map_updates=self._map_updates)
        return self._stats

    def as_columns(self) -> dict[str, np.ndarray]:
        """Copies of the per-elite arrays in slot order: ``cell`` (grid coordinates,
        ``(n, ndim)``), ``index`` (flat cell), ``performance``, ``raw_descriptor``
        (``(n, ndim)``), the :data:`PROVENANCE_FIELDS` and ``remeasured_episodes``."""
        view = self._fields.view()
        columns = {"cell": self._coords(view["cell"]), "index": view["cell"].copy()}
        columns.update({name: array.copy() for name, array in view.items() if name != "cell"})
        return columns

    def as_records(self) -> list[dict[str, Any]]:
        """One dict of Python values per elite (no snapshots), in slot order; ``cell`` is
        a tuple, ``raw_descriptor`` a list."""
        columns = {name: array.tolist() for name, array in self.as_columns().items()}
        rows = zip(*columns.values(), strict=True)
        records = [dict(zip(columns, row, strict=True)) for row in rows]
        for record in records:
            record["cell"] = tuple(record["cell"])
        return records

    def as_dataframe(self) -> Any:
        """A ``pandas.DataFrame`` of :meth:`as_columns`, a column per scalar (``cell_0``,
        ``cell_1``, ..., ``raw_descriptor_0``, ...). pandas is optional: without it this
        raises ImportError; :meth:`as_columns` and :meth:`as_records` always work."""
        try:
            import pandas as pd
        except ImportError as err:
            raise ImportError("as_dataframe() needs pandas, which mmprl_rl does not "
                              "depend on: pip install pandas, or use as_columns() / "
                              "as_records()") from err
        data: dict[str, np.ndarray] = {}
        for name, array in self.as_columns().items():
            if array.ndim == 1:
                data[name] = array
            else:
                data.update({f"{name}_{d}": array[:, d] for d in range(array.shape[1])})
        return pd.DataFrame(data)

    def performance_grid(self) -> np.ndarray:
        """Performance over the grid (shape ``grid_shape``), NaN in empty cells."""
        grid = np.full(self._num_cells, np.nan)
        n = len(self)
        grid[self._fields["cell"][:n]] = self._fields["performance"][:n]
        return grid.reshape(self._grid_shape)

    def close(self) -> None:
        """Releases the snapshot storage (and removes a temporary memmap directory). The
        archive is unusable afterwards; saved copies are not touched."""
        self._storage.close()
        self._fields = ArrayStore(self._fields.fields)
        self._cell_slot.fill(-1)
        self._written_at = np.zeros(0, dtype=np.int64)
        self._version += 1
        self._stats = None

    # -- persistence ----------------------------------------------------------------------

    def _meta(self) -> dict[str, Any]:
        return {"domain": self._domain, "grid_shape": list(self._grid_shape),
                "descriptor_space": self._space.to_dict(),
                "network_config": self._network_config.to_dict(),
                "snapshot_layout": self._layout.to_list(), "config": self._config,
                "qd_offset": self._qd_offset, "num_elites": len(self),
                "map_updates": self._map_updates, "saved_at": time.time(),
                "versions": {"mmprl_rl": _package_version("mmprl-rl"),
                             "torch": torch.__version__,
                             "tensordict": tensordict.__version__}}


    def actors_only(self, *, batch: int = 256) -> GridArchive:
        """A copy of the map without the critics: the same cells, performances,
        descriptors and provenance, each elite's actor only (in memory).

        A robot-side laptop needs the actors (and M-BOA only the cells and
        performances); the critics are half or more of a map's size. MMPRL cannot
        continue from such a map (Algorithm 1 re-selects actor AND critic).
        """
        copy = GridArchive(self._space, network_config=self._network_config,
                           domain=self._domain, config=self._config, qd_offset=self._qd_offset,
                           parts=("actor",))
        fields = self._fields
        for start in range(0, len(self), batch):
            slots = np.arange(start, min(start + batch, len(self)))
            actors = self._storage.read(slots).select("actor")
            copy.add(actors, fields["performance"][slots], fields["raw_descriptor"][slots],
                     **{name: fields[name][slots] for name in PROVENANCE_FIELDS})
        copy._fields["remeasured_episodes"][: len(self)] = \
            fields["remeasured_episodes"][: len(self)]
        copy._map_updates = self._map_updates
        copy._stats = None
        return copy

    def save(self, path: str | Path) -> Path:
        """Saves the map to the directory ``path``, atomically (docs/archive.md).

        The files are written into a temporary sibling and swapped in
        (:func:`mmprl_rl.checkpoint.atomic_write_dir`), so ``path`` never holds a
        half-written map, and a save killed at any moment leaves the previous copy
        loadable by :meth:`load`.

        Args:
            path: A new or empty directory, or an earlier save (which is replaced).

        Returns:
            ``path``.

        Raises:
            ArchiveFormatError: ``path`` is a file, or a non-empty directory that holds
                no saved map (nothing is changed then).
        """
        root = Path(path)
        storage_dir = self._storage.directory
        if storage_dir is not None and (root.resolve() == storage_dir.resolve()
                                        or storage_dir.resolve() in root.resolve().parents):
            raise ValueError(f"cannot save into the archive's own memmap storage directory "
                             f"{str(storage_dir)!r}: choose another path")
        archive_io.check_replaceable(root)
        meta, arrays = self._meta(), self._fields.view()
        chunks = list(self._storage.used_chunks(len(self)))
        return atomic_write_dir(root, lambda directory: archive_io.write_map(
            directory, meta=meta, arrays=arrays, chunks=chunks))

    @classmethod
    def load(cls, path: str | Path, *, expected_domain: str | None = None,
             expected_descriptor_space: DescriptorSpace | None = None,
             storage: str = "memory", storage_path: str | Path | None = None,
             chunk_size: int | None = None, verify: bool = True) -> GridArchive:
        """Loads the map saved at ``path`` (format version 1 or 2).

        Args:
            path: A directory written by :meth:`save`.
            expected_domain: If given, the saved domain must equal it.
            expected_descriptor_space: If given, the saved descriptor space (bounds,
                bins, version) must equal it.
            storage: ``"memory"`` copies the snapshots into RAM. ``"memmap"`` with
                ``storage_path=None`` maps the saved files copy-on-write (nothing is
                copied; replaced elites live in process memory; the saved files never
                change); with a ``storage_path`` it copies the chunk files there and maps
                them read-write.
            storage_path: See ``storage``.
            chunk_size: Elites per chunk for elites added after loading.
            verify: Check the CRC-32 written at save of every file, snapshot files
                included (reads all of them: about 0.5 GB/s, docs/archive.md). False
                checks the snapshot files by size only, for a caller who has just
                verified the same files or accepts the risk.

        Raises:
            FileNotFoundError: ``path`` does not exist.
            ArchiveFormatError: a foreign, truncated, corrupted file or directory (the
                message names the file), another
                format version, another domain or descriptor space, or networks that do
                not match the saved network config. Nothing is changed on disk.
        """
        if storage not in STORAGE_KINDS:
            raise ValueError(f"storage must be one of {STORAGE_KINDS}, got {storage!r}")
        if storage == "memory" and storage_path is not None:
            raise ValueError(f"storage_path is only used with storage='memmap', got "
                             f"storage='memory' and storage_path={str(storage_path)!r}")
        directory = readable_dir(path)  # the previous copy, if a save was killed mid-swap
        if directory is None:
            raise FileNotFoundError(f"no archive at {str(path)!r}: the path does not exist")
        saved = archive_io.read_map(directory, fields=elite_fields, verify=verify,
                                    optional=OPTIONAL_FIELDS)
        meta = saved.meta
        if expected_domain is not None and meta["domain"] != expected_domain:
            raise ArchiveFormatError(f"archive {str(path)!r} is for domain "
                                     f"{meta['domain']!r}, expected {expected_domain!r}")
        try:
            space = DescriptorSpace.from_dict(meta["descriptor_space"])
            network_config = NetworkConfig.from_dict(meta["network_config"])
            layout = SnapshotLayout.from_list(meta["snapshot_layout"])
        except (KeyError, TypeError, ValueError) as err:
            raise ArchiveFormatError(f"archive {str(path)!r} has invalid metadata: "
                                     f"{err}") from err
        if expected_descriptor_space is not None and space != expected_descriptor_space:
            raise ArchiveFormatError(
                f"archive {str(path)!r} uses descriptor space {space.to_dict()}, expected "
                f"{expected_descriptor_space.to_dict()}")
        if list(space.grid_shape) != meta["grid_shape"]:
            raise ArchiveFormatError(f"archive {str(path)!r}: grid shape {meta['grid_shape']}"
                                     f" differs from its descriptor bins {space.grid_shape}")
        parts = tuple(dict.fromkeys(leaf.key[0] for leaf in layout.leaves))
        if parts not in _KNOWN_PARTS:
            raise ArchiveFormatError(f"archive {str(path)!r} stores snapshot parts {parts}; "
                                     f"known: {SNAPSHOT_PARTS} or ('actor',)")
        archive = cls(space, network_config=network_config, domain=meta["domain"],
                      config=meta["config"], qd_offset=float(meta["qd_offset"]),
                      storage=storage, path=storage_path, chunk_size=chunk_size, parts=parts)
        try:
            archive._fill_from(saved, layout, storage=storage, storage_path=storage_path,
                               where=str(path))
        except BaseException:
            archive.close()
            raise
        return archive

    def _fill_from(self, saved: archive_io.SavedMap, layout: SnapshotLayout, *, storage: str,
                   storage_path: str | Path | None, where: str) -> None:
        if self._layout != layout:
            raise ArchiveFormatError(
                f"archive {where!r}: its snapshot layout does not match the networks that "
                f"NetworkConfig {self._network_config} builds now (the network code changed?)")
        arrays, n = saved.arrays, int(saved.meta["num_elites"])
        cells = arrays["cell"]
        self._check_arrays(arrays, n, where)
        for cid, (chunk_dir, rows) in enumerate(zip(saved.chunk_dirs, saved.chunk_rows,
                                                    strict=True)):
            source = chunk_dir
            if storage == "memmap" and storage_path is not None:
                assert self._storage.directory is not None
                source = self._storage.directory / f"loaded_{cid:06d}"
                shutil.copytree(chunk_dir, source)
            try:
                data = TensorDict.load_memmap(str(source), allow_pickle=False,
                                              mode="r+" if source is not chunk_dir else "r")
            except Exception as err:  # tensordict raises various types on damaged dirs
                raise ArchiveFormatError(f"cannot read snapshot chunk {str(chunk_dir)!r}: "
                                         f"{err}") from err
            try:
                self._layout.check_flat(data, rows)
            except (TypeError, ValueError) as err:
                raise ArchiveFormatError(f"snapshot chunk {str(chunk_dir)!r} does not match "
                                         f"the archive's layout: {err}") from err
            if storage == "memory":
                data, kind = data.clone(), "memory"
            else:
                kind = "cow" if source is chunk_dir else "memmap"
            self._storage.append_chunk(data, source=kind)
        self._fields.reserve(n)
        self._fields.n = n
        self._fields.write(np.arange(n), arrays)
        self._cell_slot[cells] = np.arange(n, dtype=np.int64)
        self._written_at = np.zeros(n, dtype=np.int64)
        self._map_updates = int(saved.meta["map_updates"])


def _check_finite_networks(leaves: Sequence[torch.Tensor], b: int, *, unbatched: bool) -> None:
    """Refuses candidates whose networks hold a NaN or an infinity: such an elite's
    episode scores the reset state (docs/failures.md), and the agents that start from it
    would have to be put back."""
    bad = np.zeros(b, dtype=bool)
    for leaf in leaves:
        rows = leaf.detach().reshape(1 if unbatched else b, -1)
        bad |= ~torch.isfinite(rows).all(dim=1).cpu().numpy()
    if bad.any():
        raise ValueError(f"candidates {np.flatnonzero(bad).tolist()} of {b} have non-finite "
                         f"network parameters (NaN or infinity); an elite's networks must be "
                         f"finite")
