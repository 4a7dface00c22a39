"""Atomic writes and run directories: a crash mid-save never leaves a half-written file.

Shared by the long runs (MMPRL map creation, MAP-Elites): atomic files, checkpoint
directories behind an atomically replaced ``latest.json`` pointer, and ``metrics.csv``
rows that a resumed run truncates to its checkpoint.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

__all__ = ["append_metrics_row", "atomic_torch_save", "atomic_write_json", "latest_checkpoint",
           "truncate_metrics", "write_checkpoint_dir"]


def _atomic_write(path: Path, write) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)  # atomic on POSIX: the old file or the new, never half
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary sibling, fsync, then rename over ``path``."""
    _atomic_write(Path(path), lambda handle: torch.save(obj, handle))


def atomic_write_json(obj: Any, path: str | os.PathLike) -> None:
    """Writes JSON atomically (write-then-rename)."""
    data = json.dumps(obj, indent=2, sort_keys=True).encode()
    _atomic_write(Path(path), lambda handle: handle.write(data))


def append_metrics_row(path: str | os.PathLike, row: Mapping[str, Any],
                       fieldnames: Sequence[str]) -> None:
    """Appends one row to a metrics CSV, writing the header when the file is new."""
    path = Path(path)
    new = not path.exists()
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(fieldnames))
        if new:
            writer.writeheader()
        writer.writerow(row)


def truncate_metrics(path: str | os.PathLike, *, last_round: int,
                     fieldnames: Sequence[str]) -> None:
    """Drops the rows after ``last_round`` (a resumed run logs them again, identically)."""
    path = Path(path)
    if not path.exists():
        return
    with open(path, newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if int(r["round"]) <= last_round]
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(fieldnames))
        writer.writeheader()
        writer.writerows(rows)


def latest_checkpoint(root: str | os.PathLike) -> Path | None:
    """The checkpoint directory ``root/latest.json`` points to, or None."""
    pointer = Path(root) / "latest.json"
    if not pointer.exists():
        return None
    return Path(root) / json.loads(pointer.read_text())["dir"]


def write_checkpoint_dir(root: str | os.PathLike, name: str, fill: Callable[[Path], None],
                         info: Mapping[str, Any]) -> Path:
    """Writes checkpoint ``root/name`` and only then points ``root/latest.json`` to it.

    ``fill(directory)`` writes the checkpoint's files. The pointer is replaced atomically
    after it returns and the previous checkpoint is deleted after that, so a crash at any
    moment leaves a complete checkpoint in force.
    """
    root = Path(root)
    target = root / name
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    fill(target)
    previous = latest_checkpoint(root)
    atomic_write_json({**info, "dir": name}, root / "latest.json")
    if previous is not None and previous != target:
        shutil.rmtree(previous, ignore_errors=True)
    return target
