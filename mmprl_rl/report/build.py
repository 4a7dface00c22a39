"""The map report from a saved map, its run and adaptation runs, in one call."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mmprl_rl.report.clips import Clip, clip_plan, render_clips
from mmprl_rl.report.data import (
    MapSource,
    ReportError,
    adaptation_data,
    cell_reevaluation_data,
    elite_rounds,
    find_map,
    map_data,
    metrics_data,
    nested_positions,
    read_run_config,
)
from mmprl_rl.report.html import write_report

__all__ = ["archive_data", "load_map", "make_report"]


def load_map(source: MapSource) -> Any:
    """Loads the map of ``source`` without copying its snapshots (memory-mapped, copy on
    write) and without the CRC pass over them (the report reads a few actors only); a
    checkpoint's map (:func:`~mmprl_rl.checkpoint_rows.load_checkpoint_map`) is read
    into memory."""
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.checkpoint_rows import MANIFEST_FILE, load_checkpoint_map

    if (source.map_dir / MANIFEST_FILE).is_file():  # a checkpoint: its map from row files
        return load_checkpoint_map(source.map_dir)
    return GridArchive.load(source.map_dir, storage="memmap", verify=False)


def archive_data(archive: Any, *, path: str = "", x_dims: Sequence[int] | None = None,
                 y_dims: Sequence[int] | None = None,
                 config: dict[str, Any] | None = None) -> dict[str, Any]:
    """:func:`~mmprl_rl.report.data.map_data` of a :class:`~mmprl_rl.archive.GridArchive`;
    its producers are named from ``config`` (the run's, :func:`read_run_config`; None:
    the run configuration the archive keeps)."""
    space = archive.descriptor_space
    return map_data(archive.as_columns(), shape=archive.grid_shape, labels=space.labels,
                    low=space.low, high=space.high, domain=archive.domain,
                    map_updates=archive.map_updates, qd_offset=archive.qd_offset,
                    x_dims=x_dims, y_dims=y_dims, path=path,
                    config=(config if config is not None
                            else read_run_config(None, stored=archive.config)),
                    descriptor=f"{space.name} v{space.version}")


def make_report(map_path: str | Path, out: str | Path, *, adapt: str | Path | None = None,
                clips: int = 8, overwrite: bool = False, clip_seconds: float = 4.0,
                x_dims: Sequence[int] | None = None, y_dims: Sequence[int] | None = None,
                progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Writes the map report of ``map_path`` to ``out`` (one self-contained HTML file).

    Args:
        map_path: A saved map, or a run directory (its ``map/`` or the map of its latest
            checkpoint; its ``metrics.csv`` and ``reevaluation.csv`` are plotted, and
            each elite's latest re-evaluation in ``reevaluation_cells.csv`` is in its hover).
        out: The HTML file.
        adapt: An output directory of ``recipes/adapt_eval.py`` (None: no adaptation
            part).
        clips: Clips of the best cells, and of the cells M-BOA tried per scenario.
        overwrite: Replace an existing ``out``.
        clip_seconds: Episode time shown in each clip.
        x_dims: Grid dimensions across (see :func:`~mmprl_rl.viz.map_plots.nested_grid`).
        y_dims: Grid dimensions up.
        progress: Called with a line of text as the work goes on.

    Returns:
        ``{"out", "map", "run", "elites", "clips", "bytes"}``.

    Raises:
        ReportError: A missing or inconsistent input, dimensions that do not split the
            grid, or an existing ``out`` without ``overwrite`` (checked before any work).
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise ReportError("exists (pass --overwrite to replace it)", source="out", path=out)
    if clips < 0:
        raise ValueError(f"clips must be >= 0, got {clips}")
    say = progress or (lambda line: None)
    source = find_map(map_path)
    archive = load_map(source)
    try:
        if x_dims is not None or y_dims is not None:
            try:
                nested_positions(archive.grid_shape, x_dims=x_dims, y_dims=y_dims)
            except ValueError as err:
                flag, dims = ("x-dims", x_dims) if x_dims is not None else ("y-dims", y_dims)
                raise ReportError(str(err), source=flag,
                                  path=",".join(str(d) for d in dims)) from None
        data = archive_data(archive, path=str(source.map_dir), x_dims=x_dims, y_dims=y_dims,
                            config=read_run_config(source.map_dir, source.run_dir,
                                                   stored=archive.config))
        data.update(metrics_data(source.run_dir, qd_offset=data["map"]["qd_offset"],
                                 logged_qd_offset=archive.qd_offset))
        rounds = elite_rounds(source.run_dir, data["elites"]["map_update"])
        if rounds is not None:
            data["elites"]["round_first"], data["elites"]["round_last"] = rounds
        data["elites"].update(cell_reevaluation_data(
            source.run_dir, archive.as_columns(), shape=archive.grid_shape,
            map_updates=archive.map_updates) or {})
        data["adaptation"] = None
        if adapt is not None:
            data["adaptation"] = adaptation_data(adapt, domain=archive.domain,
                                                 shape=archive.grid_shape,
                                                 elite_index=data["elites"]["index"])
        data["title"] = f"{archive.domain} map report: {source.map_dir}"
        rendered: list[Clip] = []
        if clips and len(archive):
            plan = clip_plan(archive.as_columns(), top=clips, adaptation=data["adaptation"])
            say(f"rendering {len(plan)} clips")
            rendered = render_clips(archive, plan, seconds=clip_seconds,
                                    progress=lambda done, total: say(f"clip {done}/{total}"))
        path = write_report(data, out, clips=rendered, overwrite=overwrite)
    finally:
        archive.close()
    return {"out": str(path), "map": str(source.map_dir),
            "run": None if source.run_dir is None else str(source.run_dir),
            "elites": data["map"]["num_elites"], "clips": len(rendered),
            "bytes": path.stat().st_size}
