"""Algorithm 1 (MMPRL) for several agents sharing one map, synchronously (Sec. III-C).

Each round, every agent runs one iteration: it starts from its own mu', Q' or, when the
switching rule says so, from a uniformly random elite of the map (actor AND critic); it
does its DDPG step; its new actor is evaluated; the candidates are inserted into the map
in agent order (a deterministic batched insert, so the same seed gives the same map).

Long runs are checkpointed atomically (the map, every agent's networks, optimisers,
noise-schedule position and RNG states, the driver's counters and RNG) and resume where
the last checkpoint stood; metrics go to ``metrics.csv`` and to TorchRL's CSV and
TensorBoard loggers.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from mmprl_rl.archive import GridArchive
from mmprl_rl.checkpoint import (
    append_metrics_row,
    atomic_torch_save,
    atomic_write_json,
    latest_checkpoint,
    truncate_metrics,
    write_checkpoint_dir,
)
from mmprl_rl.envs import load_domain
from mmprl_rl.map_creation.backend import AgentBackend
from mmprl_rl.map_creation.config import MapCreationConfig
from mmprl_rl.networks import NETWORK_PRESETS, NetworkConfig

__all__ = ["MapCreation", "RoundReport", "starts_from_map"]

METRIC_FIELDS = ("round", "iteration", "map_updates", "env_steps", "wall_time", "num_elites",
                 "coverage", "qd_score", "obj_max", "obj_mean", "obj_std", "obj_p25",
                 "obj_p50", "obj_p75", "round_best", "added", "switched")


def starts_from_map(iteration: int, i_init: int, freq: int) -> bool:
    """Algorithm 1's switching rule for one agent.

    An agent continues from its own mu', Q' when ``iteration < I_init`` or
    ``iteration mod FREQ != 0``; otherwise it starts from a random elite of the map.
    """
    return iteration >= i_init and iteration % freq == 0


@dataclass(frozen=True)
class RoundReport:
    """What one round did (passed to the progress callback)."""

    round: int
    map_updates: int
    env_steps: int
    num_elites: int
    added: int
    switched: int
    round_best: float


class MapCreation:
    """Runs MMPRL map creation.

    Args:
        config: The run's configuration (saved as ``config.json`` in ``out_dir``).
        out_dir: Where the map, checkpoints and metrics go.
        backend: Runs the agents; defaults to :class:`LocalBackend` of ``config``.
        close_backend: Whether :meth:`run` closes the backend at its end (default: only
            the default one; a backend given here stays the caller's to close).
        tensorboard: Whether to also log to TensorBoard (TorchRL's logger).
        network_config: Architecture of the snapshots the backend produces (default:
            the paper's networks of the domain); stored with the map.
    """

    def __init__(self, config: MapCreationConfig, *, out_dir: str | Path,
                 backend: AgentBackend | None = None, close_backend: bool | None = None,
                 tensorboard: bool = True, network_config: NetworkConfig | None = None
                 ) -> None:
        self.config = config
        self.out_dir = Path(out_dir)
        self.domain = load_domain(config.domain)
        self._owns_backend = backend is None if close_backend is None else bool(close_backend)
        if backend is None:
            from mmprl_rl.map_creation.local import LocalBackend

            backend = LocalBackend(config)
        self.backend = backend
        self.network_config = network_config or NETWORK_PRESETS[config.domain]
        self.archive = GridArchive(
            self.domain.DESCRIPTOR_SPACE, network_config=self.network_config,
            domain=config.domain, config=config.to_dict())
        self.generator = torch.Generator().manual_seed(int(config.seed) + 7919)
        self.round = 0
        self.map_updates = 0
        self.env_steps = 0
        self.wall_time = 0.0
        self._tensorboard = tensorboard
        self._loggers: list[Any] | None = None

    # -- Algorithm 1 ------------------------------------------------------------------
    def _starts(self, iteration: int) -> dict[int, Any]:
        if len(self.archive) == 0:
            return {}
        agents = [a for a in range(self.config.num_agents)
                  if starts_from_map(iteration, self.config.i_init[a], self.config.freq)]
        if not agents:
            return {}
        sampled = self.archive.sample(len(agents), generator=self.generator)
        return {a: sampled.snapshots[j] for j, a in enumerate(agents)}

    def run_round(self) -> RoundReport:
        """Runs one synchronous iteration of every agent and updates the map."""
        start = time.perf_counter()
        iteration = self.round + 1  # Algorithm 1 counts iterations from 1
        starts = self._starts(iteration)
        candidates = self.backend.run_iteration(starts)
        n = len(candidates.performance)
        result = self.archive.add(
            candidates.snapshots, candidates.performance, candidates.raw_descriptor,
            agent_id=np.arange(n), iteration=np.full(n, iteration),
            map_update=self.map_updates + np.arange(1, n + 1))
        self.round = iteration
        self.map_updates += n
        self.env_steps += int(candidates.env_steps)
        self.wall_time += time.perf_counter() - start
        added = int(np.count_nonzero(np.asarray(result.status) > 0))
        report = RoundReport(round=self.round, map_updates=self.map_updates,
                             env_steps=self.env_steps, num_elites=len(self.archive),
                             added=added, switched=len(starts),
                             round_best=float(np.max(candidates.performance)))
        self._last_train_stats = candidates.train_stats
        return report

    # -- the long run -----------------------------------------------------------------
    def run(self, *, progress: bool = True,
            callback: Callable[[RoundReport], None] | None = None) -> GridArchive:
        """Runs rounds until ``total_map_updates``, checkpointing and logging.

        Args:
            progress: Show a tqdm bar over map updates.
            callback: Called with a :class:`RoundReport` after every round.

        Returns:
            The map (also saved to ``out_dir/map``).
        """
        cfg = self.config
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(cfg.to_dict(), self.out_dir / "config.json")
        bar = tqdm(total=cfg.total_map_updates, initial=self.map_updates, disable=not progress,
                   desc=f"MMPRL {cfg.domain}", unit="upd")
        report = None
        try:
            while self.map_updates < cfg.total_map_updates:
                report = self.run_round()
                bar.update(report.map_updates - bar.n)
                best = self.archive.stats.obj_max or 0.0
                bar.set_postfix(elites=report.num_elites, best=f"{best:.2f}")
                if cfg.log_every and self.round % cfg.log_every == 0:
                    self._log(report)
                if cfg.checkpoint_every and self.round % cfg.checkpoint_every == 0:
                    self.checkpoint()
                if callback is not None:
                    callback(report)
            if report is not None and self.round % max(cfg.log_every, 1):
                self._log(report)  # the last round, when it was not a logging round
            self.checkpoint()
            self.archive.save(self.out_dir / "map")
        finally:
            bar.close()
            if self._owns_backend:
                self.backend.close()
        return self.archive

    def _metrics_row(self, report: RoundReport) -> dict[str, float]:
        s = self.archive.stats
        return {"round": self.round, "iteration": self.round, "map_updates": self.map_updates,
                "env_steps": self.env_steps, "wall_time": round(self.wall_time, 3),
                "num_elites": s.num_elites, "coverage": s.coverage, "qd_score": s.qd_score,
                "obj_max": s.obj_max, "obj_mean": s.obj_mean, "obj_std": s.obj_std,
                "obj_p25": s.obj_p25, "obj_p50": s.obj_p50, "obj_p75": s.obj_p75,
                "round_best": report.round_best,
                "added": report.added, "switched": report.switched}

    def _log(self, report: RoundReport) -> None:
        row = self._metrics_row(report)
        append_metrics_row(self.out_dir / "metrics.csv", row, METRIC_FIELDS)
        for logger in self._get_loggers():
            for key, value in row.items():
                if key not in ("round", "map_updates"):
                    logger.log_scalar(key, float(value), step=self.map_updates)
            for key, value in getattr(self, "_last_train_stats", {}).items():
                logger.log_scalar(f"train/{key}", float(value), step=self.map_updates)

    def _get_loggers(self) -> list[Any]:
        if self._loggers is None:
            from torchrl.record.loggers import CSVLogger, TensorboardLogger

            self._loggers = [CSVLogger(exp_name="torchrl", log_dir=str(self.out_dir / "logs"))]
            if self._tensorboard:
                self._loggers.append(TensorboardLogger(exp_name="tb",
                                                       log_dir=str(self.out_dir / "logs")))
        return self._loggers

    # -- checkpoints ------------------------------------------------------------------
    def checkpoint(self) -> Path:
        """Writes a checkpoint atomically and returns its directory.

        A checkpoint is ``out_dir/checkpoints/round_<r>/`` (the map and ``state.pt``);
        ``out_dir/checkpoints/latest.json`` is replaced atomically only after both are
        complete, so a crash at any point leaves the previous checkpoint in force.
        """
        def fill(target: Path) -> None:
            self.archive.save(target / "map")
            state = {
                "round": self.round, "map_updates": self.map_updates,
                "env_steps": self.env_steps, "wall_time": self.wall_time,
                "generator": self.generator.get_state(),
                "backend": self.backend.state_dict(include_replay=self.config.save_replay),
                "config": self.config.to_dict(),
            }
            atomic_torch_save(state, target / "state.pt")

        return write_checkpoint_dir(self.out_dir / "checkpoints", f"round_{self.round:08d}",
                                    fill, {"round": self.round})

    @classmethod
    def resume(cls, out_dir: str | Path, *, backend: AgentBackend | None = None,
               backend_factory: Callable[[MapCreationConfig], AgentBackend] | None = None,
               total_map_updates: int | None = None, tensorboard: bool = True
               ) -> MapCreation:
        """Rebuilds a run from its last checkpoint in ``out_dir``.

        Args:
            out_dir: The run's directory.
            backend: Runs the agents (the caller's to close); default: a
                :class:`LocalBackend` of the checkpoint's configuration.
            backend_factory: Instead of ``backend``: builds the backend from the
                checkpoint's configuration (the run closes it at the end).
            total_map_updates: A new stopping point (e.g. to extend a finished run).
            tensorboard: Whether to also log to TensorBoard.

        Raises:
            FileNotFoundError: If ``out_dir`` holds no checkpoint.
            ValueError: If both ``backend`` and ``backend_factory`` are given, or the
                checkpoint was written by another kind of backend.
        """
        if backend is not None and backend_factory is not None:
            raise ValueError("give resume() a backend or a backend_factory, not both")
        out_dir = Path(out_dir)
        latest = latest_checkpoint(out_dir / "checkpoints")
        if latest is None or not (latest / "state.pt").exists():
            raise FileNotFoundError(f"no checkpoint to resume in {out_dir} "
                                    f"(expected {out_dir / 'checkpoints' / 'latest.json'})")
        state = torch.load(latest / "state.pt", weights_only=False)
        config = MapCreationConfig.from_dict(state["config"])
        if total_map_updates is not None:
            config = replace(config, total_map_updates=int(total_map_updates))
        archive = GridArchive.load(latest / "map", expected_domain=config.domain)
        if backend_factory is not None:
            backend = backend_factory(config)
        run = cls(config, out_dir=out_dir, backend=backend, tensorboard=tensorboard,
                  close_backend=backend is None or backend_factory is not None,
                  network_config=archive.network_config)
        run.archive = archive
        run.round = state["round"]
        run.map_updates = state["map_updates"]
        run.env_steps = state["env_steps"]
        run.wall_time = state["wall_time"]
        run.generator.set_state(state["generator"])
        try:
            run.backend.load_state_dict(state["backend"])
        except Exception:
            if run._owns_backend:
                run.backend.close()
            raise
        truncate_metrics(out_dir / "metrics.csv", last_round=run.round,
                         fieldnames=METRIC_FIELDS)
        return run
