"""The Walker2D task over many simulations (:mod:`domains.common.batched`).

:class:`BatchedWalk` computes :class:`~domains.walker2d.walker2d.Walk`'s observation,
reward and termination from the state arrays of a ``mujoco.batch.Batch``: the same
operations on the same float64 values, row by row, so every step is bit-identical to the
dm_control task's (``tests/test_batched_sim.py``). The one reduction, the control cost,
sums 6 terms: numpy adds fewer than 8 terms left to right whatever order it iterates a
stack in, so the stacked sum is each row's own.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from dm_control.rl import control

from domains.common.batched import BatchedStep
from domains.walker2d import walker2d as w

__all__ = ["BatchedWalk"]


class BatchedWalk:
    """Walker2d-v5's reward, observation and termination for a batch's simulations.

    Args:
        batch: A persistent ``mujoco.batch.Batch`` whose simulation ``i`` runs
            ``envs[i]``'s model.
        envs: The Walker2D environments (their tasks' ``episode_steps`` are read).
    """

    reads_data = False  # everything it needs is bound: no MjData copy a step

    def __init__(self, batch: Any, envs: Sequence[control.Environment]) -> None:
        self.qpos = batch.bind("qpos")
        self.qvel = batch.bind("qvel")
        self.ctrl = batch.bind("ctrl")
        self.time = batch.bind("time")
        physics = envs[0].physics
        self.dt = physics.timestep() * w.N_SUB_STEPS
        self.episode_steps = np.array([env.task.episode_steps for env in envs])
        self.x_before = np.zeros(len(envs))

    def reset(self, ids: np.ndarray, observations: Sequence[dict[str, Any]]) -> None:
        """Nothing to keep: the reward's x is taken before each step."""

    def read_data(self, i: int, data: Any) -> None:
        """Nothing to read beyond the bound arrays."""

    def before_step(self, ids: np.ndarray, actions: np.ndarray) -> None:
        """Remembers the torso x and sets the controls (``Walk.before_step``)."""
        self.x_before[ids] = self.qpos[ids, w._X]
        self.ctrl[ids] = actions

    def after_step(self, ids: np.ndarray) -> BatchedStep:
        """``Walk.get_reward``, ``get_termination`` and ``get_observation`` of ``ids``."""
        qpos, qvel = self.qpos[ids], self.qvel[ids]
        z, angle = qpos[:, w._Z], qpos[:, w._ANGLE]
        healthy = ((w.HEALTHY_Z_RANGE[0] < z) & (z < w.HEALTHY_Z_RANGE[1])
                   & (w.HEALTHY_ANGLE_RANGE[0] < angle) & (angle < w.HEALTHY_ANGLE_RANGE[1]))
        x_velocity = (qpos[:, w._X] - self.x_before[ids]) / self.dt
        ctrl_cost = w.CTRL_COST_WEIGHT * np.sum(np.square(self.ctrl[ids]), axis=1)
        reward = (w.FORWARD_REWARD_WEIGHT * x_velocity
                  + w.HEALTHY_REWARD * healthy.astype(np.float64) - ctrl_cost)
        steps = np.round(self.time[ids] / self.dt).astype(np.int64)
        discount = np.where(healthy, np.where(steps >= self.episode_steps[ids], 1.0, np.nan),
                            0.0)
        observation = np.concatenate(
            [qpos[:, 1:], np.clip(qvel, -w.VELOCITY_CLIP, w.VELOCITY_CLIP)], axis=1)
        return BatchedStep(observation=observation, behavior=qpos[:, w._JOINTS].copy(),
                           x_position=qpos[:, w._X].copy(), reward=reward, discount=discount)
