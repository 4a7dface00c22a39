"""M-BOA, the map-based Bayesian optimisation of the adaptation phase (paper Sec. II-B-2).

An ask/tell optimiser over the elites of a behaviour-performance map that a real robot (or
a simulator) can drive::

    mboa = MBOA(descriptors, performance, ids=cells)     # the paper preset
    while not mboa.done:
        trial = mboa.suggest()                            # trial.index, trial.id: the elite
        mboa.observe(run_on_robot(trial.index))           # measured performance
    mboa.best                                             # best tested elite (a Trial)

The core works on plain tensors (descriptors normalised to [0, 1]^d, one row per elite, and
the map's performance of each elite), so it does not depend on any archive class: an
archive adapter only has to pass those two arrays and, optionally, ids.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mmprl_rl.adaptation.config import MBOAConfig
from mmprl_rl.adaptation.gp import DTYPE, MapGP
from mmprl_rl.adaptation.posterior import IncrementalPosterior

__all__ = ["MBOA", "AdaptationResult", "MBOAStateError", "Trial", "run_adaptation"]

#: Descriptors may exceed [0, 1] by this much (rounding of index / (bins - 1)).
_DESCRIPTOR_TOLERANCE = 1e-9


def _has_duplicate_rows(x: torch.Tensor) -> bool:
    """Whether two rows of ``x`` are equal: one lexicographic sort, then neighbours
    (several times faster than ``torch.unique(dim=0)`` on a 15,625-row map)."""
    rows = x.detach().cpu().numpy()
    if len(rows) < 2:
        return False
    ordered = rows[np.lexsort(rows.T[::-1])]
    return bool((ordered[1:] == ordered[:-1]).all(axis=1).any())


class MBOAStateError(RuntimeError):
    """The ask/tell protocol was broken (e.g. observe without a pending suggestion)."""


@dataclass(frozen=True)
class Trial:
    """One trial: the elite M-BOA suggested and, once observed, what it measured.

    :meth:`MBOA.suggest` returns it pending (``performance`` is ``None``);
    :meth:`MBOA.observe` returns the completed one, which the history keeps.

    Attributes:
        trial: 1-based trial number.
        index: Row of the elite in the arrays M-BOA was built from.
        id: The caller's id of that elite (``ids[index]``, or ``index`` when no ids).
        mean: Posterior mean ``mu_{t-1}`` there when it was suggested, in performance units.
        std: Posterior standard deviation ``sigma_{t-1}`` there, in performance units.
        acquisition: ``mu_{t-1} + kappa * sigma_{t-1}`` there (the maximum over the map).
        performance: Observed performance (``None`` while pending).
        best_performance: Best observed performance after this trial.
        max_mean: ``max_x mu_t(x)`` after conditioning on this trial.
    """

    trial: int
    index: int
    id: Any
    mean: float
    std: float
    acquisition: float
    performance: float | None = None
    best_performance: float | None = None
    max_mean: float | None = None


@dataclass(frozen=True)
class AdaptationResult:
    """Outcome of :func:`run_adaptation`.

    Attributes:
        best: Best tested elite (its trial).
        history: Every trial in order.
        num_trials: Number of trials run.
        stop_reason: ``"alpha"``, ``"max_trials"`` or ``"exhausted"`` (see
            :attr:`MBOA.stop_reason`).
        wall_time_s: Wall time of the whole loop, evaluations included.
        mboa_time_s: Part of it spent inside M-BOA (GP updates and acquisition).
    """

    best: Trial
    history: tuple[Trial, ...]
    num_trials: int
    stop_reason: str
    wall_time_s: float
    mboa_time_s: float

    @property
    def best_so_far(self) -> list[float]:
        """Best observed performance after each trial (the paper's Fig. 7 curve)."""
        return [o.best_performance for o in self.history]


def _as_tensor(name: str, value: Any, ndim: int) -> Tensor:
    try:
        t = torch.as_tensor(np.asarray(value, dtype=np.float64) if not isinstance(value, Tensor)
                            else value.detach().cpu(), dtype=DTYPE)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be numeric array-like, got {type(value).__name__}") from err
    if t.ndim != ndim:
        shape = "(N, d)" if ndim == 2 else "(N,)"
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        bad = torch.nonzero(~torch.isfinite(t))[0].tolist()
        raise ValueError(f"{name} has a non-finite value at {bad}")
    return t.clone()


class MBOA:
    """Map-based Bayesian optimisation with an ask/tell interface (paper Sec. II-B-2).

    A GP whose prior mean is the map's performance P(x), with a Matern 5/2 kernel of length
    scale rho over the normalised descriptors and noise sigma_noise, is conditioned on the
    performances measured so far. The next trial is the elite maximising
    ``mu_t(x) + kappa * sigma_t(x)`` over all elites of the map (exhaustively; ties go to the
    lowest row). Without data this is the map's best elite. The search is done once the best
    observed performance is ``>= alpha * max_x mu_t(x)`` or after ``max_trials`` trials.

    Performances are divided by ``performance_scale`` (default: the largest absolute map
    performance) before the GP, whose signal variance is 1; every number M-BOA reports is in
    the original units. See ``docs/adaptation.md``.

    Args:
        descriptors: ``(N, d)`` descriptors of the elites, normalised to [0, 1]^d (grid index
            / (bins - 1)); rows must be distinct.
        prior_performance: ``(N,)`` the map's performance of each elite.
        ids: Optional sequence of N objects identifying the elites (e.g. cell tuples);
            returned in suggestions and results.
        config: An :class:`MBOAConfig` or a preset name (``"paper"`` or ``"ite"``).
        **overrides: Options replacing those of ``config`` (any :class:`MBOAConfig` field,
            e.g. ``rho=0.2``).

    Raises:
        ValueError, TypeError: Bad arrays or options (the message names the value).
    """

    def __init__(self, descriptors: Any, prior_performance: Any, *,
                 ids: Sequence[Any] | None = None, config: MBOAConfig | str = "paper",
                 **overrides: Any) -> None:
        if isinstance(config, str):
            config = MBOAConfig.from_preset(config, **overrides)
        elif isinstance(config, MBOAConfig):
            config = config.replace(**overrides) if overrides else config
        else:
            raise TypeError(f"config must be an MBOAConfig or a preset name, got "
                            f"{type(config).__name__}")
        self._config = config

        x = _as_tensor("descriptors", descriptors, 2)
        p = _as_tensor("prior_performance", prior_performance, 1)
        n = x.shape[0]
        if n == 0 or x.shape[1] == 0:
            raise ValueError(f"descriptors must have at least one elite and one dimension, "
                             f"got shape {tuple(x.shape)}")
        if p.shape[0] != n:
            raise ValueError(f"{n} descriptors but {p.shape[0]} prior performances")
        lo, hi = float(x.min()), float(x.max())
        if lo < -_DESCRIPTOR_TOLERANCE or hi > 1.0 + _DESCRIPTOR_TOLERANCE:
            raise ValueError(f"descriptors must be normalised to [0, 1], got values in "
                             f"[{lo:g}, {hi:g}]")
        if _has_duplicate_rows(x):
            raise ValueError("descriptors has duplicate rows: a map holds at most one elite "
                             "per cell")
        if ids is not None:
            ids = list(ids)
            if len(ids) != n:
                raise ValueError(f"{n} descriptors but {len(ids)} ids")
        self._ids = ids
        self._prior = p

        scale = config.performance_scale
        if scale is None:
            scale = float(p.abs().max())
            scale = scale if scale > 0.0 else 1.0
        self._scale = float(scale)

        self._gp = MapGP(x, p / self._scale, lengthscale=config.rho,
                         noise_std=config.sigma_noise, signal_variance=1.0)
        self._posterior = IncrementalPosterior(self._gp, capacity=config.max_trials)
        self._pending: Trial | None = None
        self._history: list[Trial] = []  # the one record of the observations
        self._best: Trial | None = None   # the entry of _history with the best performance
        self._stop_reason: str | None = None
        self._time_s = 0.0

    # ----------------------------------------------------------------- properties
    @property
    def config(self) -> MBOAConfig:
        """The resolved options."""
        return self._config

    @property
    def num_elites(self) -> int:
        """Number of candidate elites N."""
        return int(self._prior.shape[0])

    @property
    def performance_scale(self) -> float:
        """Divisor applied to performances before the GP."""
        return self._scale

    @property
    def num_trials(self) -> int:
        """Number of observed trials."""
        return len(self._history)

    @property
    def history(self) -> tuple[Trial, ...]:
        """All observed trials, in order."""
        return tuple(self._history)

    @property
    def best(self) -> Trial | None:
        """Best observed elite so far (``None`` before the first observation)."""
        return self._best

    @property
    def pending(self) -> Trial | None:
        """The suggestion awaiting :meth:`observe`, if any."""
        return self._pending

    @property
    def done(self) -> bool:
        """Whether the stopping rule has fired (see :attr:`stop_reason`)."""
        return self._stop_reason is not None

    @property
    def stop_reason(self) -> str | None:
        """Why the search stopped: ``"alpha"`` (best observed >= alpha * max mu_t),
        ``"max_trials"``, ``"exhausted"`` (every elite tested and ``allow_repeats=False``),
        or ``None`` while running."""
        return self._stop_reason

    @property
    def max_mean(self) -> float:
        """``max_x mu_t(x)`` over the map, in performance units."""
        return float(self._posterior.mean.max()) * self._scale

    @property
    def time_s(self) -> float:
        """Wall time spent inside :meth:`suggest` and :meth:`observe` so far (seconds)."""
        return self._time_s

    @property
    def gp(self) -> MapGP:
        """The GPyTorch model (kernel, prior mean, noise; normalised units). It holds no
        observations: the posterior is :meth:`posterior`."""
        return self._gp

    def id_of(self, index: int) -> Any:
        """The caller's id of elite row ``index``."""
        return index if self._ids is None else self._ids[index]

    def posterior(self) -> tuple[Tensor, Tensor]:
        """``(mu_t, sigma_t)`` over all elites, ``(N,)`` each, in performance units."""
        return (self._posterior.mean * self._scale,
                self._posterior.variance.sqrt() * self._scale)

    def acquisition(self) -> Tensor:
        """``mu_t + kappa * sigma_t`` over all elites, in performance units."""
        mean, std = self.posterior()
        return mean + self._config.kappa * std

    # ----------------------------------------------------------------- ask / tell
    def suggest(self) -> Trial:
        """The elite to try next: argmax of ``mu_t + kappa * sigma_t`` over the map.

        Calling it again before :meth:`observe` returns the same pending suggestion.

        Raises:
            MBOAStateError: The search is already done.
        """
        if self._pending is not None:
            return self._pending
        if self.done:
            raise MBOAStateError(f"M-BOA is done (stop reason {self._stop_reason!r} after "
                                 f"{self.num_trials} trials); raise max_trials or pass "
                                 f"alpha=None to keep searching")
        start = time.perf_counter()
        mean, var = self._posterior.mean, self._posterior.variance
        ucb = mean + self._config.kappa * var.sqrt()
        if not self._config.allow_repeats and self._history:
            ucb = ucb.index_fill(0, self._tested_indices(), -math.inf)
        index = int(torch.argmax(ucb))  # first maximum: ties go to the lowest row
        s = self._scale
        self._pending = Trial(trial=self.num_trials + 1, index=index, id=self.id_of(index),
                              mean=float(mean[index]) * s, std=math.sqrt(float(var[index])) * s,
                              acquisition=float(ucb[index]) * s)
        self._time_s += time.perf_counter() - start
        return self._pending

    def observe(self, performance: float) -> Trial:
        """Records the performance measured for the pending suggestion and updates the GP.

        Args:
            performance: Measured performance (finite, in map units).

        Returns:
            The recorded trial.

        Raises:
            MBOAStateError: No pending suggestion (observe before suggest, or twice).
            ValueError: ``performance`` is not a finite real number.
        """
        if self._pending is None:
            what = ("it was already observed" if self._history else "suggest() was not called")
            raise MBOAStateError(f"observe() needs a pending suggestion from suggest(); "
                                 f"{what}")
        is_scalar_tensor = isinstance(performance, Tensor) and performance.numel() == 1
        if isinstance(performance, bool | np.bool_) or not (
            isinstance(performance, int | float | np.integer | np.floating) or is_scalar_tensor
        ):
            raise ValueError(f"performance must be a finite real number, got {performance!r}")
        value = float(performance)
        if not math.isfinite(value):
            raise ValueError(f"performance must be a finite real number, got {value!r}")
        start = time.perf_counter()
        pending = self._pending
        self._posterior.add(pending.index, value / self._scale)
        improved = self._best is None or value > self._best.performance
        best = value if improved else self._best.performance
        max_mean = self.max_mean
        trial = dataclasses.replace(pending, performance=value, best_performance=best,
                                    max_mean=max_mean)
        self._history.append(trial)
        if improved:
            self._best = trial
        self._pending = None
        self._stop_reason = self._check_stop(max_mean)
        self._time_s += time.perf_counter() - start
        return trial

    def _tested_indices(self) -> Tensor:
        return torch.tensor([t.index for t in self._history], dtype=torch.long)

    def _check_stop(self, max_mean: float) -> str | None:
        cfg = self._config
        if cfg.alpha is not None and self._best is not None and (
            self._best.performance >= cfg.alpha * max_mean
        ):
            return "alpha"
        if self.num_trials >= cfg.max_trials:
            return "max_trials"
        if not cfg.allow_repeats and (
            len({t.index for t in self._history}) == self.num_elites
        ):
            return "exhausted"
        return None


def run_adaptation(mboa: MBOA, evaluate: Callable[[int], float]) -> AdaptationResult:
    """Drives ``mboa`` with suggest/observe until it is done (the simulated adaptation loop).

    Args:
        mboa: A fresh (or partly run) optimiser.
        evaluate: Runs elite row ``index`` (e.g. the damaged robot in simulation) and
            returns its measured performance; ``mboa.id_of(index)`` gives the caller's id.

    Returns:
        The best elite, the trial history and timings.
    """
    start = time.perf_counter()
    while not mboa.done:
        mboa.observe(evaluate(mboa.suggest().index))
    best = mboa.best
    assert best is not None and mboa.stop_reason is not None  # done implies >= 1 trial
    return AdaptationResult(best=best, history=mboa.history, num_trials=mboa.num_trials,
                            stop_reason=mboa.stop_reason,
                            wall_time_s=time.perf_counter() - start, mboa_time_s=mboa.time_s)
