"""The run directory's records: its file names, CSV schemas, writers, readers and resume.

:class:`~mmprl_rl.qd.QDLoop` writes a run directory (:mod:`mmprl_rl.map_files` is the
same for a saved map)::

    <out>/
      config.json               the run's configuration (CONFIG_FILE)
      metrics.csv               a row per logged round (METRICS_FILE, METRIC_FIELDS)
      candidates.csv            every candidate offered (CANDIDATES_FILE, CANDIDATE_FIELDS)
      reevaluation.csv          the best elites re-run (REEVALUATION_FILE, ...)
      reevaluation_cells.csv    per elite of those rows (REEVALUATION_CELLS_FILE, ...)
      logs/torchrl/scalars/     TorchRL's CSV logger (LOGS_DIR)
      logs/tb/                  TensorBoard event files
      checkpoints/              the checkpoints (CHECKPOINTS_DIR)
      map/                      the final map

:class:`RunRecords` writes the CSV files and the loggers and, when a run starts,
clears what a killed attempt logged after the checkpoint it starts from, so no round or
step appears twice (docs/failures.md); :func:`read_csv` and :func:`read_run` read them
back (the plots, the map report and the baseline comparison).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import shutil
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mmprl_rl.checkpoint import (
    LOCK_NAME,
    append_metrics_row,
    append_metrics_rows,
    atomic_write_file,
    atomic_write_json,
    remove_debris,
    truncate_metrics,
    unknown_entries,
)
from mmprl_rl.config import ConfigError

__all__ = ["CANDIDATES_FILE", "CANDIDATE_FIELDS", "CHECKPOINTS_DIR", "CONFIG_FILE",
           "LOGS_DIR", "METRICS_FILE", "METRIC_FIELDS", "REEVALUATION_CELLS_FILE",
           "REEVALUATION_CELL_FIELDS", "REEVALUATION_FIELDS", "REEVALUATION_FILE",
           "RoundReport", "RunRecords", "candidate_rows", "foreign_entries", "read_config",
           "read_csv", "read_run", "reevaluation_rows"]

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
REEVALUATION_FILE = "reevaluation.csv"
REEVALUATION_CELLS_FILE = "reevaluation_cells.csv"
CANDIDATES_FILE = "candidates.csv"
LOGS_DIR = "logs"
CHECKPOINTS_DIR = "checkpoints"
_CSV_LOGGER = "torchrl"  # logs/torchrl/scalars/<name>.csv: TorchRL's CSVLogger
_TENSORBOARD = "tb"  # logs/tb/: TensorBoard's event files

METRIC_FIELDS = ("round", "iteration", "map_updates", "env_steps", "wall_time", "num_elites",
                 "coverage", "qd_score", "obj_max", "obj_mean", "obj_std", "obj_p25",
                 "obj_p50", "obj_p75", "round_best", "added", "switched")
"""Columns of ``metrics.csv``: ``iteration`` is the emitter's (MMPRL: the agents'
iteration; MAP-Elites: policies generated so far), ``switched`` the round's candidates
that descend from an elite drawn from the map, ``added`` those that entered the map."""

REEVALUATION_FIELDS = ("round", "map_updates", "env_steps", "wall_time", "num_elites",
                       "stored_best", "best_median", "mean_of_medians", "mean_of_means",
                       "top", "episodes", "seconds")
"""Columns of ``reevaluation.csv``: the map's ``top`` best elites re-run for ``episodes``
fresh episodes each (:class:`~mmprl_rl.sim.reevaluation.Reevaluation`); ``wall_time`` is the
run's (re-evaluation excluded), ``seconds`` what the re-evaluation took."""

REEVALUATION_CELL_FIELDS = ("round", "map_updates", "cell", "stored", "median", "mean",
                            "episodes")
"""Columns of ``reevaluation_cells.csv``: one row per elite of a ``reevaluation.csv`` row
(same ``round`` and ``map_updates``), by stored distance descending; ``cell`` is its grid
coordinates joined by spaces (``"0 3 1 4 2 0"``), ``stored`` its stored distance then,
``median`` and ``mean`` over its ``episodes`` fresh episodes
(:class:`~mmprl_rl.sim.reevaluation.Reevaluation`)."""

CANDIDATE_FIELDS = ("round", "map_update", "agent_id", "iteration", "performance",
                    "episode_return", "status", "cell", "raw_descriptor")
"""Columns of ``candidates.csv``: one row per candidate offered to the map, in the order
offered; ``status`` is its :class:`~mmprl_rl.archive.AddStatus` (0 not added, 1 improved
a cell, 2 filled a new one), ``cell`` its grid coordinates and ``raw_descriptor`` its
unquantised descriptor, each joined by spaces. The evidence for descriptor bounds (what
the candidates reach, not only the elites that survive) and per-agent learning curves."""

_SCHEMAS = ((METRICS_FILE, METRIC_FIELDS), (REEVALUATION_FILE, REEVALUATION_FIELDS),
            (REEVALUATION_CELLS_FILE, REEVALUATION_CELL_FIELDS),
            (CANDIDATES_FILE, CANDIDATE_FIELDS))


def read_config(out_dir: str | Path) -> Any:
    """The :class:`~mmprl_rl.qd.RunConfig` of ``out_dir/config.json``.

    Raises:
        ConfigError: If the file is no JSON or no run configuration (one line naming it).
    """
    from mmprl_rl.qd.config import RunConfig

    path = Path(out_dir) / CONFIG_FILE
    try:
        data = json.loads(path.read_text())
    except ValueError as err:  # JSONDecodeError, a bad encoding
        raise ConfigError(f"{path} is not valid JSON ({err}): restore it, or start the run "
                          f"again in a new --out") from None
    return RunConfig.from_dict(data)


def foreign_entries(out_dir: str | Path) -> list[str]:
    """What in ``out_dir`` a run did not write (sorted relative paths, ``logs/`` looked
    into; :func:`~mmprl_rl.checkpoint.unknown_entries`): files and folders a new run
    there must not overwrite or delete. A ``config.json`` that is no run's configuration
    (:func:`read_config` refuses it) is one of them."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        return []
    ours = {CONFIG_FILE, LOGS_DIR, CHECKPOINTS_DIR, "map", "recipe.json", LOCK_NAME,
            *(name for name, _ in _SCHEMAS)}
    found = unknown_entries(out_dir, ours)
    logs = out_dir / LOGS_DIR
    if logs.is_dir():
        found += [f"{LOGS_DIR}/{name}"
                  for name in unknown_entries(logs, (_CSV_LOGGER, _TENSORBOARD))]
    elif logs.exists():
        found.append(LOGS_DIR)
    if (out_dir / CONFIG_FILE).is_file():
        try:
            read_config(out_dir)
        except ConfigError:  # no JSON, or no run's configuration: a user's file
            found.append(CONFIG_FILE)
    return sorted(found)


@dataclass(frozen=True)
class RoundReport:
    """What one round did (passed to the progress callback)."""

    round: int
    iteration: int
    map_updates: int
    env_steps: int
    num_elites: int
    added: int
    switched: int
    round_best: float


def _cell_text(cell: Sequence[Any]) -> str:
    return " ".join(str(int(c)) for c in cell)


def candidate_rows(candidates: Any, result: Any, *, round_: int, first_update: int,
                   grid_shape: Sequence[int]) -> list[dict[str, Any]]:
    """``candidates.csv`` rows (:data:`CANDIDATE_FIELDS`) of a round's candidates and the
    map's :class:`~mmprl_rl.archive.AddResult`; ``first_update`` is the map update count
    before the round."""
    cells = np.stack(np.unravel_index(np.asarray(result.cell, np.int64), tuple(grid_shape)),
                     axis=-1)
    return [{"round": round_, "map_update": first_update + i + 1,
             "agent_id": int(candidates.agent_id[i]),
             "iteration": int(candidates.iteration[i]),
             "performance": float(candidates.performance[i]),
             "episode_return": float(candidates.episode_return[i]),
             "status": int(result.status[i]),
             "cell": _cell_text(cells[i]),
             "raw_descriptor": " ".join(f"{float(v):.6g}" for v in candidates.raw_descriptor[i])}
            for i in range(len(candidates))]


def reevaluation_rows(fresh: Any, *, round_: int, map_updates: int, env_steps: int,
                      wall_time: float, num_elites: int, seconds: float
                      ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The ``reevaluation.csv`` row and the ``reevaluation_cells.csv`` rows of a
    :class:`~mmprl_rl.sim.reevaluation.Reevaluation`."""
    summary = fresh.summary()
    row = {"round": round_, "map_updates": map_updates, "env_steps": env_steps,
           "wall_time": round(wall_time, 3), "num_elites": num_elites,
           "stored_best": summary["stored_best"], "best_median": summary["best_median"],
           "mean_of_medians": summary["mean_of_medians"],
           "mean_of_means": summary["mean_of_means"], "top": summary["top"],
           "episodes": summary["episodes"], "seconds": round(seconds, 3)}
    cells = [{"round": round_, "map_updates": map_updates, "cell": _cell_text(cell),
              "stored": float(stored), "median": float(median), "mean": float(mean),
              "episodes": int(fresh.distances.shape[1])}
             for cell, stored, median, mean in zip(fresh.cells, fresh.stored, fresh.medians,
                                                   fresh.means, strict=True)]
    return row, cells


class _TensorBoard:
    """TensorBoard's ``SummaryWriter`` on ``logs/tb`` with the loggers' ``log_scalar``.

    A resumed run's writer opens with ``purge_step``: its new event file starts with
    TensorBoard's purge marker, and when reading the directory TensorBoard drops the
    earlier files' events from that step on, so the steps logged after the checkpoint and
    before the kill appear once.
    """

    def __init__(self, log_dir: Path, *, purge_step: int | None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step)

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self.writer.add_scalar(name, value, global_step=step)


class RunRecords:
    """The records of a run directory ``out_dir`` (module docstring) for one writer.

    Args:
        out_dir: The run directory.
        tensorboard: Whether to log to TensorBoard as well as to TorchRL's CSV logger.
    """

    def __init__(self, out_dir: str | Path, *, tensorboard: bool = True) -> None:
        self.out_dir = Path(out_dir)
        self._tensorboard = tensorboard
        self._loggers: list[Any] | None = None
        self._purge_step: int | None = None  # TensorBoard drops earlier files' steps from it

    def start(self, *, round_: int, map_updates: int, config: Mapping[str, Any],
              last_reevaluation: dict[str, float] | None, log_every: int = 0
              ) -> dict[str, float] | None:
        """Clears killed writes' debris and what was logged after the loop's state
        (``round_``, ``map_updates``), and writes ``config.json``.

        Returns:
            The last ``reevaluation.csv`` row of ``round_`` on a resume (None without),
            else ``last_reevaluation``.
        """
        remove_debris(self.out_dir)
        remove_debris(self.out_dir / CHECKPOINTS_DIR)
        if round_ == 0:  # a fresh start: an attempt killed before its checkpoint
            for name, _ in _SCHEMAS:
                (self.out_dir / name).unlink(missing_ok=True)
            for logger in (_CSV_LOGGER, _TENSORBOARD):  # only the loggers' own folders:
                shutil.rmtree(self.out_dir / LOGS_DIR / logger, ignore_errors=True)
        elif self._loggers is None:  # a resume: this loop's first logged step is above
            self._purge_step = map_updates + 1
            for name, fields in _SCHEMAS:
                kept = truncate_metrics(self.out_dir / name, last_round=round_,
                                        fieldnames=fields)
                if name == METRICS_FILE and log_every:
                    _warn_missing_rows(self.out_dir / name, kept, round_, log_every)
            last_reevaluation = _last_row_of_round(self.out_dir / REEVALUATION_FILE, round_)
            _truncate_csv_logs(self.out_dir / LOGS_DIR / _CSV_LOGGER / "scalars",
                               last_step=map_updates)
        # else: this loop ran before and its records end where it stands
        # in the config's own order: the order of side_emitters is the order of a round's
        # candidates, so a sorted copy would be another run
        atomic_write_json(dict(config), self.out_dir / CONFIG_FILE, sort_keys=False)
        return last_reevaluation

    def candidates(self, rows: Sequence[Mapping[str, Any]]) -> None:
        """Appends rows to ``candidates.csv`` (:func:`candidate_rows`)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        append_metrics_rows(self.out_dir / CANDIDATES_FILE, rows, CANDIDATE_FIELDS)

    def metrics(self, row: Mapping[str, Any], train_stats: Mapping[str, float], *,
                step: int) -> None:
        """Appends ``row`` to ``metrics.csv`` and logs it and ``train_stats`` at ``step``."""
        append_metrics_row(self.out_dir / METRICS_FILE, row, METRIC_FIELDS)
        for logger in self.loggers():
            for key, value in row.items():
                if key not in ("round", "map_updates") and value is not None:
                    logger.log_scalar(key, float(value), step=step)
            for key, value in train_stats.items():
                logger.log_scalar(f"train/{key}", float(value), step=step)

    def reevaluation(self, row: Mapping[str, Any], cells: Sequence[Mapping[str, Any]], *,
                     step: int) -> None:
        """Appends a re-evaluation (:func:`reevaluation_rows`) and logs its best median and
        mean of medians at ``step``."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        # the cells first: a round in reevaluation.csv (which a resume reads) has its cells
        append_metrics_rows(self.out_dir / REEVALUATION_CELLS_FILE, cells,
                            REEVALUATION_CELL_FIELDS)
        append_metrics_row(self.out_dir / REEVALUATION_FILE, row, REEVALUATION_FIELDS)
        for logger in self.loggers():
            for key in ("best_median", "mean_of_medians"):
                logger.log_scalar(f"reevaluated/{key}", float(row[key]), step=step)

    def loggers(self) -> list[Any]:
        """TorchRL's CSV logger and TensorBoard's writer, opened on first use."""
        if self._loggers is None:
            from torchrl.record.loggers import CSVLogger

            log_dir = self.out_dir / LOGS_DIR
            self._loggers = [CSVLogger(exp_name=_CSV_LOGGER, log_dir=str(log_dir))]
            if self._tensorboard:
                self._loggers.append(_TensorBoard(log_dir / _TENSORBOARD,
                                                  purge_step=self._purge_step))
        return self._loggers


# -- reading ------------------------------------------------------------------------------

def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Reads a run's CSV record (e.g. ``metrics.csv``) into float columns (empty cells
    become NaN).

    Raises:
        ValueError: The file holds no rows.
    """
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise ValueError(f"{path} holds no metric rows")
    return {key: np.array([float(r[key]) if r[key] not in ("", "None") else np.nan
                           for r in rows]) for key in rows[0]}


def read_run(run_dir: str | Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray] | None]:
    """A run's ``metrics.csv`` columns and ``reevaluation.csv`` columns (``None`` if none).

    Raises:
        FileNotFoundError: ``run_dir`` holds no ``metrics.csv``.
    """
    run_dir = Path(run_dir)
    if not (run_dir / METRICS_FILE).is_file():
        raise FileNotFoundError(f"{run_dir}: no {METRICS_FILE}; give a run directory of "
                                "recipes/mmprl_*.py")
    fresh_path = run_dir / REEVALUATION_FILE
    return (read_csv(run_dir / METRICS_FILE),
            read_csv(fresh_path) if fresh_path.is_file() else None)


# -- resume -------------------------------------------------------------------------------

def _truncate_csv_logs(scalars: Path, *, last_step: int) -> None:
    """Drops the rows after ``last_step`` from TorchRL's CSV logger files (``step,value``)."""
    if not scalars.is_dir():
        return
    for path in sorted(scalars.glob("**/*.csv")):
        with open(path, newline="") as handle:
            lines = list(csv.reader(handle))
        rows = [row for row in lines if _step_of(row) <= last_step]
        if len(rows) == len(lines):
            continue  # nothing to drop: leave the file (and a live logger's handle) alone
        text = io.StringIO(newline="")
        csv.writer(text, lineterminator="\n").writerows(rows)
        data = text.getvalue().encode()
        atomic_write_file(path, lambda handle, data=data: handle.write(data))


def _last_row_of_round(path: Path, round_: int) -> dict[str, float] | None:
    """The last row of a CSV record whose ``round`` is ``round_`` (numbers), or None."""
    if not path.exists():
        return None
    with open(path, newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r.get("round") == str(round_)]
    return {k: float(v) for k, v in rows[-1].items()} if rows else None


def _step_of(row: list[str]) -> float:
    with contextlib.suppress(ValueError, IndexError):
        if len(row) == 2:
            float(row[1])
            return int(row[0])
    return float("inf")  # a line cut short by a crash or a full disk


def _warn_missing_rows(path: Path, kept: Sequence[int], round_: int, log_every: int) -> None:
    """Says which logged rounds up to the checkpoint's ``round_`` a resume found missing
    from ``metrics.csv`` (a file cut or edited): they are not logged again."""
    missing = sorted(set(range(log_every, round_ + 1, log_every)) - set(kept))
    if missing:
        shown = ", ".join(map(str, missing[:5])) + (", ..." if len(missing) > 5 else "")
        warnings.warn(f"{path} lacks the rows of {len(missing)} logged rounds up to the "
                      f"checkpoint (rounds {shown}): the file was cut or edited; the run "
                      f"goes on, and those rows are not logged again", RuntimeWarning,
                      stacklevel=3)
