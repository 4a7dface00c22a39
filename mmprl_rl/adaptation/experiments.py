"""Adaptation experiments: M-BOA over a map, in damaged or changed scenarios (Sec. IV-B, V-B).

For each scenario and each run, the damaged robot is simulated with its own initial-state
noise (the run's seed); M-BOA suggests an elite of the map, the elite's actor runs one
episode (at most ``max_steps`` control steps, by default the domain's episode length),
the measured distance is told back, until M-BOA's stopping rule fires. What each run
reports:

- ``trials``: trials until M-BOA stopped;
- ``post_adaptation``: the distance of the best elite found (the best observed trial);
- ``initial``: the distance of the map's best elite (the first trial: with no data M-BOA
  suggests the map's best), i.e. what the robot gets without adaptation;
- ``wall_time_s``, ``sim_time_s``: wall time of the run and simulated robot time;
- ``best_so_far``, ``trial_cells``, ``trial_distances``: per trial in order, the best
  distance so far, the cell tried and its distance (paper Fig. 7; the map report draws
  the tested cells from them);
- ``diverged_trials``: trials whose simulation diverged (dm_control's ``PhysicsError``: a
  non-finite or huge state, or a non-finite action). Such a trial is scored as a failure:
  its distance so far, but never more than 0 (standing still), so that a simulation that
  blew up cannot pass for the best elite (0 if it diverged in its reset); the run goes on
  with M-BOA's next suggestion.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from types import ModuleType
from typing import Any

import numpy as np
from dm_control.rl.control import PhysicsError
from tensordict import TensorDict

from domains.common import load_domain
from mmprl_rl.adaptation.mboa import MBOA, run_adaptation
from mmprl_rl.archive import GridArchive
from mmprl_rl.config import Config
from mmprl_rl.networks import build_actor
from mmprl_rl.sim.envs import make_dm_env
from mmprl_rl.sim.evaluation import evaluate_actors

__all__ = ["ADAPT_EVAL_PRESETS", "AdaptEvalConfig", "RunRecord", "adapt_in_scenario",
           "mboa_for_archive", "summarise"]


@dataclass(frozen=True)
class AdaptEvalConfig(Config):
    """How many adaptation runs ``recipes/adapt_eval.py`` makes, and how long.

    Attributes:
        runs: Runs per scenario (the paper: 100), each with its own initial-state noise.
        max_trials: M-BOA's trial cap (the paper's preset: 50).
        max_steps: Episode cap in control steps (None: the domain's episode length).
        fig7_trials: Trials of each run of the Fig. 7 curves (fixed rho, no stopping).
    """

    runs: int = 5
    max_trials: int = 20
    max_steps: int | None = None
    fig7_trials: int = 20

    def __post_init__(self) -> None:
        for name in ("runs", "max_trials", "fig7_trials"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or null, got {self.max_steps}")


ADAPT_EVAL_PRESETS: dict[str, AdaptEvalConfig] = {
    "smoke": AdaptEvalConfig(runs=1, max_trials=3, max_steps=60, fig7_trials=3),
    "default": AdaptEvalConfig(),
    "paper": AdaptEvalConfig(runs=100, max_trials=50, fig7_trials=50),
}
"""``smoke`` (seconds), ``default`` (5 runs per scenario) and ``paper`` (100 runs)."""


def mboa_for_archive(archive: GridArchive, **options: Any) -> MBOA:
    """M-BOA over every elite of ``archive`` (descriptors = cells scaled to [0, 1]^d).

    Args:
        archive: The map.
        **options: :class:`~mmprl_rl.adaptation.MBOA` keyword options (``config=``,
            ``rho=``, ``kappa=``, ``alpha=``, ``max_trials=``, ...).

    Returns:
        The optimiser; the id of each of its elites is the elite's grid cell (a tuple).
    """
    columns = archive.as_columns()
    cells = columns["cell"]
    descriptors = archive.descriptor_space.normalise_index(cells)
    return MBOA(descriptors, columns["performance"], ids=[tuple(map(int, c)) for c in cells],
                **options)


@dataclass
class RunRecord:
    """One adaptation run in one scenario (see the module docstring)."""

    scenario: str
    run: int
    seed: int
    trials: int
    stop_reason: str
    post_adaptation: float
    initial: float
    best_cell: tuple[int, ...]
    wall_time_s: float
    sim_time_s: float
    best_so_far: list[float] = field(default_factory=list)
    diverged_trials: int = 0
    trial_cells: list[tuple[int, ...]] = field(default_factory=list)
    trial_distances: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        data = asdict(self)
        data["best_cell"] = list(self.best_cell)
        data["trial_cells"] = [list(cell) for cell in self.trial_cells]
        return data


class _EliteRunner:
    """Runs elites of a map in one simulation of a scenario, one episode per call."""

    def __init__(self, archive: GridArchive, domain: ModuleType, env: Any, *,
                 max_steps: int | None) -> None:
        self.archive = archive
        self.domain = domain
        self.env = env
        self.max_steps = max_steps
        self.template = build_actor(archive.network_config)
        self.sim_steps = 0
        self.diverged = 0

    def __call__(self, cell: tuple[int, ...]) -> float:
        params = TensorDict.stack([self.archive.snapshot(cell)["actor"]])
        try:
            result = evaluate_actors(self.template, params, [self.env], self.domain,
                                     max_steps=self.max_steps)
        except PhysicsError:  # diverged in its reset: no distance at all
            self.diverged += 1
            return 0.0
        self.sim_steps += int(result.steps[0])
        distance = float(result.performance[0])
        if result.physics_errors:
            self.diverged += 1
            return min(distance, 0.0)  # a failure (module docstring)
        return distance


def adapt_in_scenario(archive: GridArchive, scenario: str, *, runs: int, seed: int = 0,
                      mboa_options: dict[str, Any] | None = None,
                      max_steps: int | None = None, task_kwargs: dict[str, Any] | None = None,
                      progress: Any = None) -> list[RunRecord]:
    """Runs ``runs`` independent M-BOA adaptations of the map's robot in ``scenario``.

    Args:
        archive: The map (its ``domain`` names the robot).
        scenario: Scenario name of that domain (``"T25"``, ``"L3"``, ...).
        runs: Number of runs (paper: 100), each with its own initial-state noise.
        seed: Run ``r`` uses seed ``seed + r`` for the simulation's random state.
        mboa_options: :class:`~mmprl_rl.adaptation.MBOA` options.
        max_steps: Episode length cap (default: the domain's, 1000).
        task_kwargs: Extra arguments of the domain's ``load``.
        progress: Optional tqdm bar, advanced once per run.

    Returns:
        One :class:`RunRecord` per run.
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    if len(archive) == 0:
        raise ValueError("the map is empty: nothing to adapt with")
    domain = load_domain(archive.domain)
    records = []
    for r in range(runs):
        start = time.perf_counter()
        env = make_dm_env(archive.domain, scenario=scenario, seed=seed + r,
                          **(task_kwargs or {}))
        runner = _EliteRunner(archive, domain, env, max_steps=max_steps)
        mboa = mboa_for_archive(archive, **(mboa_options or {}))
        result = run_adaptation(mboa, lambda index, m=mboa, run=runner: run(m.id_of(index)))
        records.append(RunRecord(
            scenario=scenario, run=r, seed=seed + r, trials=result.num_trials,
            stop_reason=result.stop_reason, post_adaptation=result.best.performance,
            initial=result.history[0].performance, best_cell=tuple(result.best.id),
            wall_time_s=time.perf_counter() - start,
            sim_time_s=runner.sim_steps * float(env.control_timestep()),
            best_so_far=result.best_so_far, diverged_trials=runner.diverged,
            trial_cells=[tuple(t.id) for t in result.history],
            trial_distances=[t.performance for t in result.history]))
        if progress is not None:
            progress.update(1)
    return records


def summarise(records: Sequence[RunRecord]) -> dict[str, Any]:
    """Medians and quartiles of a scenario's runs, and their diverged trials in all."""
    def q(values: list[float]) -> dict[str, float]:
        arr = np.asarray(values, dtype=np.float64)
        return {"median": float(np.median(arr)), "p25": float(np.percentile(arr, 25)),
                "p75": float(np.percentile(arr, 75)), "mean": float(arr.mean())}

    return {"runs": len(records),
            "trials": q([r.trials for r in records]),
            "post_adaptation": q([r.post_adaptation for r in records]),
            "initial": q([r.initial for r in records]),
            "wall_time_s": q([r.wall_time_s for r in records]),
            "sim_time_s": q([r.sim_time_s for r in records]),
            "diverged_trials": sum(r.diverged_trials for r in records)}

