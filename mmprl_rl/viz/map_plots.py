"""Heatmaps of N-dimensional behaviour-performance maps as nested 2-D grids.

Both robots' maps are 6-D (5 values per descriptor entry, 15,625 cells). A 6-D grid is
drawn as one 2-D image by nesting, as in Cully et al. (2015): the descriptor entries are
split between the two axes (by default entries 0, 2, 4 across and 1, 3, 5 up), the first
entry of an axis is the outermost level. For 5 bins the image is 125 x 125 cells: a 5 x 5
grid of blocks over entries (0, 1), each block a 5 x 5 grid of sub-blocks over entries
(2, 3), each sub-block 5 x 5 cells over entries (4, 5). Thick lines separate the
outermost blocks, thin lines the middle ones; empty cells are left white.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mmprl_rl.viz.plotting import save_figure  # noqa: E402

__all__ = ["nested_grid", "nested_position", "plot_map_heatmap"]


def _split_dims(ndim: int, x_dims: Sequence[int] | None, y_dims: Sequence[int] | None
                ) -> tuple[tuple[int, ...], tuple[int, ...]]:
    x = tuple(range(0, ndim, 2)) if x_dims is None else tuple(int(d) for d in x_dims)
    y = tuple(range(1, ndim, 2)) if y_dims is None else tuple(int(d) for d in y_dims)
    if sorted(x + y) != list(range(ndim)):
        raise ValueError(f"x_dims {x} and y_dims {y} must split the {ndim} grid dimensions "
                         f"(each of 0..{ndim - 1} exactly once)")
    return x, y


def nested_grid(values: np.ndarray, *, x_dims: Sequence[int] | None = None,
                y_dims: Sequence[int] | None = None) -> np.ndarray:
    """Flattens a grid-shaped array to the nested 2-D image (see the module docstring).

    Args:
        values: Array of the grid's shape (e.g. ``GridArchive.performance_grid()``,
            NaN = empty cell).
        x_dims: Grid dimensions along the horizontal axis, outermost first (default:
            the even ones).
        y_dims: Grid dimensions along the vertical axis, outermost first (default: the
            odd ones).

    Returns:
        ``image[row, col]`` with ``row = ravel_multi_index(cell[y_dims])`` and ``col =
        ravel_multi_index(cell[x_dims])``.
    """
    values = np.asarray(values)
    x, y = _split_dims(values.ndim, x_dims, y_dims)
    rows = int(np.prod([values.shape[d] for d in y]))
    cols = int(np.prod([values.shape[d] for d in x]))
    return np.transpose(values, y + x).reshape(rows, cols)


def nested_position(cell: Sequence[int], shape: Sequence[int], *,
                    x_dims: Sequence[int] | None = None,
                    y_dims: Sequence[int] | None = None) -> tuple[int, int]:
    """``(row, col)`` of a grid cell in :func:`nested_grid`'s image."""
    x, y = _split_dims(len(shape), x_dims, y_dims)
    cell = [int(c) for c in cell]
    row = int(np.ravel_multi_index([cell[d] for d in y], [shape[d] for d in y]))
    col = int(np.ravel_multi_index([cell[d] for d in x], [shape[d] for d in x]))
    return row, col


def plot_map_heatmap(source: object, path: str | Path, *, labels: Sequence[str] | None = None,
                     x_dims: Sequence[int] | None = None, y_dims: Sequence[int] | None = None,
                     title: str = "", vmin: float | None = None, vmax: float | None = None,
                     cmap: str = "viridis") -> Path:
    """Draws a map's performance as a nested 2-D heatmap.

    Args:
        source: A :class:`~mmprl_rl.archive.GridArchive` (its ``performance_grid()`` and
            descriptor labels are used) or a grid-shaped array (NaN = empty).
        path: Output image.
        labels: Name of each descriptor entry (default: the archive's descriptor labels,
            else ``b0, b1, ...``).
        x_dims: See :func:`nested_grid`.
        y_dims: See :func:`nested_grid`.
        title: Figure title (default for an archive: elites and coverage).
        vmin: Lower end of the colour range (default: the map's minimum).
        vmax: Upper end of the colour range (default: the map's maximum).
        cmap: Matplotlib colour map.
    """
    if hasattr(source, "performance_grid"):
        values = np.asarray(source.performance_grid(), dtype=np.float64)
        space = source.descriptor_space
        labels = labels or (tuple(space.labels) or None)
        if not title:
            s = source.stats
            title = (f"{source.domain}: {s.num_elites} elites ({100 * s.coverage:.1f}%), "
                     f"best {s.obj_max if s.obj_max is not None else float('nan'):.2f} m")
    else:
        values = np.asarray(source, dtype=np.float64)
    if values.ndim < 2:
        raise ValueError(f"a heatmap needs a grid of >= 2 dimensions, got shape {values.shape}")
    labels = list(labels) if labels else [f"b{i}" for i in range(values.ndim)]
    if len(labels) != values.ndim:
        raise ValueError(f"{values.ndim} grid dimensions need {values.ndim} labels, got "
                         f"{len(labels)}")
    x, y = _split_dims(values.ndim, x_dims, y_dims)
    image = nested_grid(values, x_dims=x, y_dims=y)
    fig, ax = plt.subplots(figsize=(7.2, 6.4))
    colours = plt.get_cmap(cmap).with_extremes(bad="white")
    mesh = ax.imshow(np.ma.masked_invalid(image), origin="lower", cmap=colours, vmin=vmin,
                     vmax=vmax, interpolation="nearest", aspect="equal")
    for dims, draw in ((x, ax.axvline), (y, ax.axhline)):
        sizes = [values.shape[d] for d in dims]
        total = int(np.prod(sizes))
        for level, width in ((1, 1.2), (2, 0.4)):
            if level >= len(sizes):
                continue
            block = int(np.prod(sizes[level:]))
            for k in range(block, total, block):
                if level == 2 and k % int(np.prod(sizes[1:])) == 0:
                    continue
                draw(k - 0.5, color="0.3", linewidth=width)
    ax.set_xlabel("across: " + " > ".join(labels[d] for d in x) + "  (outer > inner)")
    ax.set_ylabel("up: " + " > ".join(labels[d] for d in y) + "  (outer > inner)")
    for dims, set_ticks in ((x, ax.set_xticks), (y, ax.set_yticks)):
        outer = values.shape[dims[0]]
        block = int(np.prod([values.shape[d] for d in dims[1:]]))
        set_ticks([block * (k + 0.5) - 0.5 for k in range(outer)],
                  [str(k) for k in range(outer)])
    fig.colorbar(mesh, ax=ax, shrink=0.8, label="performance (m)")
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)
