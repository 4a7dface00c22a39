"""What the map report shows, as compact JSON-ready data (no browser, no rendering).

The map is drawn as the nested 2-D grid of the quality-diversity literature (paper Fig. 2
style; :mod:`mmprl_rl.viz.map_plots`): each elite gets the ``(row, col)`` of
:func:`~mmprl_rl.viz.map_plots.nested_grid`'s image, so the HTML and the matplotlib heatmap
agree cell for cell. Per-elite values are parallel arrays of numbers (one list per field,
not one object per cell) so that a 15,625-cell map stays small and parses at once:

- ``index``: flat (row-major) cell index; ``row``/``col``: its place in the nested image;
- ``distance``: the stored performance (m, rounded to 0.1 mm);
- ``raw``: the raw descriptors, ``ndim`` values per elite one after another (rounded to
  about 1e-4 of the widest entry's range);
- ``agent``, ``iteration``, ``map_update``: provenance
  (:data:`~mmprl_rl.archive.PROVENANCE_FIELDS`); ``map["producers"]`` names each
  ``agent`` value (:func:`producer_names`); ``wall``: seconds after ``wall_base`` (the
  ``time.time()`` of the earliest elite still in the map, of map update
  ``wall_base_map_update``; the elites of one round share one time stamp);
- ``round_first``, ``round_last`` (only with a run's ``metrics.csv``): the rounds the
  elite's map update lies in (:func:`elite_rounds`; equal when exact, -1 unknown);
- ``reevaluated_median``, ``reevaluated_mean``, ``reevaluated_episodes``,
  ``reevaluated_map_update`` (only with a run's ``reevaluation_cells.csv``): the elite's
  latest re-evaluation on fresh episodes (:func:`cell_reevaluation_data`; None / -1 for
  an elite never re-evaluated).

A run directory adds its ``metrics.csv`` (map creation, paper Fig. 3) and
``reevaluation.csv`` (the best elites re-run on fresh episodes,
:mod:`mmprl_rl.sim.reevaluation`) with, per elite, ``reevaluation_cells.csv``; an output
directory of ``recipes/adapt_eval.py`` adds the adaptation runs (trials to stop and
distances after adaptation, paper Figs. 4-5; best-so-far curves, Fig. 7).

The QD score shown is ``sum(distance - qd_offset)`` with the offset of
:func:`report_qd_offset` (every elite adds a non-negative amount), also for the
``qd_score`` column of ``metrics.csv`` (logged with the archive's own offset, re-based).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mmprl_rl.viz.map_plots import nested_grid

__all__ = ["EMPTY_COLOUR", "FORMAT", "MapSource", "ReportError", "adaptation_data",
           "cell_reevaluation_data", "colour_scale", "elite_rounds", "find_map", "map_data",
           "metrics_data", "nested_positions", "producer_names", "read_run_config",
           "report_qd_offset"]

FORMAT = 1
"""Version of the data the report's script reads (``data["format"]``)."""

EMPTY_COLOUR = "#d9d9d9"
"""Colour of an empty cell (no colour of the scale is this grey)."""

METRIC_COLUMNS = ("map_updates", "env_steps", "wall_time", "num_elites", "coverage",
                  "obj_max", "qd_score")
REEVALUATION_COLUMNS = ("map_updates", "env_steps", "wall_time", "stored_best", "best_median",
                        "mean_of_medians", "top", "episodes")
SAME_STORED = 1e-6
"""Relative tolerance under which a re-evaluated elite's stored distance is the elite's."""

AGENT_KINDS = ("mmprl", "ddpg")
"""Emitter kinds whose candidates carry their DDPG agent's index (``agent_id >= 0``)."""

KIND_NAMES = {"gaussian": "MAP-Elites: random policies, then Gaussian mutation",
              "iso_line": "iso+line children"}
"""What the library's non-agent emitter kinds make, by ``kind`` (others: the kind)."""


class ReportError(ValueError):
    """An input of the report is missing, malformed or inconsistent.

    Attributes:
        source: Which input: ``"map"``, ``"adapt"``, ``"out"``, ``"x-dims"`` or
            ``"y-dims"`` (the recipe's flag).
        path: The file or directory at fault (for the dimensions: the value given).
    """

    def __init__(self, message: str, *, source: str, path: str | Path) -> None:
        super().__init__(message)
        self.source = source
        self.path = str(path)


@dataclass(frozen=True)
class MapSource:
    """Where a map and its run's records are.

    Attributes:
        map_dir: The saved map (a directory with ``meta.json``), or a run's checkpoint
            whose map is in the checkpoints' row files (``manifest.json``).
        run_dir: The run directory holding ``metrics.csv`` (None: the map alone).
    """

    map_dir: Path
    run_dir: Path | None


def _is_map(path: Path) -> bool:
    from mmprl_rl.map_files import record_files

    try:
        record_files(path)
    except (FileNotFoundError, ValueError):
        return False
    return True


def find_map(path: str | Path) -> MapSource:
    """Finds the map behind ``path``: a saved map, a run directory with ``map/``, or a run
    directory whose map is only in its latest checkpoint (a run still going or stopped).

    Raises:
        ReportError: No map there (the message lists where it looked).
    """
    from mmprl_rl.checkpoint import latest_checkpoint
    from mmprl_rl.checkpoint_rows import MANIFEST_FILE
    from mmprl_rl.qd.records import CHECKPOINTS_DIR, METRICS_FILE

    root = Path(path)
    if not root.exists():
        raise ReportError("no such file or directory", source="map", path=root)
    if _is_map(root):
        run = None
        if (root.parent / METRICS_FILE).is_file():
            run = root.parent
        elif root.parent.parent.name == CHECKPOINTS_DIR and (
                root.parents[2] / METRICS_FILE).is_file():
            run = root.parents[2]
        return MapSource(root, run)
    if _is_map(root / "map"):
        return MapSource(root / "map", root)
    try:
        checkpoint = latest_checkpoint(root / CHECKPOINTS_DIR)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ReportError(f"unreadable checkpoints/latest.json: {err}", source="map",
                          path=root) from err
    if checkpoint is not None and _is_map(checkpoint / "map"):
        return MapSource(checkpoint / "map", root)
    if checkpoint is not None and (checkpoint / MANIFEST_FILE).is_file():
        return MapSource(checkpoint, root)  # its map in the checkpoints' row files
    raise ReportError("no map there (looked for meta.json, map/meta.json and the map of "
                      "checkpoints/latest.json)", source="map", path=root)


def nested_positions(shape: Sequence[int], *, x_dims: Sequence[int] | None = None,
                     y_dims: Sequence[int] | None = None) -> np.ndarray:
    """``(row, col)`` of every flat cell index in :func:`~mmprl_rl.viz.map_plots.nested_grid`'s
    image: an int64 array ``(prod(shape), 2)`` (the vectorised
    :func:`~mmprl_rl.viz.map_plots.nested_position`)."""
    shape = tuple(int(s) for s in shape)
    image = nested_grid(np.arange(int(np.prod(shape))).reshape(shape), x_dims=x_dims,
                        y_dims=y_dims)
    rows, cols = np.indices(image.shape)
    positions = np.empty((image.size, 2), dtype=np.int64)
    positions[image.ravel(), 0] = rows.ravel()
    positions[image.ravel(), 1] = cols.ravel()
    return positions


def _numbers(values: Any, decimals: int | None = None) -> list[Any]:
    """A JSON-ready list: rounded floats, None for NaN or infinity."""
    array = np.asarray(values, dtype=np.float64)
    if decimals is not None:
        array = np.round(array, decimals)
    finite = np.isfinite(array)
    out = array.tolist()
    if not finite.all():
        out = [v if ok else None for v, ok in zip(out, finite.tolist(), strict=True)]
    return out


def _ints(values: Any) -> list[int]:
    return np.asarray(values, dtype=np.int64).tolist()


def report_qd_offset(distance: np.ndarray, archive_offset: float = 0.0) -> float:
    """The offset of the report's QD score ``sum(distance - offset)``: the lowest of the
    archive's own offset, :data:`~mmprl_rl.archive.stats.DISTANCE_QD_OFFSET` and the
    map's lowest distance rounded down to a metre, so that every elite adds a
    non-negative amount (pyribs' and QDax's convention: an offset at or below the worst
    performance; the archive's default 0 is not, distances can be negative).

    Args:
        distance: The elites' stored distances (m).
        archive_offset: The archive's ``qd_offset`` (its ``metrics.csv`` used it).
    """
    from mmprl_rl.archive.stats import DISTANCE_QD_OFFSET

    distance = np.asarray(distance, dtype=np.float64)
    lowest = math.floor(float(distance.min())) if distance.size else math.inf
    return float(min(float(archive_offset), DISTANCE_QD_OFFSET, lowest))


def read_run_config(map_dir: str | Path | None, run_dir: str | Path | None = None, *,
                    stored: Mapping[str, Any] | None = None) -> dict[str, Any] | None:
    """The configuration of the run that made a map: its ``config.json`` beside the map
    (in ``run_dir``, else in the map's parent directory), else ``stored`` (the run
    configuration the archive keeps, :attr:`GridArchive.config`), in today's form
    (:func:`~mmprl_rl.qd.config.upgrade_run_dict`); None without either (``map_dir``
    and ``run_dir`` None: ``stored`` only).

    Raises:
        ReportError: A ``config.json`` that is no JSON object.
    """
    from mmprl_rl.config import ConfigError
    from mmprl_rl.qd.config import upgrade_run_dict
    from mmprl_rl.qd.records import CONFIG_FILE

    places = [Path(run_dir)] if run_dir is not None else []
    if map_dir is not None:
        places.append(Path(map_dir).parent)
    path = next((place / CONFIG_FILE for place in places
                 if (place / CONFIG_FILE).is_file()), None)
    config: Any = dict(stored) if stored else None
    if path is not None:
        try:
            config = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise ReportError(f"unreadable {path.name}: {err}", source="map",
                              path=path) from err
        if not isinstance(config, dict):
            raise ReportError(f"{path.name} holds no run configuration", source="map",
                              path=path)
    if config is None:
        return None
    try:
        return upgrade_run_dict(config)
    except ConfigError:  # an option that left the library: its producers are still named
        return config


def producer_names(agent_ids: Sequence[int] | np.ndarray,
                   config: Mapping[str, Any] | None) -> dict[int, str]:
    """The name of every producer of a map's elites, by ``agent_id`` (the one place the
    report names them).

    ``agent_id >= 0`` is a DDPG agent of the run: ``"agent N"``. ``-1`` is no agent: the
    run's non-agent producers, from its configuration (``config.json``): the side
    emitters by name and what they make (``"iso_line (iso+line children)"``) and a main
    emitter that is no agent's (MAP-Elites' Gaussian mutation), joined by ``" or "``
    where there are several (the map does not record which); ``"not an agent"`` without
    a configuration or a non-agent producer in it.

    Args:
        agent_ids: The elites' ``agent_id``.
        config: The run's configuration (:func:`read_run_config`; None: unknown).

    Returns:
        ``{agent_id: name}`` for every distinct ``agent_id`` (any other negative id is
        ``"not an agent"`` too).
    """
    others: list[str] = []
    if config:
        emitter = config.get("emitter")
        kind = str(emitter.get("kind", "")) if isinstance(emitter, Mapping) else ""
        if kind and kind not in AGENT_KINDS:
            others.append(KIND_NAMES.get(kind, f"the {kind} emitter"))
        sides = config.get("side_emitters")
        for name, side in (sides.items() if isinstance(sides, Mapping) else ()):
            side_kind = str(side.get("kind", "")) if isinstance(side, Mapping) else ""
            what = KIND_NAMES.get(side_kind, side_kind)
            others.append(f"{name} ({what})" if what and what != name else str(name))
    not_agent = " or ".join(others) or "not an agent"
    return {int(a): f"agent {int(a)}" if a >= 0 else not_agent
            for a in np.unique(np.asarray(agent_ids, dtype=np.int64)).tolist()}


def elite_rounds(run_dir: str | Path | None, map_update: Sequence[int] | np.ndarray
                 ) -> tuple[list[int], list[int]] | None:
    """The rounds of the run in which each elite entered the map, from its map update and
    the ``round`` and ``map_updates`` columns of the run's ``metrics.csv`` (a row per
    logged round, its map updates at the round's end): ``(first, last)``, equal where
    consecutive rounds were logged, ``-1`` for a map update after the last row.

    Returns:
        None without a run or its ``metrics.csv`` (or without those columns).

    Raises:
        ReportError: A file that exists but cannot be read.
    """
    from mmprl_rl.qd.records import METRICS_FILE

    if run_dir is None or not (Path(run_dir) / METRICS_FILE).is_file():
        return None
    columns = _read_csv(Path(run_dir) / METRICS_FILE, ("round", "map_updates"))
    if len(columns) < 2:
        return None
    rounds = np.asarray(columns["round"], dtype=np.float64)
    updates = np.asarray(columns["map_updates"], dtype=np.float64)
    keep = np.isfinite(rounds) & np.isfinite(updates)
    rounds, updates = rounds[keep].astype(np.int64), updates[keep]
    if not updates.size:
        return None
    order = np.argsort(updates, kind="stable")
    rounds, updates = rounds[order], updates[order]
    row = np.searchsorted(updates, np.asarray(map_update, dtype=np.float64), side="left")
    after = row >= updates.size
    row = np.minimum(row, updates.size - 1)
    last = np.where(after, -1, rounds[row])
    first = np.where(row > 0, rounds[np.maximum(row - 1, 0)] + 1, 1)
    first = np.where(after, -1, np.minimum(first, last))
    return _ints(first), _ints(last)


def colour_scale(values: np.ndarray, *, cmap: str = "viridis") -> dict[str, Any]:
    """The colour scale of the map: matplotlib's ``cmap`` as 256 hex colours and the
    range of ``values`` (the heatmap's defaults, so both images agree)."""
    import matplotlib

    lut = matplotlib.colormaps[cmap](np.linspace(0.0, 1.0, 256))[:, :3]
    rgb = np.round(lut * 255).astype(np.uint8)
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    vmin = float(values.min()) if values.size else 0.0
    vmax = float(values.max()) if values.size else 1.0
    return {"name": cmap, "lut": rgb.tobytes().hex(), "vmin": vmin, "vmax": vmax,
            "empty": EMPTY_COLOUR}


def map_data(columns: Mapping[str, np.ndarray], *, shape: Sequence[int],
             labels: Sequence[str], low: Sequence[float], high: Sequence[float],
             domain: str, map_updates: int, qd_offset: float = 0.0,
             x_dims: Sequence[int] | None = None, y_dims: Sequence[int] | None = None,
             path: str = "", config: Mapping[str, Any] | None = None,
             descriptor: str = "") -> dict[str, Any]:
    """The map part of the report from an archive's columns.

    Args:
        columns: :meth:`GridArchive.as_columns` (``index``, ``performance``,
            ``raw_descriptor``, ``agent_id``, ``iteration``, ``map_update``,
            ``wall_time``), or arrays of the same names and shapes.
        shape: The grid shape.
        labels: Name of each descriptor entry (``b0, b1, ...`` when empty).
        low: Lower bound of each entry.
        high: Upper bound of each entry.
        domain: The domain's name.
        map_updates: The map's update count.
        qd_offset: The archive's offset of the QD score (the report's offset is
            :func:`report_qd_offset`, at most this).
        x_dims: Grid dimensions across (see :func:`~mmprl_rl.viz.map_plots.nested_grid`).
        y_dims: Grid dimensions up.
        path: Where the map was read (shown in the report).
        config: The run's configuration, to name the elites' producers
            (:func:`producer_names`; None: unknown).
        descriptor: Name of the descriptor space (shown with the axes).

    Returns:
        ``{"map": ..., "elites": ..., "colour": ...}`` (the module docstring).

    Raises:
        ValueError: Inconsistent columns (cells outside the grid, two elites in one
            cell, non-finite distances, wrong lengths).
    """
    shape = tuple(int(s) for s in shape)
    ndim, num_cells = len(shape), int(np.prod(shape))
    index = np.asarray(columns["index"], dtype=np.int64)
    n = index.size
    distance = np.asarray(columns["performance"], dtype=np.float64)
    raw = np.asarray(columns["raw_descriptor"], dtype=np.float64).reshape(n, ndim)
    for name in ("performance", "agent_id", "iteration", "map_update", "wall_time"):
        if np.asarray(columns[name]).shape != (n,):
            raise ValueError(f"column {name!r} has shape {np.asarray(columns[name]).shape}, "
                             f"expected ({n},)")
    if n and (index.min() < 0 or index.max() >= num_cells):
        raise ValueError(f"cell indices outside the grid of {num_cells} cells")
    if np.unique(index).size != n:
        raise ValueError("two elites in one cell")
    if not np.all(np.isfinite(distance)):
        raise ValueError("non-finite distances")
    labels = list(labels) or [f"b{i}" for i in range(ndim)]
    if len(labels) != ndim:
        raise ValueError(f"{ndim} grid dimensions need {ndim} labels, got {len(labels)}")
    x = tuple(range(0, ndim, 2)) if x_dims is None else tuple(int(d) for d in x_dims)
    y = tuple(range(1, ndim, 2)) if y_dims is None else tuple(int(d) for d in y_dims)
    positions = nested_positions(shape, x_dims=x, y_dims=y)[index]
    low_a, high_a = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    raw_decimals = max(0, 4 - math.ceil(math.log10(float(np.max(high_a - low_a)))))
    wall = np.asarray(columns["wall_time"], dtype=np.float64)
    first = int(np.argmin(wall)) if n else -1
    wall_base = float(wall[first]) if n else 0.0
    offset = report_qd_offset(distance, qd_offset)
    bin_values = [(low_a[d] + np.arange(shape[d]) / (shape[d] - 1) * (high_a[d] - low_a[d]))
                  for d in range(ndim)]
    best = int(index[int(np.argmax(distance))]) if n else None
    return {
        "map": {"path": path, "domain": domain, "shape": list(shape), "labels": labels,
                "descriptor": descriptor,
                "x_dims": list(x), "y_dims": list(y),
                "rows": int(np.prod([shape[d] for d in y])),
                "cols": int(np.prod([shape[d] for d in x])),
                "low": low_a.tolist(), "high": high_a.tolist(),
                "bin_values": [_numbers(v, raw_decimals + 2) for v in bin_values],
                "num_cells": num_cells, "num_elites": n, "coverage": n / num_cells,
                "best": float(distance.max()) if n else None, "best_index": best,
                "qd_score": float((distance - offset).sum()), "qd_offset": offset,
                "archive_qd_offset": float(qd_offset), "map_updates": int(map_updates),
                "producers": {str(k): v for k, v in producer_names(
                    columns["agent_id"], config).items()}},
        "elites": {"index": _ints(index), "row": _ints(positions[:, 0]),
                   "col": _ints(positions[:, 1]), "distance": _numbers(distance, 4),
                   "raw": _numbers(raw.ravel(), raw_decimals),
                   "agent": _ints(columns["agent_id"]),
                   "iteration": _ints(columns["iteration"]),
                   "map_update": _ints(columns["map_update"]),
                   "wall": _numbers(wall - wall_base, 3), "wall_base": wall_base,
                   "wall_base_map_update": (int(np.asarray(columns["map_update"])[first])
                                            if n else None)},
        "colour": colour_scale(distance),
    }


def _read_csv(path: Path, wanted: Sequence[str]) -> dict[str, list[Any]] | None:
    from mmprl_rl.qd.records import read_csv

    try:
        columns = read_csv(path)
    except (OSError, ValueError, KeyError) as err:
        raise ReportError(f"unreadable {path.name}: {err}", source="map", path=path) from err
    return {name: _numbers(columns[name]) for name in wanted if name in columns}


def metrics_data(run_dir: str | Path | None, *, qd_offset: float | None = None,
                 logged_qd_offset: float = 0.0) -> dict[str, Any]:
    """A run's ``metrics.csv`` and ``reevaluation.csv`` columns (paper Fig. 3).

    Args:
        run_dir: The run directory (None: no run).
        qd_offset: The report's QD-score offset (:func:`report_qd_offset`): the
            ``qd_score`` column is re-based to it, ``qd_score + num_elites *
            (logged_qd_offset - qd_offset)`` (None: as logged).
        logged_qd_offset: The offset the run logged its QD score with (its archive's).

    Returns:
        ``{"metrics": columns or None, "reevaluation": columns or None}``; columns are
        ``{name: [values]}`` for the names of ``METRIC_COLUMNS`` /
        ``REEVALUATION_COLUMNS`` the files have (None for an empty value).

    Raises:
        ReportError: A file that exists but cannot be read.
    """
    out: dict[str, Any] = {"metrics": None, "reevaluation": None}
    if run_dir is None:
        return out
    from mmprl_rl.qd.records import METRICS_FILE, REEVALUATION_FILE

    run_dir = Path(run_dir)
    for key, name, wanted in (("metrics", METRICS_FILE, METRIC_COLUMNS),
                              ("reevaluation", REEVALUATION_FILE, REEVALUATION_COLUMNS)):
        if (run_dir / name).is_file():
            out[key] = _read_csv(run_dir / name, wanted)
    m = out["metrics"]
    if m and qd_offset is not None and "qd_score" in m and "num_elites" in m:
        shift = float(logged_qd_offset) - float(qd_offset)
        m["qd_score"] = _numbers([np.nan if q is None or k is None else q + k * shift
                                  for q, k in zip(m["qd_score"], m["num_elites"],
                                                  strict=True)], 4)
    return out


def cell_reevaluation_data(run_dir: str | Path | None, columns: Mapping[str, np.ndarray], *,
                           shape: Sequence[int], map_updates: int
                           ) -> dict[str, list[Any]] | None:
    """Per elite of a map, its latest re-evaluation in the run's ``reevaluation_cells.csv``
    (:data:`~mmprl_rl.qd.records.REEVALUATION_CELL_FIELDS`, written by
    :meth:`~mmprl_rl.qd.QDLoop.reevaluate`).

    A row is the elite's when it is of the elite's cell, at most ``map_updates`` (not of a
    later map than the one shown) and of the elite's stored distance (within
    :data:`SAME_STORED` relative): another stored distance means that the cell's elite
    was replaced since and the row is of another policy. Of the elite's rows the one of
    the most map updates wins (the last in the file on a tie).

    Args:
        run_dir: The run directory (None: no run).
        columns: The map's ``index`` (flat cells) and ``performance`` (stored distances),
            as :meth:`GridArchive.as_columns` gives them.
        shape: The grid shape.
        map_updates: The map's update count.

    Returns:
        None without the file or with no row of the map's elites, else parallel lists in
        the elites' order: ``reevaluated_median``, ``reevaluated_mean`` (m, rounded to 0.1
        mm; None: never re-evaluated), ``reevaluated_episodes`` and
        ``reevaluated_map_update`` (-1: never re-evaluated). A line cut short (a value
        missing: a run killed while writing it) is left out.

    Raises:
        ReportError: A file that exists but cannot be read, or a cell outside the grid.
    """
    from mmprl_rl.qd.records import REEVALUATION_CELLS_FILE

    if run_dir is None or not (Path(run_dir) / REEVALUATION_CELLS_FILE).is_file():
        return None
    path = Path(run_dir) / REEVALUATION_CELLS_FILE
    shape = tuple(int(s) for s in shape)
    index = np.asarray(columns["index"], dtype=np.int64)
    stored = np.asarray(columns["performance"], dtype=np.float64)
    slot_of = {int(flat): slot for slot, flat in enumerate(index.tolist())}
    latest: dict[int, tuple[int, float, float, int]] = {}
    try:
        with open(path, newline="") as handle:
            for line, row in enumerate(csv.DictReader(handle), start=2):
                if None in row or any(v in (None, "") for v in row.values()):
                    continue
                cell = tuple(int(c) for c in row["cell"].split())
                if len(cell) != len(shape) or not all(
                        0 <= c < s for c, s in zip(cell, shape, strict=True)):
                    raise ReportError(f"line {line}: cell {row['cell']!r} is not a cell of "
                                      f"the map's grid {shape}", source="map", path=path)
                slot = slot_of.get(int(np.ravel_multi_index(cell, shape)))
                updates = int(row["map_updates"])
                if slot is None or updates > map_updates:
                    continue
                was, now = float(row["stored"]), float(stored[slot])
                if abs(was - now) > SAME_STORED * max(abs(was), abs(now)):
                    continue
                if slot not in latest or updates >= latest[slot][0]:
                    latest[slot] = (updates, float(row["median"]), float(row["mean"]),
                                    int(row["episodes"]))
    except ReportError:
        raise
    except (OSError, ValueError, KeyError) as err:
        raise ReportError(f"unreadable {path.name}: {err!r}", source="map", path=path) from err
    if not latest:
        return None
    n = index.size
    updates_of, episodes = np.full(n, -1, dtype=np.int64), np.full(n, -1, dtype=np.int64)
    median, mean = np.full(n, np.nan), np.full(n, np.nan)
    for slot, (updates, med, avg, count) in latest.items():
        updates_of[slot], median[slot], mean[slot], episodes[slot] = updates, med, avg, count
    return {"reevaluated_median": _numbers(median, 4), "reevaluated_mean": _numbers(mean, 4),
            "reevaluated_episodes": _ints(episodes), "reevaluated_map_update": _ints(updates_of)}


def _read_json(path: Path, *, required: bool) -> Any:
    if not path.is_file():
        if required:
            raise ReportError(f"no {path.name}: not an output directory of "
                              f"recipes/adapt_eval.py", source="adapt", path=path.parent)
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ReportError(f"unreadable {path.name}: {err}", source="adapt",
                          path=path) from err


def _cell_index(cell: Any, shape: tuple[int, ...], elites: set[int], *, where: Path) -> int:
    try:
        coords = tuple(int(c) for c in cell)
        if len(coords) != len(shape) or not all(0 <= c < s for c, s in zip(coords, shape,
                                                                            strict=True)):
            raise ValueError
    except (TypeError, ValueError):
        raise ReportError(f"cell {cell!r} is not a cell of the map's grid {shape}",
                          source="adapt", path=where) from None
    index = int(np.ravel_multi_index(coords, shape))
    if index not in elites:
        raise ReportError(f"cell {list(coords)} is no elite of this map: the adaptation ran "
                          f"on another map", source="adapt", path=where)
    return index


def adaptation_data(adapt_dir: str | Path, *, domain: str, shape: Sequence[int],
                    elite_index: Sequence[int]) -> dict[str, Any]:
    """The runs of ``recipes/adapt_eval.py`` (its ``runs.json``, ``summary.json``,
    ``config.json`` and, with ``--fig7``, ``trial_curves.json``).

    Per scenario (in the order it ran), per run: trials to stop, stop reason, distance
    after adaptation and of the initial policy (paper Figs. 4-5), the best cell, the
    best-so-far curve (Fig. 7) and, where ``runs.json`` records them (``trial_cells``,
    ``trial_distances``), every tested cell in order. Without them the tested cells
    known are the first trial (with no data M-BOA suggests the map's best) and the best
    cell of each run.

    Args:
        adapt_dir: The ``--out`` directory of ``recipes/adapt_eval.py``.
        domain: The map's domain (the runs must be of it).
        shape: The map's grid shape.
        elite_index: Flat cell index of every elite of the map.

    Raises:
        ReportError: A missing or unreadable file, another domain, or a cell that is not
            an elite of the map.
    """
    root = Path(adapt_dir)
    if not root.is_dir():
        raise ReportError("no such directory", source="adapt", path=root)
    rows = _read_json(root / "runs.json", required=True)
    config = _read_json(root / "config.json", required=False) or {}
    summary = _read_json(root / "summary.json", required=False) or {}
    curves = _read_json(root / "trial_curves.json", required=False)
    if config.get("domain", domain) != domain:
        raise ReportError(f"the runs are of domain {config['domain']!r}, the map of "
                          f"{domain!r}", source="adapt", path=root / "config.json")
    if not isinstance(rows, list) or not rows:
        raise ReportError("runs.json holds no runs", source="adapt", path=root / "runs.json")
    shape = tuple(int(s) for s in shape)
    elites = {int(i) for i in elite_index}
    where = root / "runs.json"
    scenarios: dict[str, dict[str, list[Any]]] = {}
    try:
        for row in rows:
            runs = scenarios.setdefault(str(row["scenario"]), {
                "run": [], "seed": [], "trials": [], "stop": [], "post": [], "initial": [],
                "best_index": [], "best_so_far": [], "diverged": [], "wall_time_s": [],
                "sim_time_s": [], "tested": [], "tested_distance": []})
            runs["run"].append(int(row["run"]))
            runs["seed"].append(int(row["seed"]))
            runs["trials"].append(int(row["trials"]))
            runs["stop"].append(str(row["stop_reason"]))
            runs["post"].append(float(row["post_adaptation"]))
            runs["initial"].append(float(row["initial"]))
            runs["best_index"].append(_cell_index(row["best_cell"], shape, elites, where=where))
            runs["best_so_far"].append(_numbers(row.get("best_so_far", []), 4))
            runs["diverged"].append(int(row.get("diverged_trials", 0)))
            runs["wall_time_s"].append(float(row.get("wall_time_s", math.nan)))
            runs["sim_time_s"].append(float(row.get("sim_time_s", math.nan)))
            tested = row.get("trial_cells")
            runs["tested"].append(None if tested is None else
                                  [_cell_index(c, shape, elites, where=where) for c in tested])
            distances = row.get("trial_distances")
            runs["tested_distance"].append(None if distances is None
                                           else _numbers(distances, 4))
    except ReportError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise ReportError(f"malformed run record: {err!r}", source="adapt",
                          path=where) from err
    for runs in scenarios.values():
        for key in ("wall_time_s", "sim_time_s"):
            runs[key] = _numbers(runs[key], 3)
        for key in ("tested", "tested_distance"):
            if all(v is None for v in runs[key]):
                runs[key] = None
    figure7 = None
    if isinstance(curves, dict):
        figure7 = {str(name): {str(rho): [_numbers(run, 4) for run in per_run]
                               for rho, per_run in by_rho.items()}
                   for name, by_rho in curves.items()}
    kept = ("map", "preset", "runs", "mboa", "max_steps", "seed", "map_elites", "map_best")
    return {"path": str(root), "scenarios": list(scenarios), "runs": scenarios,
            "summary": {name: summary[name] for name in scenarios if name in summary},
            "config": {key: config[key] for key in kept if key in config},
            "curves": figure7}
