"""The hexapod task over many simulations (:mod:`domains.common.batched`).

:class:`BatchedWalk` computes :class:`~domains.hexapod.hexapod.Walk`'s observation, reward
and termination from the state arrays of a ``mujoco.batch.Batch``, bit-identical to the
dm_control task (``tests/test_batched_sim.py``): elementwise arithmetic runs on all rows
at once (IEEE operations give the same result in any layout), while each reduction (the
wrench and action norms), the heading's ``math.hypot`` and the contact scan (on the copy
of each simulation's ``MjData`` that the simulator reads, :meth:`BatchedWalk.read_data`)
run per simulation with the very calls the dm_control task makes. (A stacked reduction is
not safe: for a few rows numpy may order a sum over the ``(n, 18, 6)`` wrenches otherwise
than over one ``(18, 6)`` block, which changed rewards in the last bit.) The 13 terrain rays of each
simulation are one ``Batch.ray`` call, on the batch's threads.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np
from dm_control.rl import control

from domains.common.batched import BatchedStep
from domains.hexapod import hexapod as h
from domains.hexapod import model as hexapod_model

__all__ = ["BatchedWalk"]

_RAY_TOP = 10.0  # as hexapod.Physics.terrain_heights


class BatchedWalk:
    """The hexapod's ``Walk`` (paper Sec. IV-A-1) for a batch's simulations.

    Args:
        batch: A persistent ``mujoco.batch.Batch`` whose simulation ``i`` runs
            ``envs[i]``'s model (and so its terrain).
        envs: The hexapod environments; all tasks share one scenario and reward reading.

    Raises:
        ValueError: If the tasks differ in delay or reward reading.
    """

    def __init__(self, batch: Any, envs: Sequence[control.Environment]) -> None:
        tasks = [env.task for env in envs]
        if len({(t.delay, t.reward_reading) for t in tasks}) != 1:
            raise ValueError("BatchedWalk: the simulations differ in delay or reward reading")
        self.batch = batch
        self.delay = tasks[0].delay
        self.reading = tasks[0].reward_reading
        idx = envs[0].physics.indices
        self.torso_body, self.torso_geom = idx.torso_body, idx.torso_geom
        self.qpos_adr, self.sensor_idx = idx.qpos_adr, idx.sensor_idx
        self.link_bodies, self.floor_z, self.group = idx.link_bodies, idx.floor_z, idx.ray_group
        self.terrain, self.leg_of = idx.terrain_geoms, idx.leg_of_geom
        self.qpos, self.ctrl = batch.bind("qpos"), batch.bind("ctrl")
        self.xpos, self.xquat, self.xmat = (batch.bind(f) for f in ("xpos", "xquat", "xmat"))
        self.sensordata, self.cfrc_ext = batch.bind("sensordata"), batch.bind("cfrc_ext")
        n = len(envs)
        self.legs = np.zeros((n, hexapod_model.NUM_LEGS))
        self.body_contact = np.zeros(n, dtype=bool)
        self.x_before = np.zeros(n)
        self.action = np.zeros((n, 3 * hexapod_model.NUM_LEGS))
        self.history: list[collections.deque[np.ndarray]] = [
            collections.deque(maxlen=self.delay + 1) for _ in range(n)]
        grid = np.array([(x, y) for x in h.GRID_X for y in h.GRID_Y])
        self.grid_x, self.grid_y = grid[:, 0].copy(), grid[:, 1].copy()

    def reset(self, ids: np.ndarray, observations: Sequence[dict[str, Any]]) -> None:
        """With a delay, each episode's history starts with its first (true) observation."""
        for i, obs in zip(ids.tolist(), observations, strict=True):
            self.history[i].clear()
            if self.delay:
                self.history[i].append(np.asarray(obs["observation"]).copy())

    def before_step(self, ids: np.ndarray, actions: np.ndarray) -> None:
        """Clipped joint targets and the body x before the step (``Walk.before_step``)."""
        if actions.shape[1:] != (18,):
            raise ValueError(f"action must have shape (18,), got {actions.shape[1:]}")
        self.action[ids] = np.clip(actions, -hexapod_model.CTRL_LIMIT, hexapod_model.CTRL_LIMIT)
        self.ctrl[ids] = self.action[ids]
        self.x_before[ids] = self.xpos[ids, self.torso_body, 0]

    def read_data(self, i: int, data: mujoco.MjData) -> None:
        """Physics.terrain_contacts of simulation ``i``, from a copy of its MjData."""
        self.legs[i], self.body_contact[i] = h.scan_terrain_contacts(
            data, terrain=self.terrain, leg_of=self.leg_of, torso=self.torso_geom)

    def _heights(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Physics.body_and_grid_heights: the body centre and the grid turned by the heading.
        b = self.torso_body
        xy = self.xpos[ids, b, :2]
        cs = self.xmat[ids, b][:, [0, 3]]
        for row, (c, s) in enumerate(cs.tolist()):
            norm = math.hypot(c, s)
            cs[row] = (c / norm, s / norm) if norm > 1e-9 else (1.0, 0.0)
        x, y, c, s = xy[:, :1], xy[:, 1:], cs[:, :1], cs[:, 1:]
        points = np.empty((len(ids), len(self.grid_x) + 1, 3))
        points[:, 0, :2] = xy
        points[:, 1:, 0] = x + c * self.grid_x - s * self.grid_y
        points[:, 1:, 1] = y + s * self.grid_x + c * self.grid_y
        points[:, :, 2] = _RAY_TOP
        dist, _ = self.batch.ray(points, np.array([0.0, 0.0, -1.0]), geomgroup=self.group,
                                 flg_static=True, bodyexclude=-1, ids=ids)
        terrain = np.where(dist >= 0, _RAY_TOP - dist, self.floor_z)
        height = self.xpos[ids, b, 2][:, None] - terrain
        return height[:, 0], height[:, 1:]

    def after_step(self, ids: np.ndarray) -> BatchedStep:
        """``Walk``'s ``after_step``, ``get_reward``, ``get_observation`` and
        ``get_termination`` of ``ids``."""
        legs, body_contact = self.legs[ids], self.body_contact[ids]
        height, grid = self._heights(ids)
        upright = self.xmat[ids, self.torso_body, 8]
        fell = body_contact | (height < h.FALL_HEIGHT) | (upright < h.UPRIGHT_MIN)
        jumped = grid.min(axis=1) > h.JUMP_HEIGHT
        terminated = fell | jumped
        true_obs = np.concatenate([height[:, None], self.xquat[ids, self.torso_body],
                                   self.qpos[ids][:, self.qpos_adr], legs, grid], axis=1)
        if self.delay:
            rows = []
            for row, i in enumerate(ids.tolist()):
                self.history[i].append(true_obs[row])
                rows.append(self.history[i][0])
            observation = np.stack(rows)
        else:
            observation = true_obs
        x = self.xpos[ids, self.torso_body, 0]
        r = self.reading
        dx = x - self.x_before[ids]
        if r.progress == "velocity":
            dx = dx / h.CONTROL_TIMESTEP
        tau_sq = self._tau_sq(ids)
        phi = self.action[ids]
        if r.phi != "radians":
            phi = phi / hexapod_model.CTRL_LIMIT
        phi_sq = np.array([float(p @ p) for p in phi])
        survival = np.where(terminated, 0.0, h.SURVIVAL_REWARD)
        w0, w1, w2 = h.REWARD_WEIGHTS
        reward = dx + survival + w0 * legs.sum(axis=1) - w1 * tau_sq - w2 * phi_sq
        return BatchedStep(observation=observation, behavior=legs, x_position=x.copy(),
                           reward=reward, discount=np.where(terminated, 0.0, np.nan))

    def _tau_sq(self, ids: np.ndarray) -> np.ndarray:
        # Walk.reward_terms' ||tau||^2 of each simulation, with the task's own calls.
        tau = self.reading.tau
        if tau in ("joint", "joint_quartic"):
            wrenches = self.sensordata[ids][:, self.sensor_idx].reshape(len(ids), -1, 6)
        else:
            wrenches = self.cfrc_ext[ids][:, self.link_bodies]
        out = np.empty(len(ids))
        for row, w in enumerate(wrenches):
            if tau == "joint":
                out[row] = float(np.sum(w ** 2))
            elif tau == "joint_quartic":
                per_joint = np.sum(w ** 2, axis=1)
                out[row] = float(per_joint @ per_joint)
            elif tau == "external":
                out[row] = float(np.sum(w ** 2))
            else:  # "external_clipped"
                out[row] = float(np.sum(np.clip(w, -1.0, 1.0) ** 2))
        return out
