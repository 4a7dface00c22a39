"""Export of a map's elites for a real robot: plain model files and a JSON description.

After map creation the robot needs only the actor of one cell (paper Sec. II-B: M-BOA
picks a cell of the map, the robot runs its policy). The robot-side computer runs
neither TorchRL nor MuJoCo, so an elite is exported as

* ``actor.pt2``: a :func:`torch.export.export` program saved with
  :func:`torch.export.save`; loads with ``torch.export.load(path).module()`` and plain
  PyTorch (no TorchRL, no tensordict, no mmprl_rl);
* ``actor.onnx``: the same graph through :func:`torch.onnx.export` (the dynamo exporter),
  for ONNX Runtime in any language (C, C++, Python, ...);
* ``policy.json``: what a runner needs besides the weights: the domain, cell, descriptor
  (raw and cell values, with the domain's labels), stored distance, provenance, the
  observation's size and named slices, the action's size, bounds and names, the control
  period, the episode length, the network sizes, the map's path and fingerprint, and the
  largest difference each file showed against the in-library actor at export.

Both model files map ``observation`` (float32, shape ``[batch, obs_dim]``) to ``action``
(float32, ``[batch, action_dim]``, already in the action bounds). TorchScript
(``torch.jit.trace`` / ``torch.jit.load``) is not offered: torch 2.13 deprecates every
TorchScript entry point; a C++ robot uses the ONNX file through ONNX Runtime's C++ API.

Every export is written with :func:`mmprl_rl.checkpoint.atomic_write_dir` (a crash leaves
no half-written directory), checked by loading each file back and comparing it with the
in-library actor, and never replaces an existing directory unless ``overwrite=True``.
docs/real_robot.md describes the files and a runner.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import importlib.util
import io
import json
import logging
import os
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import nn

from mmprl_rl.archive import Elite, GridArchive
from mmprl_rl.checkpoint import atomic_write_dir, atomic_write_json, unknown_entries
from mmprl_rl.map_files import map_fingerprint, record_files
from mmprl_rl.networks import actor_from_params

__all__ = ["DEFAULT_FORMATS", "FORMATS", "ExportError", "cell_name", "export_actor",
           "export_best", "export_map", "not_an_export", "observation_layout",
           "parse_cell"]

FORMATS: dict[str, str] = {"torch_export": "actor.pt2", "onnx": "actor.onnx"}
"""Export format -> the file it writes in an export directory."""

DEFAULT_FORMATS: tuple[str, ...] = ("torch_export", "onnx")
"""The formats written when none are given."""

POLICY_FILE = "policy.json"
"""The description written beside the model files."""

INDEX_FILE = "index.json"
""":func:`export_map`'s table of the exported cells."""

EXPORT_FORMAT_VERSION = 1
"""Version of the layout of ``policy.json`` and ``index.json``."""

CHECK_TOLERANCE = 1e-5
"""Largest absolute action difference a reloaded file may show against the in-library
actor at export (measured differences are about 1e-7; see docs/real_robot.md)."""

_CHECK_BATCH = 64
_ONNX_PACKAGES = ("onnx", "onnxscript", "onnxruntime")


class ExportError(ValueError):
    """An export that cannot be made as asked (bad cell, existing directory, missing
    package, a file that does not reproduce the actor); the message is one line."""


# -- cells ----------------------------------------------------------------------------------

def cell_name(cell: Sequence[int]) -> str:
    """The directory name of a cell: its coordinates joined by ``_`` (``"1_2_3_0_4_1"``)."""
    return "_".join(str(int(c)) for c in cell)


def parse_cell(text: str) -> tuple[int, ...]:
    """Grid coordinates from ``"1,2,3,0,4,1"`` (commas or underscores, spaces allowed).

    Raises:
        ExportError: ``text`` is not a list of integers.
    """
    parts = [p.strip() for p in text.replace("_", ",").split(",")]
    try:
        return tuple(int(p) for p in parts)
    except ValueError:
        raise ExportError(f"cell {text!r} is not a list of integers such as "
                          f"'1,2,3,0,4,1'") from None


def _elite(archive: GridArchive, cell: Sequence[int]) -> Elite:
    coords = np.asarray(cell)
    if coords.ndim != 1 or not np.issubdtype(coords.dtype, np.integer):
        raise ExportError(f"a cell is {len(archive.grid_shape)} integer grid coordinates, "
                          f"got {cell!r}")
    coords = tuple(int(c) for c in coords)
    if len(coords) != len(archive.grid_shape):
        raise ExportError(f"cell {coords} has {len(coords)} coordinates, the grid "
                          f"{archive.grid_shape} needs {len(archive.grid_shape)}")
    if any(not 0 <= c < n for c, n in zip(coords, archive.grid_shape, strict=True)):
        raise ExportError(f"cell {coords} is outside the grid {archive.grid_shape} "
                          f"(coordinates from 0 to bins - 1)")
    if coords not in archive:
        best = f"; the best is in cell {archive.best(with_snapshot=False).cell}" \
            if not archive.empty else ""
        raise ExportError(f"cell {coords} is empty: the map has no elite there "
                          f"({len(archive)} elites{best})")
    return archive.elite(coords)


# -- the domain's facts ---------------------------------------------------------------------

def _slices(entries: Sequence[tuple]) -> list[dict[str, Any]]:
    out, start = [], 0
    for name, size, meaning, *clip in entries:
        out.append({"name": name, "start": start, "stop": start + size, "meaning": meaning,
                    "clip": list(clip[0]) if clip else None})
        start += size
    return out


def observation_layout(domain: str) -> list[dict[str, Any]]:
    """Named slices ``{"name", "start", "stop", "meaning", "clip"}`` of a domain's
    observation.

    ``clip`` is ``[low, high]`` where the domain clips that slice before the actor sees
    it (a runner must clip the same way), else ``None``. Walker2D (docs/walker2d.md):
    ``qpos[1:]`` then ``clip(qvel, -10, 10)``. Hexapod (docs/hexapod.md, "Observation"):
    height, quaternion, joint angles, contacts, grid, none clipped. A user's domain may
    define ``OBSERVATION_LAYOUT`` (a list of such dicts, ``clip`` optional); otherwise the
    layout is one slice ``observation``.
    """
    from domains.common import load_domain

    module = load_domain(domain)
    size = _observation_size(module)
    own = getattr(module, "OBSERVATION_LAYOUT", None)
    if own is not None:
        layout = [{"clip": None, **item} for item in own]
    elif domain == "walker2d":
        joints = len(module.ACTUATORS)
        clip = (-module.VELOCITY_CLIP, module.VELOCITY_CLIP)
        layout = _slices([
            ("torso_z", 1, "torso height qpos[1] (m)"),
            ("torso_angle", 1, "torso pitch qpos[2] (rad)"),
            ("joint_angles", joints, f"angles of {', '.join(module.ACTUATORS)} (rad)"),
            ("root_velocities", 3, "qvel of rootx, rootz, rooty (m/s, m/s, rad/s), "
                                   "clipped to [-10, 10]", clip),
            ("joint_velocities", joints, "qvel of the joints in action order (rad/s), "
                                         "clipped to [-10, 10]", clip)])
    elif domain == "hexapod":
        from domains.hexapod import model as hexapod_model

        joints = 3 * hexapod_model.NUM_LEGS
        grid = len(module.GRID_X) * len(module.GRID_Y)
        layout = _slices([
            ("body_height", 1, "body centre above the terrain under it (m)"),
            ("body_quaternion", 4, "body orientation (w, x, y, z), world frame"),
            ("joint_angles", joints, "the joint angles in action order (rad)"),
            ("leg_contacts", hexapod_model.NUM_LEGS,
             "1.0 when a link of leg i touches the terrain, else 0.0"),
            ("grid_heights", grid, "body centre z minus terrain height at the 4 x 3 grid "
                                   "points, x-major (m)")])
    else:
        layout = _slices([("observation", size, "not documented by the domain")])
    if layout and layout[-1]["stop"] != size:
        raise ExportError(f"the observation layout of domain {domain!r} covers "
                          f"{layout[-1]['stop']} entries, its observation has {size}")
    return layout


def _observation_size(module: ModuleType) -> int:
    return int(getattr(module, "OBSERVATION_SIZE", module.NETWORK["obs_dim"]))


def _action_names(domain: str, action_dim: int) -> list[str]:
    """The actuators in action order: the hexapod's joint names, else the domain's
    ``ACTUATORS`` (a user's domain too), else ``action_<i>``."""
    from domains.common import load_domain

    if domain == "hexapod":
        from domains.hexapod.model import joint_names

        names = list(joint_names())
    else:
        names = [str(n) for n in getattr(load_domain(domain), "ACTUATORS", ())]
    return names if len(names) == action_dim else [f"action_{i}" for i in range(action_dim)]


def _action_meaning(domain: str) -> str:
    """What an action's numbers command: the domain's ``ACTION_MEANING`` or ours."""
    from domains.common import load_domain

    return str(getattr(load_domain(domain), "ACTION_MEANING", _ACTION_MEANING.get(domain, "")))


_ACTION_MEANING = {
    "walker2d": "motor commands, gear 100 (N m = 100 x command)",
    "hexapod": "position-servo targets (rad), leg 0 coxa, femur, tibia, leg 1, ...",
}


# -- the map --------------------------------------------------------------------------------

@contextlib.contextmanager
def _opened(archive: GridArchive | str | os.PathLike, map_path: str | os.PathLike | None
            ) -> Iterator[tuple[GridArchive, Path | None]]:
    """The archive (loaded when given as a path, closed after) and its map's path."""
    if isinstance(archive, GridArchive):
        yield archive, Path(map_path) if map_path is not None else None
        return
    if map_path is not None:
        raise TypeError("map_path is only for an archive object; a path is its own map_path")
    path = Path(archive)
    loaded = GridArchive.load(path, storage="memmap")  # maps the files, copies nothing
    try:
        yield loaded, path
    finally:
        loaded.close()


def _map_record(archive: GridArchive, map_path: Path | None) -> dict[str, Any]:
    if map_path is None:
        return {"path": None, "fingerprint": None}
    fingerprint = map_fingerprint(map_path)
    meta = json.loads(record_files(map_path)[-2].read_text())
    saved = (meta.get("domain"), meta.get("num_elites"), meta.get("map_updates"))
    held = (archive.domain, len(archive), archive.map_updates)
    if saved != held:
        raise ExportError(f"the archive (domain, elites, map updates) {held} differs from "
                          f"the map saved at {str(map_path)!r} {saved}: save it first, or "
                          f"export from the saved map")
    return {"path": str(Path(map_path).resolve()), "fingerprint": fingerprint}


# -- formats --------------------------------------------------------------------------------

def _check_formats(formats: Sequence[str]) -> tuple[str, ...]:
    if isinstance(formats, str):
        formats = (formats,)
    chosen = tuple(dict.fromkeys(formats))
    unknown = [f for f in chosen if f not in FORMATS]
    if unknown or not chosen:
        raise ExportError(f"unknown export format(s) {unknown or list(formats)}: choose from "
                          f"{sorted(FORMATS)}")
    if "onnx" in chosen:
        missing = [name for name in _ONNX_PACKAGES if importlib.util.find_spec(name) is None]
        if missing:
            raise ExportError(f"the onnx format needs {', '.join(_ONNX_PACKAGES)} (missing: "
                              f"{', '.join(missing)}): pip install 'mmprl-rl[export]', or "
                              f"leave onnx out of the formats")
    return chosen


def _example(config_obs_dim: int) -> torch.Tensor:
    return torch.zeros(2, config_obs_dim)  # batch 2: a batch of 1 would be specialised


def _dynamic() -> dict[str, dict[int, Any]]:
    return {"observation": {0: torch.export.Dim("batch")}}


@contextlib.contextmanager
def _quiet_onnx() -> Iterator[None]:
    # torch 2.13's exporter logs a line per optional torchvision operator it skips, and
    # its own pytree code warns of its own deprecated LeafSpec: neither is the caller's.
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)",
                                    category=FutureWarning)
            yield
    finally:
        logger.setLevel(level)


def _write_file(path: Path, data: bytes | memoryview) -> None:
    """Writes ``data`` to ``path`` with Python's file object, so that a full disk is an
    ``OSError`` (``ENOSPC``) and nothing else."""
    with open(path, "wb") as handle:
        handle.write(data)


def _write_torch_export(net: nn.Module, obs_dim: int, path: Path) -> None:
    """``torch.export.save`` of the actor's program, serialised in memory first.

    torch's zip writer, given a path, writes the archive's end in its C++ destructor: on a
    full disk that throws from the destructor and aborts the interpreter (``c10::Error``,
    exit status 134, no Python exception to catch). Serialised into a buffer it never
    touches the disk; the bytes are then written by :func:`_write_file`.
    """
    program = torch.export.export(net, (_example(obs_dim),), dynamic_shapes=_dynamic())
    buffer = io.BytesIO()
    torch.export.save(program, buffer)
    _write_file(path, buffer.getbuffer())


def _write_onnx(net: nn.Module, obs_dim: int, path: Path) -> None:
    with _quiet_onnx():
        torch.onnx.export(net, (_example(obs_dim),), path, dynamo=True,
                          input_names=["observation"], output_names=["action"],
                          dynamic_shapes=_dynamic(), external_data=False, verbose=False)


def _run_torch_export(path: Path, obs: np.ndarray) -> np.ndarray:
    module = torch.export.load(path).module()
    with torch.no_grad():
        return module(torch.from_numpy(obs)).numpy()


def _run_onnx(path: Path, obs: np.ndarray) -> np.ndarray:
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(["action"], {"observation": obs})[0]


_WRITERS = {"torch_export": _write_torch_export, "onnx": _write_onnx}
_RUNNERS = {"torch_export": _run_torch_export, "onnx": _run_onnx}


def _versions(formats: Sequence[str]) -> dict[str, str]:
    names = ["torch"] + ([*_ONNX_PACKAGES] if "onnx" in formats else [])
    out = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


def _sha256(path: Path) -> str:
    return f"sha256:{hashlib.sha256(path.read_bytes()).hexdigest()}"


# -- one elite ------------------------------------------------------------------------------

def _policy_record(archive: GridArchive, elite: Elite, map_record: Mapping[str, Any]
                   ) -> dict[str, Any]:
    from domains.common import load_domain

    try:
        module = load_domain(archive.domain)
    except ValueError as err:
        raise ExportError(f"cannot describe the map's domain: {err}") from None
    config = archive.network_config
    space = archive.descriptor_space
    labels = list(space.labels) or [f"descriptor_{i}" for i in range(space.ndim)]
    period = getattr(module, "CONTROL_TIMESTEP", None)
    steps = int(module.EPISODE_STEPS)
    return {
        "format_version": EXPORT_FORMAT_VERSION,
        "domain": archive.domain,
        "cell": list(elite.cell),
        "cell_index": elite.index,
        "descriptor": {
            "labels": labels,
            "raw": [float(v) for v in elite.raw_descriptor],
            "cell_value": [float(v) for v in space.value(np.asarray(elite.cell))],
            "space": space.to_dict(),
        },
        "distance": elite.performance,
        "provenance": {"agent_id": elite.agent_id, "iteration": elite.iteration,
                       "map_update": elite.map_update, "wall_time": elite.wall_time},
        "observation": {"size": config.obs_dim, "dtype": "float32",
                        "layout": observation_layout(archive.domain),
                        "normalisation": "none"},
        "action": {"size": config.action_dim, "dtype": "float32",
                   "low": config.action_low, "high": config.action_high,
                   "names": _action_names(archive.domain, config.action_dim),
                   "meaning": _action_meaning(archive.domain)},
        "control_period_s": None if period is None else float(period),
        "episode_steps": steps,
        "episode_s": None if period is None else float(period) * steps,
        "network": {**config.to_dict(), "actor": "ReLU MLP, tanh output scaled to "
                                                 "[action_low, action_high]"},
        "map": dict(map_record),
    }


def _fill(directory: Path, archive: GridArchive, elite: Elite, formats: Sequence[str],
          map_record: Mapping[str, Any], seed: int) -> dict[str, Any]:
    """Writes the model files and policy.json of ``elite`` into ``directory``."""
    assert elite.snapshot is not None
    config = archive.network_config
    net = actor_from_params(config, elite.snapshot["actor"]).module
    generator = np.random.default_rng(seed)
    obs = generator.standard_normal((_CHECK_BATCH, config.obs_dim)).astype(np.float32)
    with torch.no_grad():
        expected = net(torch.from_numpy(obs)).numpy()
    files, checks = {}, {}
    for fmt in formats:
        path = directory / FORMATS[fmt]
        _WRITERS[fmt](net, config.obs_dim, path)
        got = _RUNNERS[fmt](path, obs)
        diff = float(np.max(np.abs(got - expected))) if got.shape == expected.shape \
            else float("inf")
        if not diff <= CHECK_TOLERANCE:
            raise ExportError(f"the exported {fmt} file of cell {elite.cell} differs from the "
                              f"actor by {diff:.3g} (> {CHECK_TOLERANCE}) on random "
                              f"observations; nothing was written")
        files[fmt] = {"file": path.name, "sha256": _sha256(path)}
        if fmt == "onnx":
            import onnx

            files[fmt]["opset"] = max(o.version for o in onnx.load(path).opset_import
                                      if o.domain in ("", "ai.onnx"))
        checks[fmt] = diff
    record = _policy_record(archive, elite, map_record)
    record.update({
        "files": files,
        "inputs": {"observation": ["batch", config.obs_dim]},
        "outputs": {"action": ["batch", config.action_dim]},
        "export_check": {"observations": _CHECK_BATCH, "max_abs_diff": checks,
                         "tolerance": CHECK_TOLERANCE},
        "versions": _versions(formats),
    })
    atomic_write_json(record, directory / POLICY_FILE)
    return record


def _refuse_existing(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"{out_dir} is a file, not an export directory")
    if not overwrite and out_dir.is_dir() and any(out_dir.iterdir()):
        raise ExportError(f"{out_dir} already exists and is not empty: choose another "
                          f"directory, or pass overwrite=True (--overwrite) to replace it")


def not_an_export(out_dir: str | os.PathLike) -> list[str]:
    """The entries of ``out_dir`` that no export writes (sorted names,
    :func:`~mmprl_rl.checkpoint.unknown_entries`): what replacing an earlier export
    there would delete."""
    if not Path(out_dir).is_dir():
        return []
    return unknown_entries(out_dir, {POLICY_FILE, *FORMATS.values()})


def _paths(out_dir: Path, formats: Sequence[str]) -> dict[str, Path]:
    return {**{fmt: out_dir / FORMATS[fmt] for fmt in formats}, "policy": out_dir / POLICY_FILE}


def export_actor(archive: GridArchive | str | os.PathLike, cell: Sequence[int],
                 out_dir: str | os.PathLike, *, formats: Sequence[str] = DEFAULT_FORMATS,
                 overwrite: bool = False, map_path: str | os.PathLike | None = None
                 ) -> dict[str, Path]:
    """Exports the actor of one cell into the directory ``out_dir``.

    Writes one model file per format (:data:`FORMATS`) and ``policy.json``, through
    :func:`mmprl_rl.checkpoint.atomic_write_dir`. Each file is loaded back (torch.export,
    ONNX Runtime) and must give the in-library actor's actions within
    :data:`CHECK_TOLERANCE` on 64 random observations; the measured differences are
    recorded in ``policy.json`` (``export_check``).

    Args:
        archive: A :class:`~mmprl_rl.archive.GridArchive`, or the path of a saved map
            (loaded memory-mapped and closed after; its path is recorded).
        cell: Grid coordinates of the elite, e.g. ``(1, 2, 3, 0, 4, 1)``.
        out_dir: The export directory (created; a non-empty one is refused unless
            ``overwrite``).
        formats: Any of ``"torch_export"`` (``actor.pt2``) and ``"onnx"``
            (``actor.onnx``; needs the ``export`` extra: onnx, onnxscript, onnxruntime).
        overwrite: Replace an existing ``out_dir`` (atomically).
        map_path: For an archive object: the directory it was saved to, recorded with its
            :func:`map_fingerprint` (checked to hold the same domain, number of elites
            and map updates). None: the export records no map path.

    Returns:
        ``{format: model file, "policy": policy.json}``, paths inside ``out_dir``.

    Raises:
        ExportError: an unknown format, a missing ONNX package, a cell outside the grid
            or empty, an existing ``out_dir``, an archive that differs from
            ``map_path``, or a file that does not reproduce the actor. Nothing is
            written then.
        FileNotFoundError, ArchiveFormatError: ``archive`` is a path without a readable
            map.
    """
    chosen = _check_formats(formats)
    out = Path(out_dir)
    _refuse_existing(out, overwrite)
    with _opened(archive, map_path) as (grid, path):
        elite = _elite(grid, cell)
        record = _map_record(grid, path)
        atomic_write_dir(out, lambda d: _fill(d, grid, elite, chosen, record, elite.index))
    return _paths(out, chosen)


def export_best(archive: GridArchive | str | os.PathLike, out_dir: str | os.PathLike, *,
                formats: Sequence[str] = DEFAULT_FORMATS, overwrite: bool = False,
                map_path: str | os.PathLike | None = None) -> dict[str, Path]:
    """:func:`export_actor` of the elite of highest distance (:meth:`GridArchive.best`).

    Raises:
        ExportError: the map is empty, or as :func:`export_actor`.
    """
    with _opened(archive, map_path) as (grid, path):
        if grid.empty:
            raise ExportError("the map is empty: it has no best elite to export")
        return export_actor(grid, grid.best(with_snapshot=False).cell, out_dir,
                            formats=formats, overwrite=overwrite, map_path=path)


def export_map(archive: GridArchive | str | os.PathLike, out_dir: str | os.PathLike, *,
               formats: Sequence[str] = DEFAULT_FORMATS, overwrite: bool = False,
               map_path: str | os.PathLike | None = None) -> dict[tuple[int, ...], Path]:
    """Exports every elite: ``out_dir/cells/<i_j_k...>/`` (as :func:`export_actor`) and
    ``out_dir/index.json``.

    ``index.json`` holds the domain, the map's path and fingerprint, the formats, the best
    cell and ``cells``: ``{"<i_j_k...>": {"cell", "dir", "distance", "raw_descriptor",
    "cell_value"}}``, so a runner finds a cell's directory by its coordinates (M-BOA's
    choice, paper Sec. II-B-2). The whole ``out_dir`` is written atomically (one swap).

    Returns:
        ``{cell: its export directory}`` for every elite, in slot order.

    Raises:
        ExportError: the map is empty, or as :func:`export_actor`.
    """
    chosen = _check_formats(formats)
    out = Path(out_dir)
    _refuse_existing(out, overwrite)
    with _opened(archive, map_path) as (grid, path):
        if grid.empty:
            raise ExportError("the map is empty: there is no elite to export")
        record = _map_record(grid, path)
        space = grid.descriptor_space
        cells = [tuple(int(c) for c in row) for row in grid.as_columns()["cell"]]

        def fill(directory: Path) -> None:
            table = {}
            for cell in cells:
                elite = grid.elite(cell)
                name = cell_name(cell)
                target = directory / "cells" / name
                target.mkdir(parents=True)
                _fill(target, grid, elite, chosen, record, elite.index)
                table[name] = {"cell": list(cell), "dir": f"cells/{name}",
                               "distance": elite.performance,
                               "raw_descriptor": [float(v) for v in elite.raw_descriptor],
                               "cell_value": [float(v) for v in space.value(np.asarray(cell))]}
            atomic_write_json({"format_version": EXPORT_FORMAT_VERSION, "domain": grid.domain,
                               "map": record, "formats": list(chosen),
                               "files": {fmt: FORMATS[fmt] for fmt in chosen},
                               "descriptor_labels": list(space.labels),
                               "best": list(grid.best(with_snapshot=False).cell),
                               "cells": table}, directory / INDEX_FILE)

        atomic_write_dir(out, fill)
    return {cell: out / "cells" / cell_name(cell) for cell in cells}
