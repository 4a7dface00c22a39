"""Many simulations of one robot stepped together in MuJoCo's native threads.

:class:`BatchSimulator` steps the dm_control ``Environment``s of one domain and scenario
as one ``mujoco.batch.Batch``: each control step is one call that runs every
simulation's physics on a thread pool without the GIL, and the domain's batched task
(:mod:`domains.common.batched`) computes observation, reward and termination from the
batch's arrays. Resets still go through each simulation's own ``Environment.reset`` (its
task draws the initial state and terrain from its own ``RandomState``), whose state is
then loaded into the batch, so the episodes are those of the ``Environment``s stepped one
by one, bit for bit (``tests/test_batched_sim.py``).

:class:`SerialSimulator` steps the same ``Environment``s one by one through their own
``step`` (any domain, and the reference the tests compare with); :func:`make_simulator`
picks the batch where it applies.

A diverging simulation is reported as dm_control reports it: any MuJoCo warning counter
that rises during a step (a non-finite or huge state, a non-finite control) is a
``PhysicsError`` of that simulation, returned in :attr:`StepResult.diverged`. The
counters live in each simulation's ``MjData``, which the batch does not bind, so a step
reads a copy of it (``Batch.get_data``, 8-17 us: docs/history.md); the domain's task
reads what else it needs from that copy (the hexapod's contacts). A task that needs no
copy (the Walker2D's, ``reads_data = False``) has its divergence read from the bound
time instead, since MuJoCo resets a diverged simulation, and the copy only where that
cannot tell (:meth:`BatchSimulator._diverged_without_copies`).

:func:`batch_available` says whether the fast path applies: the domain gives a
``batched_task`` and every environment steps the dm_control way it mirrors.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType

import mujoco
import mujoco.batch
import numpy as np
from dm_control.rl import control
from dm_control.rl.control import PhysicsError

from domains.common.batched import BatchedStep

__all__ = ["SIM_THREADS_ENV", "BatchSimulator", "SerialSimulator", "StepResult", "batch_available",
           "make_simulator", "simulation_threads"]

SIM_THREADS_ENV = "MMPRL_SIM_THREADS"
"""Environment variable: native threads of a batch (default: the CPUs this process may use)."""
_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION


def simulation_threads() -> int:
    """Native threads a batch steps on: ``$MMPRL_SIM_THREADS``, else the CPUs this
    process may run on (``os.sched_getaffinity``, which Ray and ``taskset`` restrict).

    Raises:
        ValueError: If ``$MMPRL_SIM_THREADS`` is not an integer >= 1.
    """
    value = os.environ.get(SIM_THREADS_ENV)
    if value is None:
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
    try:
        threads = int(value)
    except ValueError:
        threads = 0
    if threads < 1:
        raise ValueError(f"{SIM_THREADS_ENV}={value!r} is not allowed: give an integer >= 1 "
                         f"(native threads of the batched simulator)")
    return threads


def batch_available(domain: ModuleType, envs: Sequence[control.Environment]) -> bool:
    """Whether :class:`BatchSimulator` can step ``envs`` bit-identically.

    True when the domain has a ``batched_task``, the environments are dm_control's
    ``Environment`` with dm_control's default (legacy) stepping and plain dict
    observations, and all share one model structure and control step. An environment
    whose ``step`` or ``reset`` was replaced on the instance (a wrapper, a fault
    injected by a test) is stepped one by one, so that the replacement runs.
    """
    if not envs or not callable(getattr(domain, "batched_task", None)):
        return False
    first = envs[0]
    for env in envs:
        if type(env) is not control.Environment or not env.physics.legacy_step:
            return False
        if "step" in vars(env) or "reset" in vars(env):
            return False
        if "observation" not in env.observation_spec():  # flat_observation=True
            return False
        if env.control_timestep() != first.control_timestep():
            return False
        if env.physics.model.nq != first.physics.model.nq:
            return False
    return True


@dataclass
class StepResult:
    """One control step of the simulations ``ids`` of a call.

    Attributes:
        step: The domain task's outputs (:class:`~domains.common.batched.BatchedStep`) of
            every simulation of the call; the rows of diverged ones are meaningless.
        terminated: ``(n,)`` episodes that ended in a fall (discount 0).
        truncated: ``(n,)`` episodes that ended at a time limit (discount 1).
        diverged: ``(n,)`` simulations whose step raised a MuJoCo warning (dm_control's
            ``PhysicsError``); their state is MuJoCo's reset one and they must be reset.
    """

    step: BatchedStep
    terminated: np.ndarray
    truncated: np.ndarray
    diverged: np.ndarray


class BatchSimulator:
    """The simulations of ``envs`` stepped as one ``mujoco.batch.Batch``.

    Args:
        envs: dm_control environments of one domain and scenario (see
            :func:`batch_available`); each is reset through its own ``reset``.
        domain: The domain module (its ``batched_task``).
        threads: Native threads (default :func:`simulation_threads`, at most one per
            simulation).
    """

    def __init__(self, envs: Sequence[control.Environment], domain: ModuleType, *,
                 threads: int | None = None) -> None:
        if not batch_available(domain, envs):
            raise ValueError(f"domain {getattr(domain, '__name__', domain)!r} cannot step "
                             f"these environments as a batch (see batch_available)")
        self.envs = list(envs)
        n = len(self.envs)
        models = [env.physics.model.ptr for env in self.envs]
        threads = min(n, simulation_threads() if threads is None else int(threads))
        self.batch = mujoco.batch.Batch(models[0], n, nthread=threads, persistent=True)
        self.batch.set_models(models)
        self.task = domain.batched_task(self.batch, self.envs)
        physics = self.envs[0].physics
        self.n_sub_steps = int(round(self.envs[0].control_timestep() / physics.timestep()))
        # dm_control keeps an Environment's step limit (time_limit / control step) private.
        self.step_limit = np.array([float(getattr(env, "_step_limit", np.inf))
                                    for env in self.envs])
        self.step_count = np.zeros(n, dtype=np.int64)
        self._state = np.empty(mujoco.mj_stateSize(models[0], _INTEGRATION))
        self._data = mujoco.MjData(models[0])
        self._warnings = np.zeros((n, len(self._data.warning)), dtype=np.int64)
        self._copies = bool(getattr(self.task, "reads_data", True))
        self._time = self.batch.bind("time")
        self._timestep = physics.timestep()

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, ids: Sequence[int] | np.ndarray | None = None) -> list[dict]:
        """Resets simulations ``ids`` (default all) through their ``Environment.reset``
        and loads their state into the batch.

        Returns:
            Each reset simulation's first observation (the dm_control dict).

        Raises:
            dm_control.rl.control.PhysicsError: If a reset diverges (the scenario's fault).
        """
        ids = np.arange(len(self.envs)) if ids is None else np.asarray(ids, dtype=np.int64)
        observations = []
        for i in ids.tolist():
            env = self.envs[i]
            observations.append(env.reset().observation)
            mujoco.mj_getState(env.physics.model.ptr, env.physics.data.ptr, self._state,
                               _INTEGRATION)
            self.batch.state[i] = self._state
        # the reset may have edited a model (the hexapod's terrain): the batch reads it anew
        self.batch.set_models([env.physics.model.ptr for env in self.envs])
        self.batch.forward(ids)
        for i in ids.tolist():
            self._warnings[i] = self.batch.get_data(i, self._data).warning.number
        self.step_count[ids] = 0
        self.task.reset(ids, observations)
        return observations

    def _warned(self, ids: np.ndarray, *,
                read: Callable[[int, mujoco.MjData], None] | None = None) -> np.ndarray:
        """Whether a MuJoCo warning counter of each of ``ids`` rose in its last step (as
        dm_control's ``check_invalid_state``), from a copy of its ``MjData``; ``read``
        gets each copy (the task's :meth:`read_data`)."""
        diverged = np.zeros(len(ids), dtype=bool)
        data = self._data
        for row, i in enumerate(ids.tolist()):
            self.batch.get_data(i, data)
            counts = data.warning.number
            diverged[row] = bool((counts > self._warnings[i]).any())
            self._warnings[i] = counts
            if read is not None:
                read(i, data)
        return diverged

    def _diverged_without_copies(self, ids: np.ndarray, actions: np.ndarray,
                                 time_before: np.ndarray) -> np.ndarray:
        """:meth:`_warned` from the bound arrays, for a task that reads no copy.

        MuJoCo warns of a bad position, velocity or acceleration by resetting the data
        (``mj_resetData``: its time restarts at 0). So a step diverged where its time is
        not the one of ``n_sub_steps`` additions of the timestep (the same float64 sums
        as MuJoCo's ``time += timestep``). The copy is still read where that cannot tell:
        an episode's first step (from time 0 a reset in the first substep leaves the time
        as expected) and a step with an action that is not finite or beyond ``mjMAXVAL``
        (MuJoCo warns of some bad controls and clamps others, by version and
        ``ctrlrange``). The other warnings (a full arena of contacts or constraints)
        cannot be seen so; a task whose model can fill MuJoCo's arena keeps the copies.
        """
        expected = time_before.copy()
        for _ in range(self.n_sub_steps):
            expected += self._timestep
        diverged = self._time[ids] != expected
        # NaN compares False: an action with one is suspect too
        suspect = (time_before == 0.0) | ~np.all(np.abs(actions) <= mujoco.mjMAXVAL, axis=1)
        if suspect.any():
            diverged[suspect] |= self._warned(ids[suspect])
        return diverged

    def step(self, ids: np.ndarray, actions: np.ndarray) -> StepResult:
        """One control step of simulations ``ids`` with ``actions`` (``(len(ids), A)``).

        Returns:
            The :class:`StepResult` of ``ids``, in their order.
        """
        ids = np.asarray(ids, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.float64)
        self.task.before_step(ids, actions)
        time_before = self._time[ids].copy()
        self.batch.step(ids, nstep=self.n_sub_steps, stage=mujoco.mjtStage.mjSTAGE_VEL)
        if self._copies:
            diverged = self._warned(ids, read=self.task.read_data)
        else:
            diverged = self._diverged_without_copies(ids, actions, time_before)
        out = self.task.after_step(ids)
        self.step_count[ids] += 1
        discount = np.where(self.step_count[ids] >= self.step_limit[ids], 1.0, out.discount)
        return StepResult(step=out, terminated=discount == 0.0, truncated=discount == 1.0,
                          diverged=diverged)


class SerialSimulator:
    """The simulations of ``envs`` stepped one by one through ``Environment.step``: the
    same interface as :class:`BatchSimulator`, for any domain.

    Args:
        envs: dm_control environments of one domain and scenario.
    """

    def __init__(self, envs: Sequence[control.Environment]) -> None:
        self.envs = list(envs)
        first = self.envs[0].observation_spec()
        self._sizes = (first["observation"].shape[0], first["behavior"].shape[0])

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, ids: Sequence[int] | np.ndarray | None = None) -> list[dict]:
        """Resets simulations ``ids`` (default all); returns their first observations.

        Raises:
            dm_control.rl.control.PhysicsError: If a reset diverges.
        """
        ids = range(len(self.envs)) if ids is None else np.asarray(ids).tolist()
        return [self.envs[i].reset().observation for i in ids]

    def step(self, ids: np.ndarray, actions: np.ndarray) -> StepResult:
        """One ``Environment.step`` of each simulation of ``ids``; a ``PhysicsError``
        marks it diverged."""
        ids = np.asarray(ids, dtype=np.int64)
        n = len(ids)
        out = BatchedStep(observation=np.zeros((n, self._sizes[0])),
                          behavior=np.zeros((n, self._sizes[1])), x_position=np.zeros(n),
                          reward=np.zeros(n), discount=np.full(n, np.nan))
        diverged = np.zeros(n, dtype=bool)
        actions = np.asarray(actions, dtype=np.float64)
        for row, i in enumerate(ids.tolist()):
            try:
                ts = self.envs[i].step(actions[row])
            except PhysicsError:
                diverged[row] = True
                continue
            o = ts.observation
            out.observation[row] = o["observation"]
            out.behavior[row] = o["behavior"]
            out.x_position[row] = np.asarray(o["x_position"]).reshape(-1)[0]
            out.reward[row] = ts.reward
            if ts.last():
                out.discount[row] = ts.discount
        return StepResult(step=out, terminated=out.discount == 0.0,
                          truncated=out.discount == 1.0, diverged=diverged)


def make_simulator(envs: Sequence[control.Environment], domain: ModuleType, *,
                   batched: bool | None = None) -> BatchSimulator | SerialSimulator:
    """The simulator of ``envs``: a :class:`BatchSimulator` where
    :func:`batch_available` (or ``batched=True``, which raises where it is not), else a
    :class:`SerialSimulator` (always with ``batched=False``)."""
    if batched is None:
        batched = batch_available(domain, envs)
    return BatchSimulator(envs, domain) if batched else SerialSimulator(envs)
