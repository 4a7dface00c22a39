"""The quality-diversity loop: one map, its emitters, rounds until the budget is spent.

Every map in the project is made by this loop (MMPRL, paper Algorithm 1; the MAP-Elites
baseline, Sec. IV-E-1; the standalone DDPG baseline, Sec. IV-E-2): only the emitters
differ. A run with side emitters asks them all as one :class:`~mmprl_rl.qd.EmitterGroup`.
One round (:meth:`QDLoop.step`)::

    candidates = emitter.ask(archive)      # parents from the map, variation, evaluation
    result = archive.add(candidates)       # the map update, in candidate order
    emitter.tell(candidates, result)

The loop owns the run directory (``config.json``, ``metrics.csv``, ``candidates.csv`` (every
candidate offered), ``logs/`` of TorchRL's CSV logger and TensorBoard, ``checkpoints/``,
``map/``; written and read through :mod:`mmprl_rl.qd.records`), the budget, the progress
bar and resume. A checkpoint holds the map, the loop's counters and the emitter's
:meth:`~mmprl_rl.qd.Emitter.state_dict`; a resumed run continues bit-exactly when the
emitter's state is complete (the DDPG emitters' replay buffers included).

The run directory keeps one record of the run whatever happened to it: :meth:`QDLoop.run`
holds it against a second writer (:func:`mmprl_rl.checkpoint.hold_run_dir`), clears the
temporaries of killed writes, and drops from the CSV files and ``logs/`` what was logged
after the checkpoint it starts from (all of it for a run started from round 0), so no
round or step appears twice (docs/failures.md).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from domains.common import load_domain
from mmprl_rl.archive import AddResult, AddStatus, GridArchive
from mmprl_rl.checkpoint import (
    CheckpointError,
    hold_run_dir,
    latest_checkpoint,
    verify_file_record,
    write_checkpoint_dir,
)
from mmprl_rl.checkpoint_rows import MANIFEST_FILE, ROWS_DIR, STATE_FILE, CheckpointRows
from mmprl_rl.config import ConfigError
from mmprl_rl.qd.config import RunConfig
from mmprl_rl.qd.emitter import Candidates, Emitter, OffspringEmitter
from mmprl_rl.qd.group import EmitterGroup, build_side_emitters
from mmprl_rl.qd.records import (
    CANDIDATE_FIELDS,
    CHECKPOINTS_DIR,
    CONFIG_FILE,
    METRIC_FIELDS,
    REEVALUATION_CELL_FIELDS,
    REEVALUATION_FIELDS,
    RoundReport,
    RunRecords,
    candidate_rows,
    read_config,
    reevaluation_rows,
)

__all__ = ["CANDIDATE_FIELDS", "METRIC_FIELDS", "QDLoop", "REEVALUATION_CELL_FIELDS",
           "REEVALUATION_FIELDS", "RoundReport"]

EmitterSource = Emitter | Callable[[RunConfig], Emitter] | None


class QDLoop:
    """Runs a quality-diversity loop (module docstring) into ``out_dir``.

    Args:
        config: The run's configuration (saved as ``config.json``).
        out_dir: The run directory.
        emitter: The main emitter, or a function building it from ``config``; default
            ``config.emitter.build(config)``. The loop builds ``config.side_emitters``
            beside it. An emitter passed in stays the caller's to close; those the loop
            builds are closed at the end of :meth:`run`.
        tensorboard: Whether to log to TensorBoard as well as to CSV.
    """

    def __init__(self, config: RunConfig, *, out_dir: str | Path, emitter: EmitterSource = None,
                 tensorboard: bool = True) -> None:
        self.config = config
        self.out_dir = Path(out_dir)
        self._owns_emitter = not isinstance(emitter, Emitter)
        if emitter is None:
            emitter = config.emitter.build(config)
        elif not isinstance(emitter, Emitter):
            emitter = emitter(config)
        if not isinstance(emitter, EmitterGroup) and (
                config.side_emitters or isinstance(emitter, OffspringEmitter)):
            main = type(config.emitter).kind
            emitters = {main: emitter, **build_side_emitters(config)}
            owned = set(emitters) - (set() if self._owns_emitter else {main})
            emitter, self._owns_emitter = EmitterGroup(config, emitters, owned=owned), True
        self.emitter: Emitter = emitter
        domain = load_domain(config.domain)
        self.archive = GridArchive(domain.DESCRIPTOR_SPACE,
                                   network_config=emitter.network_config,
                                   domain=config.domain, config=config.to_dict())
        self.round = 0
        self.iteration = 0
        self.map_updates = 0
        self.env_steps = 0
        self.wall_time = 0.0
        self.last_train_stats: dict[str, float] = {}
        self.last_reevaluation: dict[str, float] | None = None
        self.records = RunRecords(self.out_dir, tensorboard=tensorboard)
        self._rows: CheckpointRows | None = None  # the checkpoints' writer, at the first

    # -- one round --------------------------------------------------------------------
    def ask(self) -> Candidates:
        """The emitter's candidates for this round (what is left of the budget given)."""
        remaining = max(1, self.config.loop.total_map_updates - self.map_updates)
        return self.emitter.ask(self.archive, max_candidates=remaining)

    def tell(self, candidates: Candidates) -> AddResult:
        """Offers ``candidates`` to the map in their order and counts the round."""
        n = len(candidates)
        result = self.archive.add(candidates.snapshots, candidates.performance,
                                  candidates.raw_descriptor, agent_id=candidates.agent_id,
                                  iteration=candidates.iteration,
                                  map_update=self.map_updates + np.arange(1, n + 1))
        self.emitter.tell(candidates, result)
        self.round += 1
        self.iteration = max(self.iteration, int(np.max(candidates.iteration, initial=0)))
        self.map_updates += n
        self.env_steps += int(candidates.env_steps)
        self.last_train_stats = dict(candidates.train_stats)
        return result

    def step(self) -> RoundReport:
        """One round: :meth:`ask`, then :meth:`tell`, then its rows of ``candidates.csv``."""
        start = time.perf_counter()
        candidates = self.ask()
        result = self.tell(candidates)
        self.wall_time += time.perf_counter() - start
        self.records.candidates(candidate_rows(
            candidates, result, round_=self.round,
            first_update=self.map_updates - len(candidates), grid_shape=self.archive.grid_shape))
        return RoundReport(round=self.round, iteration=self.iteration,
                           map_updates=self.map_updates, env_steps=self.env_steps,
                           num_elites=len(self.archive),
                           added=int(np.count_nonzero(np.asarray(result.status)
                                                      != AddStatus.NOT_ADDED)),
                           switched=int(candidates.from_map),
                           round_best=float(np.max(candidates.performance)))

    def done(self) -> bool:
        """Whether a budget (map updates or environment steps) is spent."""
        loop = self.config.loop
        return (self.map_updates >= loop.total_map_updates
                or (loop.total_env_steps is not None and self.env_steps >= loop.total_env_steps))

    # -- the long run -----------------------------------------------------------------
    def run(self, *, progress: bool = True,
            callback: Callable[[RoundReport], None] | None = None) -> GridArchive:
        """Runs rounds until a budget is spent, logging and checkpointing.

        Args:
            progress: Show a tqdm bar over map updates.
            callback: Called with a :class:`RoundReport` after every round.

        Returns:
            The map (also saved to ``out_dir/map``).
        """
        with contextlib.ExitStack() as stack:
            try:
                stack.enter_context(hold_run_dir(self.out_dir))
            except BaseException:
                if self._owns_emitter:
                    self.emitter.close()
                raise
            return self._run(progress=progress, callback=callback)

    def _run(self, *, progress: bool,
             callback: Callable[[RoundReport], None] | None) -> GridArchive:
        loop = self.config.loop
        bar = tqdm(total=loop.total_map_updates, initial=self.map_updates,
                   disable=not progress, unit="upd",
                   desc=f"{self.emitter.name} {self.config.domain}")
        report = None
        try:
            self.last_reevaluation = self.records.start(
                round_=self.round, map_updates=self.map_updates, config=self.config.to_dict(),
                last_reevaluation=self.last_reevaluation, log_every=loop.log_every)
            while not self.done():
                report = self.step()
                bar.update(min(report.map_updates, loop.total_map_updates) - bar.n)
                bar.set_postfix(elites=report.num_elites,
                                best=f"{self.archive.stats.obj_max or 0.0:.2f}")
                if loop.log_every and self.round % loop.log_every == 0:
                    self._log(report)
                if loop.reevaluate_every and self.round % loop.reevaluate_every == 0:
                    self.reevaluate()
                if loop.checkpoint_every and self.round % loop.checkpoint_every == 0:
                    self.checkpoint()
                if callback is not None:
                    callback(report)
            if report is not None and (not loop.log_every or self.round % loop.log_every):
                self._log(report)  # the last round, when it was not a logging round
            if (self.last_reevaluation is None
                    or self.last_reevaluation["round"] != self.round):
                self.reevaluate()
            self.checkpoint()
            self.archive.save(self.out_dir / "map")
            self.emitter.save_outputs(self.out_dir)
        finally:
            bar.close()
            if self._owns_emitter:
                self.emitter.close()
        return self.archive

    def summary(self) -> dict[str, Any]:
        """The run's closing numbers (printed by the recipes)."""
        s = self.archive.stats
        return {"domain": self.config.domain, "emitter": type(self.config.emitter).kind,
                "out": str(self.out_dir), "map_updates": self.map_updates,
                "env_steps": self.env_steps, "wall_time_s": round(self.wall_time, 1),
                "num_elites": s.num_elites, "coverage": s.coverage, "qd_score": s.qd_score,
                "best_m": s.obj_max, "mean_m": s.obj_mean, "std_m": s.obj_std,
                "reevaluated": self.last_reevaluation, **self.emitter.summary()}

    def reevaluate(self) -> dict[str, float] | None:
        """Re-runs the map's best elites (``loop.reevaluate_top``, fresh episodes) and
        appends the result to ``reevaluation.csv`` (one row, returned) and
        ``reevaluation_cells.csv`` (a row per elite); None when disabled or the map is empty.

        Deterministic and outside the run's random streams (its own simulations on fixed
        task seeds), so it does not change the map that follows.
        """
        loop = self.config.loop
        if not loop.reevaluate_top or len(self.archive) == 0:
            return None
        from mmprl_rl.sim.reevaluation import reevaluate

        start = time.perf_counter()
        fresh = reevaluate(self.archive, top=loop.reevaluate_top,
                           episodes=loop.reevaluate_episodes, scenario=self.config.scenario,
                           task_kwargs=dict(self.config.task_kwargs))
        row, cells = reevaluation_rows(fresh, round_=self.round, map_updates=self.map_updates,
                                       env_steps=self.env_steps, wall_time=self.wall_time,
                                       num_elites=len(self.archive),
                                       seconds=time.perf_counter() - start)
        self.records.reevaluation(row, cells, step=self.map_updates)
        self.last_reevaluation = row
        return row

    def metrics_row(self, report: RoundReport) -> dict[str, float]:
        """The ``metrics.csv`` row after ``report``'s round (:data:`METRIC_FIELDS`)."""
        s = self.archive.stats
        return {"round": self.round, "iteration": report.iteration,
                "map_updates": self.map_updates, "env_steps": self.env_steps,
                "wall_time": round(self.wall_time, 3), "num_elites": s.num_elites,
                "coverage": s.coverage, "qd_score": s.qd_score, "obj_max": s.obj_max,
                "obj_mean": s.obj_mean, "obj_std": s.obj_std, "obj_p25": s.obj_p25,
                "obj_p50": s.obj_p50, "obj_p75": s.obj_p75, "round_best": report.round_best,
                "added": report.added, "switched": report.switched}

    def _log(self, report: RoundReport) -> None:
        self.records.metrics(self.metrics_row(report), self.last_train_stats,
                             step=self.map_updates)

    # -- checkpoints ------------------------------------------------------------------
    def checkpoint(self) -> Path:
        """Writes ``out_dir/checkpoints/round_<r>/`` atomically: what changed since the
        previous checkpoint (new elites, new replay transitions) appended to the row files
        of ``checkpoints/rows/``, and a small manifest, the elites' fields and
        ``state.pt`` (:mod:`mmprl_rl.checkpoint_rows`).

        ``checkpoints/latest.json`` is replaced only after all of it is complete, and
        nothing the checkpoint in force uses is written to, so a crash at any point
        leaves the previous checkpoint in force.
        """
        root = self.out_dir / CHECKPOINTS_DIR
        if self._rows is None:
            self._rows = CheckpointRows(root)
        rows = self._rows
        state = {"round": self.round, "iteration": self.iteration,
                 "map_updates": self.map_updates, "env_steps": self.env_steps,
                 "wall_time": self.wall_time, "emitter": self.emitter.state_dict(),
                 "config": self.config.to_dict()}
        try:
            return write_checkpoint_dir(
                root, f"round_{self.round:08d}",
                lambda target: rows.write(target, archive=self.archive, state=state),
                {"round": self.round}, keep=(ROWS_DIR,))
        finally:
            rows.settle()

    @classmethod
    def resume(cls, out_dir: str | Path, *, emitter: EmitterSource = None,
               total_map_updates: int | None = None, total_env_steps: int | None = None,
               tensorboard: bool = True) -> QDLoop:
        """Rebuilds a run from the last checkpoint in ``out_dir``.

        A run killed before its first checkpoint starts again from round 0 with its
        saved ``config.json``.

        Args:
            out_dir: The run's directory.
            emitter: As for the constructor, given the checkpoint's configuration
                (default: built from it).
            total_map_updates: A new stopping point (e.g. to extend a finished run).
            total_env_steps: A new environment-step budget.
            tensorboard: Whether to log to TensorBoard as well.

        Raises:
            FileNotFoundError: If ``out_dir`` holds neither a checkpoint nor a
                ``config.json``.
            ConfigError: If a new budget is below what the run has already done.
        """
        out_dir = Path(out_dir)
        latest = latest_checkpoint(out_dir / CHECKPOINTS_DIR)
        if latest is None or not (latest / STATE_FILE).exists():
            if latest is None and (out_dir / CONFIG_FILE).is_file():
                return cls._restart(out_dir, emitter=emitter, tensorboard=tensorboard,
                                    total_map_updates=total_map_updates,
                                    total_env_steps=total_env_steps)
            if latest is not None:  # the pointer names a checkpoint that is not there
                raise CheckpointError(f"{out_dir / CHECKPOINTS_DIR / 'latest.json'} points to "
                                      f"{latest.name}, which has no state.pt (deleted or "
                                      f"moved): the run cannot be resumed from it")
            raise FileNotFoundError(f"no checkpoint to resume in {out_dir} "
                                    f"(expected {out_dir / CHECKPOINTS_DIR / 'latest.json'})")
        rows = None
        if (latest / MANIFEST_FILE).is_file():
            rows = CheckpointRows(out_dir / CHECKPOINTS_DIR)
            state = rows.read_state(latest)
        elif (latest / "map").is_dir():  # written before checkpoint_rows: a whole map
            verify_file_record(latest / STATE_FILE)
            state = torch.load(latest / STATE_FILE, weights_only=False)
        else:
            raise CheckpointError(f"{latest} holds neither a {MANIFEST_FILE} nor a map/: "
                                  f"not a checkpoint this library wrote")
        config = _extended(RunConfig.from_dict(state["config"]), out_dir,
                           {"total_map_updates": total_map_updates,
                            "total_env_steps": total_env_steps},
                           {"total_map_updates": state["map_updates"],
                            "total_env_steps": state["env_steps"]})
        run = cls(config, out_dir=out_dir, emitter=emitter, tensorboard=tensorboard)
        try:
            if rows is None:
                run.archive = GridArchive.load(latest / "map", expected_domain=config.domain)
            else:
                rows.restore_map(latest, run.archive)
                run._rows = rows
            for name in ("round", "iteration", "map_updates", "env_steps", "wall_time"):
                setattr(run, name, state[name])
            run.emitter.load_state_dict(state["emitter"])
        except Exception:
            if run._owns_emitter:
                run.emitter.close()
            raise
        return run

    @classmethod
    def _restart(cls, out_dir: Path, *, emitter: EmitterSource, tensorboard: bool,
                 total_map_updates: int | None, total_env_steps: int | None) -> QDLoop:
        """A run killed before its first checkpoint, from round 0 with its config.json."""
        config = _extended(read_config(out_dir), out_dir,
                           {"total_map_updates": total_map_updates,
                            "total_env_steps": total_env_steps},
                           {"total_map_updates": 0, "total_env_steps": 0})
        return cls(config, out_dir=out_dir, emitter=emitter, tensorboard=tensorboard)


def _extended(config: RunConfig, out_dir: Path, budget: dict[str, int | None],
              done: dict[str, int]) -> RunConfig:
    """``config`` with the new ``budget``, refused below what the run has ``done``."""
    budget = {k: v for k, v in budget.items() if v is not None}
    for key, value in budget.items():
        if value < done[key]:
            raise ConfigError(f"{key}={value} is below the {done[key]} "
                              f"{key.removeprefix('total_').replace('_', ' ')} the run in "
                              f"{out_dir} has done: a resumed run can only be extended")
    if not budget:
        return config
    try:
        return replace(config, loop=replace(config.loop, **budget))
    except ValueError as err:
        raise ConfigError(str(err)) from err
