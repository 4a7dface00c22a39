"""The batched twin of a domain's task: the same step, computed over many simulations.

A domain's dm_control task (``base.Task``) defines observation, reward and termination
for one ``Physics``. Stepping many simulations that way costs a Python round trip per
simulation and step, about as much again as the physics itself. A domain may also give a
*batched task*: an object that computes the very same quantities for many simulations
from the state arrays of one ``mujoco.batch.Batch``, whose simulations MuJoCo steps in
native threads. The library (``mmprl_rl.sim.batch``) then resets each simulation with its
own dm_control ``Environment`` (so initial states, terrains and random streams stay the
task's), loads that state into the batch, and steps the batch.

The dm_control task stays the definition: a batched task must give, step for step, the
same observations, rewards and terminations (bit-identical; the domains' tests check it
for every scenario family). A domain that has no batched task is stepped through its
dm_control ``Environment`` as before.

A domain module offers its batched task with an optional member
``batched_task(batch, envs) -> BatchedTask``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["BatchedStep", "BatchedTask"]


@dataclass
class BatchedStep:
    """What one control step gives for the simulations ``ids`` of a call.

    Attributes:
        observation: ``(n, obs_dim)`` float64, the ``observation`` entry of each.
        behavior: ``(n, k)`` float64, the ``behavior`` entry of each.
        x_position: ``(n,)`` float64, the ``x_position`` entry of each.
        reward: ``(n,)`` float64 rewards (None at a reset).
        discount: ``(n,)`` float64: 0 where the task ends the episode (a fall), 1 where it
            ends it at its own time limit, NaN where it goes on (dm_control's
            ``get_termination`` of each; None at a reset).
    """

    observation: np.ndarray
    behavior: np.ndarray
    x_position: np.ndarray
    reward: np.ndarray | None = None
    discount: np.ndarray | None = None


@runtime_checkable
class BatchedTask(Protocol):
    """A domain task computed over the simulations of a ``mujoco.batch.Batch``.

    It is built by the domain's ``batched_task(batch, envs)`` for a persistent batch
    whose simulation ``i`` runs on ``envs[i].physics``'s model; it reads and writes the
    batch's bound fields only.

    A task whose :meth:`read_data` reads nothing may set ``reads_data = False``: the
    simulator then skips the copy of each simulation's ``MjData`` a step and detects
    MuJoCo's divergence from the bound arrays (:class:`mmprl_rl.sim.batch.BatchSimulator`).
    """

    def reset(self, ids: np.ndarray, observations: Sequence[dict[str, Any]]) -> None:
        """Starts the episodes of simulations ``ids``, whose state the batch now holds
        (forwarded), given each one's first observation from its dm_control reset."""

    def before_step(self, ids: np.ndarray, actions: np.ndarray) -> None:
        """Writes the controls of ``actions`` (``(len(ids), action_dim)`` float64) as the
        task's ``before_step`` would, and keeps what the reward needs."""

    def read_data(self, i: int, data: Any) -> None:
        """Reads what the bound arrays lack (contacts, say) from ``data``, a copy of
        simulation ``i``'s whole ``MjData`` after its step, before :meth:`after_step`."""

    def after_step(self, ids: np.ndarray) -> BatchedStep:
        """After the batch stepped ``ids`` (with the position and velocity stages
        current), their observation, reward and termination."""
