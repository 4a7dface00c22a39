"""Walker2D domain: Gymnasium's Walker2d-v5 walker as a dm_control suite domain.

The MMPRL paper (Kume et al., Sec. III-A-2 and IV-B-2) trains the OpenAI Gym Walker2D and
tests adaptation in changed situations. This module gives that robot in dm_control suite
form and follows the domain contract (:mod:`domains.common.contract`): a
:class:`Physics`, a :class:`Walk` task, constructors in :data:`SUITE` and :func:`load`; the
model and its edits are in :mod:`domains.walker2d.model`, the scenarios in
:mod:`domains.walker2d.scenarios`.

* physics identical to Gymnasium's ``Walker2d-v5`` (timestep 0.002 s, RK4, frame skip 4,
  so 0.008 s a control step; 1000 control steps an episode; gear 100; control range
  [-1, 1]; both feet friction 1.9; reset noise U(-0.005, 0.005) on qpos and qvel);
* the paper's scenarios ``N``, ``L<j>``, ``H<l>``, ``S<d>`` (:data:`SCENARIOS`);
* the paper's behaviour descriptor (:func:`raw_descriptor`, :data:`DESCRIPTOR_SPACE`).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from dm_control.suite import base
from dm_control.utils import containers
from dm_env import specs

from domains.common.descriptors import DescriptorSpace
from domains.common.scenarios import Scenario, UnknownScenarioError
from domains.walker2d import model
from domains.walker2d.model import ACTUATORS, TIMESTEP
from domains.walker2d.scenarios import DEFAULT_SET, SCENARIOS

__all__ = [
    "ACTUATORS",
    "CONTROL_TIMESTEP",
    "DEFAULT_SET",
    "DESCRIPTOR_LABELS",
    "DESCRIPTOR_SPACE",
    "DESCRIPTOR_SPACE_V1",
    "EPISODE_STEPS",
    "NETWORK",
    "N_SUB_STEPS",
    "OBSERVATION_SIZE",
    "SCENARIOS",
    "SUITE",
    "VELOCITY_CLIP",
    "Physics",
    "UnknownScenarioError",
    "Walk",
    "batched_task",
    "get_model_and_assets",
    "load",
    "raw_descriptor",
    "walk",
]

# --- Walker2d-v5 constants (gymnasium/envs/mujoco/walker2d_v5.py) -----------------------
EPISODE_STEPS = 1000
"""Control steps of one episode (Gymnasium's TimeLimit; paper: 1000 time steps)."""
N_SUB_STEPS = 4
"""Physics steps per control step (Gymnasium's ``frame_skip``)."""
CONTROL_TIMESTEP = TIMESTEP * N_SUB_STEPS
"""Seconds per control step, computed as Gymnasium's ``dt``."""
RESET_NOISE_SCALE = 5e-3
FORWARD_REWARD_WEIGHT = 1.0
HEALTHY_REWARD = 1.0
CTRL_COST_WEIGHT = 1e-3
HEALTHY_Z_RANGE = (0.8, 2.0)
HEALTHY_ANGLE_RANGE = (-1.0, 1.0)
VELOCITY_CLIP = 10.0
OBSERVATION_SIZE = 17
"""Size of the policy's observation: ``qpos[1:]`` (8) and ``qvel`` (9)."""

NETWORK: dict[str, Any] = {
    "obs_dim": OBSERVATION_SIZE,
    "action_dim": len(ACTUATORS),
    "action_low": -1.0,
    "action_high": 1.0,
    "actor_hidden": (40, 40, 20),
    "critic_obs_units": 48,
    "critic_action_units": 16,
    "critic_hidden": (64, 32),
}
"""The paper's networks for the Walker2D (Sec. IV-D): the actor has 3306 parameters; the
critic's observation and action branches have 48 and 16 units, then 64-32."""

# qpos layout: rootx, rootz, rooty, then the six actuated joints.
_X, _Z, _ANGLE = 0, 1, 2
_JOINTS = slice(3, 9)


def get_model_and_assets(scenario: str | Scenario = "N") -> tuple[str, dict[str, bytes]]:
    """MJCF text (and no assets) of the walker in a scenario (dm_control convention).

    Args:
        scenario: A scenario name (``"N"``, ``"L3"``, ``"H20"``, ``"S-5"``, ...) or a
            :class:`~domains.common.scenarios.Scenario`, e.g. one of a user-registered form,
            whose ``mjcf_edit`` gets the ``dm_control.mjcf`` tree.

    Raises:
        UnknownScenarioError: If the name matches no registered form.
    """
    return model.model_xml(SCENARIOS.parse(scenario).mjcf_edit), {}


# --- physics and task -------------------------------------------------------------------
class Physics(mujoco.Physics):
    """Walker2D physics with the quantities the task reads."""

    def x_position(self) -> float:
        """Torso (root) x coordinate in metres."""
        return float(self.data.qpos[_X])

    def torso_height(self) -> float:
        """Torso z coordinate in metres (Gymnasium's ``qpos[1]``)."""
        return float(self.data.qpos[_Z])

    def torso_angle(self) -> float:
        """Torso pitch angle in radians (Gymnasium's ``qpos[2]``)."""
        return float(self.data.qpos[_ANGLE])

    def joint_angles(self) -> np.ndarray:
        """Angles of the actuated joints j0..j5 in radians (``qpos[3:9]``), a copy."""
        return self.data.qpos[_JOINTS].copy()

    def is_healthy(self) -> bool:
        """Walker2d-v5's health test: ``0.8 < z < 2.0`` and ``-1 < angle < 1`` (open)."""
        z, angle = self.data.qpos[_Z], self.data.qpos[_ANGLE]
        return bool(HEALTHY_Z_RANGE[0] < z < HEALTHY_Z_RANGE[1]
                    and HEALTHY_ANGLE_RANGE[0] < angle < HEALTHY_ANGLE_RANGE[1])

    def control_step(self) -> int:
        """Control steps taken since the episode's reset, derived from ``data.time``."""
        return int(round(float(self.data.time) / (self.timestep() * N_SUB_STEPS)))


class Walk(base.Task):
    """Walk forward: Walker2d-v5's reward, observation, reset and termination.

    The task keeps the torso x before each control step (for the reward), so use one
    instance per physics; the step count comes from ``data.time``.

    Reward each control step (Gymnasium's ``_get_rew``)::

        (x_after - x_before) / 0.008 + 1 * healthy - 1e-3 * ||a||^2

    with ``a`` the action as given (MuJoCo clamps it to the control range, not the cost).

    Termination (:meth:`get_termination`, a dm_control discount): ``0.0`` on the first
    unhealthy state (TorchRL's ``DMControlWrapper`` maps LAST with discount 0 to
    ``terminated=True``), ``1.0`` after ``episode_steps`` control steps (LAST with
    discount 1, i.e. ``truncated=True``), otherwise ``None``. As in Gymnasium, a fall on
    the last step counts as terminated.

    Args:
        random: Seed or ``numpy.random.RandomState`` of the reset noise (None: random).
        episode_steps: Control steps of an episode (the paper's 1000).
        reset_noise_scale: Half-width of the uniform reset noise on qpos and qvel.
    """

    def __init__(self, *, random: int | np.random.RandomState | None = None,
                 episode_steps: int = EPISODE_STEPS,
                 reset_noise_scale: float = RESET_NOISE_SCALE) -> None:
        if not (isinstance(episode_steps, int | np.integer) and episode_steps >= 1):
            raise ValueError(f"episode_steps must be an int >= 1, got {episode_steps!r}")
        if not (math.isfinite(reset_noise_scale) and reset_noise_scale >= 0):
            raise ValueError(f"reset_noise_scale must be finite and >= 0, "
                             f"got {reset_noise_scale!r}")
        super().__init__(random=random)
        self.episode_steps = int(episode_steps)
        self.reset_noise_scale = float(reset_noise_scale)
        self._x_before = 0.0

    def initialize_episode(self, physics: Physics) -> None:
        """Walker2d-v5's reset: ``qpos0 + U(-c, c)``, ``U(-c, c)`` with ``c = 0.005``."""
        c = self.reset_noise_scale
        model = physics.model
        # Same draw order as Gymnasium (qpos, then qvel), from the task's RandomState.
        qpos = model.qpos0 + self.random.uniform(low=-c, high=c, size=model.nq)
        qvel = self.random.uniform(low=-c, high=c, size=model.nv)
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = qvel
        self._x_before = qpos[_X]
        super().initialize_episode(physics)

    def action_spec(self, physics: Physics) -> specs.BoundedArray:
        """The command space [-1, 1]^6 in every scenario.

        A limited joint (``L<j>``) is a property of the robot, not of the policy's output:
        the same policy outputs [-1, 1] and MuJoCo clamps joint j's command to its reduced
        ``ctrlrange``.
        """
        return specs.BoundedArray(shape=(len(ACTUATORS),), dtype=np.float64,
                                  minimum=-1.0, maximum=1.0, name="\t".join(ACTUATORS))

    def before_step(self, action: Any, physics: Physics) -> None:
        """Remembers the torso x and sets the control."""
        self._x_before = physics.data.qpos[_X]
        super().before_step(action, physics)

    def get_observation(self, physics: Physics) -> collections.OrderedDict[str, np.ndarray]:
        """The observation dict of the domain contract.

        * ``observation`` (17,): ``qpos[1:]`` then ``clip(qvel, -10, 10)`` (Walker2d-v5);
        * ``behavior`` (6,): the true angles of joints j0..j5 (descriptor input);
        * ``x_position`` (1,): torso x (performance = final - initial).
        """
        data = physics.data
        obs = collections.OrderedDict()
        obs["observation"] = np.concatenate(
            [data.qpos[1:], np.clip(data.qvel, -VELOCITY_CLIP, VELOCITY_CLIP)])
        obs["behavior"] = data.qpos[_JOINTS].copy()
        obs["x_position"] = data.qpos[_X:_X + 1].copy()
        return obs

    def get_reward(self, physics: Physics) -> float:
        """Forward velocity + healthy bonus - control cost (Walker2d-v5's reward)."""
        data = physics.data
        dt = physics.timestep() * N_SUB_STEPS
        x_velocity = (data.qpos[_X] - self._x_before) / dt
        ctrl_cost = CTRL_COST_WEIGHT * np.sum(np.square(data.ctrl))
        healthy = HEALTHY_REWARD * float(physics.is_healthy())
        return float(FORWARD_REWARD_WEIGHT * x_velocity + healthy - ctrl_cost)

    def get_termination(self, physics: Physics) -> float | None:
        """Discount 0 when unhealthy, 1 at the episode's last step, else ``None``."""
        if not physics.is_healthy():
            return 0.0
        if physics.control_step() >= self.episode_steps:
            return 1.0
        return None


# --- descriptor (paper III-A-2) ---------------------------------------------------------
DESCRIPTOR_LABELS = ("d(0,3)", "d(1,4)", "d(2,5)", "s(0,3)", "s(1,4)", "s(2,5)")
_RIGHT = np.array([0, 1, 2])
_LEFT = np.array([3, 4, 5])


def raw_descriptor(behavior: np.ndarray) -> np.ndarray:
    """The paper's Walker2D descriptor (III-A-2) of one episode.

    ``[d(0,3), d(1,4), d(2,5), s(0,3), s(1,4), s(2,5)]`` with
    ``d(i,j) = sum_t |phi_j - phi_i|`` and ``s(i,j) = sum_t |phi_j + phi_i|``.

    Args:
        behavior: ``(T, 6)`` joint angles of joints j0..j5 (the ``"behavior"`` entries),
            one row per control step. The library passes the states *after* each of the
            episode's T control steps (not the reset state), so T is the episode length.

    Returns:
        The six raw sums, float64, shape ``(6,)``.

    Raises:
        ValueError: If ``behavior`` is not a finite ``(T, 6)`` array.
    """
    phi = np.asarray(behavior, dtype=np.float64)
    if phi.ndim != 2 or phi.shape[1] != len(ACTUATORS):
        raise ValueError(f"behavior must have shape (T, {len(ACTUATORS)}), got {phi.shape}")
    if not np.all(np.isfinite(phi)):
        raise ValueError("behavior has non-finite joint angles")
    right, left = phi[:, _RIGHT], phi[:, _LEFT]
    return np.concatenate([np.abs(left - right).sum(axis=0), np.abs(left + right).sum(axis=0)])


# Version 1 bounds, chosen by measurement before any policy was trained (docs/walker2d.md,
# "How the bounds were chosen"): low = 0, the value of a walker that
# keeps both legs alike or falls at once; high = the largest sum of the 161 scripted PD
# gaits that walked all 1000 steps, rounded up to the next 100. Kept so that maps made with
# them can be named; a saved map carries its own bounds and loads with them.
DESCRIPTOR_SPACE_V1 = DescriptorSpace.uniform(
    "walker2d_joint_sums", version=1,
    low=(0.0,) * 6, high=(700.0, 500.0, 600.0, 1400.0, 1300.0, 900.0), bins=5,
    labels=DESCRIPTOR_LABELS,
)
"""The first bounds, from scripted gaits (docs/walker2d.md, "How the bounds were chosen")."""

# Version 2 bounds, chosen from what trained policies reach: the 6,463 candidates that
# moved at least 2 m among the 12,000 map updates of a version-1 `long` run (seed 0),
# low = their 10th percentile rounded down to 50, high = their 90th rounded up to 50: of
# the percentile pairs tried, the one with the most elites of at least 5 m at the end
# that keeps at least version 1's elites of 10 m and more throughout
# (docs/walker2d.md, "Version 2").
DESCRIPTOR_SPACE = DescriptorSpace.uniform(
    "walker2d_joint_sums", version=2,
    low=(0.0, 0.0, 100.0, 0.0, 50.0, 200.0), high=(450.0, 950.0, 800.0, 550.0, 1050.0, 750.0),
    bins=5, labels=DESCRIPTOR_LABELS,
)
"""Bounds and 5-value quantisation of :func:`raw_descriptor` (see docs/walker2d.md)."""


# --- suite ------------------------------------------------------------------------------
SUITE = containers.TaggedTasks()

_FIXED_ENV_KWARGS = ("n_sub_steps", "control_timestep")


@SUITE.add("benchmarking")
def walk(*, scenario: str | Scenario = "N", random: int | np.random.RandomState | None = None,
         environment_kwargs: Mapping[str, Any] | None = None,
         **task_kwargs: Any) -> control.Environment:
    """The Walker2d-v5 walking task in a scenario (paper IV-B-2).

    Args:
        scenario: Scenario name or object (see :data:`SCENARIOS`), parsed once here.
        random: Seed or ``RandomState`` of the task (reset noise).
        environment_kwargs: Extra keyword arguments of ``control.Environment`` (e.g.
            ``flat_observation``); ``n_sub_steps`` / ``control_timestep`` are fixed at 4 /
            0.008 s and the episode length is the task's ``episode_steps``.
        **task_kwargs: Keyword arguments of :class:`Walk`.
    """
    environment_kwargs = dict(environment_kwargs or {})
    fixed = [k for k in _FIXED_ENV_KWARGS if k in environment_kwargs]
    if fixed:
        raise ValueError(f"walker2d: environment_kwargs may not set {fixed}: the domain "
                         f"fixes n_sub_steps={N_SUB_STEPS} (Walker2d-v5's frame skip)")
    scenario = SCENARIOS.parse(scenario)
    physics = Physics.from_xml_string(*get_model_and_assets(scenario))
    task = Walk(random=random, **task_kwargs)
    return control.Environment(physics, task, n_sub_steps=N_SUB_STEPS, **environment_kwargs)


def batched_task(batch: Any, envs: Any) -> Any:
    """The batched twin of :class:`Walk`: the same steps over the simulations of a
    ``mujoco.batch.Batch`` (:mod:`domains.common.batched`)."""
    from domains.walker2d.batched import BatchedWalk  # imports this module

    return BatchedWalk(batch, envs)


def load(task_name: str = "walk", *, scenario: str | Scenario = "N",
         random: int | np.random.RandomState | None = None,
         environment_kwargs: Mapping[str, Any] | None = None,
         **task_kwargs: Any) -> control.Environment:
    """Builds a Walker2D ``control.Environment`` by task name (domain contract).

    Args:
        task_name: A task of :data:`SUITE` (``"walk"``).
        scenario: Scenario name or object, e.g. ``"N"``, ``"L3"``, ``"H20"``, ``"S-5"``.
        random: Seed or ``RandomState`` of the task.
        environment_kwargs: Extra keyword arguments of ``control.Environment``.
        **task_kwargs: Keyword arguments of the task.

    Raises:
        ValueError: For an unknown task name.
        UnknownScenarioError: For an unknown scenario name.
    """
    if task_name not in SUITE:
        raise ValueError(f"walker2d: unknown task {task_name!r}; tasks: {sorted(SUITE)}")
    return SUITE[task_name](scenario=scenario, random=random,
                            environment_kwargs=environment_kwargs, **task_kwargs)
