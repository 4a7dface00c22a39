"""Walker2D domain: Gymnasium's Walker2d-v5 walker as a dm_control suite domain.

The MMPRL paper (Kume et al., Sec. III-A-2 and IV-B-2) trains the OpenAI Gym Walker2D and
tests adaptation in changed situations. This module gives that robot in dm_control suite
form (one XML, a :class:`Physics`, a :class:`Walk` task, constructors in :data:`SUITE`):

* physics identical to Gymnasium's ``Walker2d-v5`` (timestep 0.002 s, RK4, frame skip 4,
  so 0.008 s a control step; 1000 control steps an episode; gear 100; control range
  [-1, 1]; both feet friction 1.9; reset noise U(-0.005, 0.005) on qpos and qvel);
* the paper's scenarios, parsed by :data:`SCENARIOS` and applied to the MJCF tree before it
  is compiled: ``N``, ``L<j>`` (j in 0..5), ``H<l>`` (l > 0), ``S<d>`` (-90 < d < 90);
* the paper's behaviour descriptor (:func:`raw_descriptor`, :data:`DESCRIPTOR_SPACE`).

The task holds no per-episode state: the step counter is ``data.time`` and the torso x
before a control step is ``data.userdata[0]``. So one :class:`Walk` can serve many physics
copies (a batched evaluator steps them with ``mujoco.batch`` and calls ``before_step``,
``after_step``, ``get_reward``, ``get_termination`` and ``get_observation`` on each).
"""

from __future__ import annotations

import collections
import functools
import importlib.resources
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
from dm_control import mjcf, mujoco
from dm_control.rl import control
from dm_control.suite import base
from dm_control.utils import containers
from dm_env import specs

from domains.common.descriptors import DescriptorSpace
from domains.common.scenarios import Scenario, ScenarioRegistry, UnknownScenarioError

__all__ = [
    "ACTUATORS",
    "CONTROL_TIMESTEP",
    "DESCRIPTOR_LABELS",
    "DESCRIPTOR_SPACE",
    "EPISODE_STEPS",
    "N_SUB_STEPS",
    "SCENARIOS",
    "SUITE",
    "Physics",
    "UnknownScenarioError",
    "Walk",
    "get_model_xml",
    "load",
    "raw_descriptor",
    "walk",
]

# --- Walker2d-v5 constants (gymnasium/envs/mujoco/walker2d_v5.py) -----------------------
EPISODE_STEPS = 1000
"""Control steps of one episode (Gymnasium's TimeLimit; paper: 1000 time steps)."""
N_SUB_STEPS = 4
"""Physics steps per control step (Gymnasium's ``frame_skip``)."""
TIMESTEP = 0.002
"""Physics timestep in seconds (``<option timestep>`` of walker2d.xml)."""
CONTROL_TIMESTEP = TIMESTEP * N_SUB_STEPS
"""Seconds per control step, computed as Gymnasium's ``dt``."""
RESET_NOISE_SCALE = 5e-3
FORWARD_REWARD_WEIGHT = 1.0
HEALTHY_REWARD = 1.0
CTRL_COST_WEIGHT = 1e-3
HEALTHY_Z_RANGE = (0.8, 2.0)
HEALTHY_ANGLE_RANGE = (-1.0, 1.0)
VELOCITY_CLIP = 10.0

ACTUATORS = (
    "thigh_joint",
    "leg_joint",
    "foot_joint",
    "thigh_left_joint",
    "leg_left_joint",
    "foot_left_joint",
)
"""Actuated joints j0..j5 of the paper's Fig. 2 (j0-j2 right leg, j3-j5 left leg), which is
also the order of Gymnasium's action vector and of ``qpos[3:9]``."""

LIMITED_CTRLRANGE = (-0.01, 0.01)
"""Control range of the limited joint in scenario ``L<j>`` (paper IV-B-2)."""
TORSO_RADIUS = 0.05
"""Radius of the torso capsule (the paper's "head") in scenario ``N``."""
GRAVITY = 9.81
"""Magnitude of gravity (MuJoCo's default), kept by the slope scenarios."""

# qpos layout: rootx, rootz, rooty, then the six actuated joints.
_X, _Z, _ANGLE = 0, 1, 2
_JOINTS = slice(3, 9)
# data.userdata slot that holds the torso x before the current control step.
_X_BEFORE = 0


# --- model ------------------------------------------------------------------------------
def _base_xml() -> str:
    return importlib.resources.files(__package__).joinpath("walker2d.xml").read_text()


def _limit_actuator(root: mjcf.RootElement, *, actuator: str,
                    ctrlrange: tuple[float, float]) -> None:
    root.find("actuator", actuator).ctrlrange = ctrlrange


def _set_torso_radius(root: mjcf.RootElement, *, radius: float) -> None:
    geom = root.find("geom", "torso_geom")
    # size = (radius, half-length); mass and inertia follow from density at compile time.
    geom.size = (radius, geom.size[1])


def _set_gravity(root: mjcf.RootElement, *, gravity: tuple[float, float, float]) -> None:
    root.option.gravity = gravity


def get_model_xml(scenario: str | Scenario = "N") -> str:
    """MJCF text of the walker in a scenario (paper IV-B-2), ready to compile.

    The base model is parsed with ``dm_control.mjcf``, the scenario's ``mjcf_edit`` is
    applied to the tree, and the tree is written back; the texts of the built-in scenarios
    are cached by name.

    Args:
        scenario: A scenario name (``"N"``, ``"L3"``, ``"H20"``, ``"S-5"``, ...) or a
            :class:`~domains.common.scenarios.Scenario`, e.g. one of a user-registered form.

    Raises:
        UnknownScenarioError: If the name matches no registered form.
    """
    scenario = SCENARIOS.parse(scenario)
    if scenario.kind in _BUILT_IN_KINDS and SCENARIOS.parse(scenario.name) == scenario:
        return _built_in_xml(scenario.name)
    return _edited_xml(scenario)


def _edited_xml(scenario: Scenario) -> str:
    root = mjcf.from_xml_string(_base_xml())
    if scenario.mjcf_edit is not None:
        scenario.mjcf_edit(root)
    return root.to_xml_string()


@functools.lru_cache(maxsize=64)
def _built_in_xml(name: str) -> str:
    return _edited_xml(SCENARIOS.parse(name))


# --- scenarios --------------------------------------------------------------------------
_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"


def _canonical(x: float) -> str:
    """Shortest text of a float that round-trips, without a trailing ``.0``."""
    text = repr(float(x) + 0.0)  # + 0.0 turns -0.0 into 0.0
    return text[:-2] if text.endswith(".0") else text


def _finite(text: str, what: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {text!r}")
    return value


def _normal(_: re.Match[str]) -> Scenario:
    return Scenario(name="N", kind="normal", params={},
                    description="intact walker on flat ground (the training situation)")


def _limited_joint(match: re.Match[str]) -> Scenario:
    joint = int(match.group(1))
    if not 0 <= joint < len(ACTUATORS):
        raise ValueError(f"joint index must be in 0..{len(ACTUATORS) - 1}, got {joint}")
    actuator = ACTUATORS[joint]
    return Scenario(
        name=f"L{joint}", kind="limited_joint",
        params={"joint": joint, "actuator": actuator, "ctrlrange": LIMITED_CTRLRANGE},
        description=f"control range of joint {joint} ({actuator}) limited to "
                    f"[{LIMITED_CTRLRANGE[0]}, {LIMITED_CTRLRANGE[1]}]",
        mjcf_edit=functools.partial(_limit_actuator, actuator=actuator,
                                    ctrlrange=LIMITED_CTRLRANGE),
    )


def _head_size(match: re.Match[str]) -> Scenario:
    size = _finite(match.group(1), "head size l")
    if not size > 0:
        raise ValueError(f"head size l must be > 0, got {match.group(1)}")
    radius = size / 10 * TORSO_RADIUS
    return Scenario(
        name=f"H{_canonical(size)}", kind="head_size",
        params={"l": size, "radius": radius},
        description=f"torso (head) capsule radius {radius:.6g} m = {size:g}/10 * "
                    f"{TORSO_RADIUS}; its mass follows from density",
        mjcf_edit=functools.partial(_set_torso_radius, radius=radius),
    )


def _slope_word(degrees: float) -> str:
    return "uphill" if degrees > 0 else "downhill" if degrees < 0 else "flat"


def _slope(match: re.Match[str]) -> Scenario:
    degrees = _finite(match.group(1), "slope d") + 0.0  # + 0.0: no -0.0
    if not -90.0 < degrees < 90.0:
        raise ValueError(f"slope d must be in (-90, 90) degrees, got {match.group(1)}")
    rad = math.radians(degrees)
    # Walking up a slope of d degrees, seen in the slope's frame: gravity keeps its
    # magnitude and gains a backward (-x) component for d > 0 (uphill).
    gravity = (-GRAVITY * math.sin(rad) + 0.0, 0.0, -GRAVITY * math.cos(rad))
    return Scenario(
        name=f"S{_canonical(degrees)}", kind="slope",
        params={"degrees": degrees, "gravity": gravity},
        description=f"{_slope_word(degrees)} slope of {abs(degrees):g} degrees, simulated by "
                    f"tilting gravity {degrees:g} degrees in the x-z plane",
        mjcf_edit=functools.partial(_set_gravity, gravity=gravity),
    )


_BUILT_IN_KINDS = frozenset({"normal", "limited_joint", "head_size", "slope"})

SCENARIOS = ScenarioRegistry(
    "walker2d",
    default_set=("N", "L0", "L1", "L2", "L3", "L4", "L5", "H5", "H8", "H15", "H20",
                 "S-10", "S-5", "S5", "S10"),
)
"""Walker2D scenarios of the paper (IV-B-2); ``default_set`` is the list of its Fig. 8."""
SCENARIOS.register("normal", r"N", _normal, usage="N (intact)")
SCENARIOS.register("limited_joint", r"L(\d+)", _limited_joint,
                   usage="L<j>, j in 0..5 (joint j's control range limited to [-0.01, 0.01])")
SCENARIOS.register("head_size", rf"H({_NUMBER})", _head_size,
                   usage="H<l>, real l > 0 (torso capsule radius l/10 * 0.05 m)")
SCENARIOS.register("slope", rf"S({_NUMBER})", _slope,
                   usage="S<d>, real d in (-90, 90) (slope of d degrees, d > 0 uphill)")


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

    def initialize_episode(self, physics: Physics) -> None:
        """Walker2d-v5's reset: ``qpos0 + U(-c, c)``, ``U(-c, c)`` with ``c = 0.005``."""
        c = self.reset_noise_scale
        model = physics.model
        # Same draw order as Gymnasium (qpos, then qvel), from the task's RandomState.
        qpos = model.qpos0 + self.random.uniform(low=-c, high=c, size=model.nq)
        qvel = self.random.uniform(low=-c, high=c, size=model.nv)
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = qvel
        physics.data.userdata[_X_BEFORE] = qpos[_X]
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
        """Remembers the torso x (in ``data.userdata``) and sets the control."""
        physics.data.userdata[_X_BEFORE] = physics.data.qpos[_X]
        super().before_step(action, physics)

    def get_observation(self, physics: Physics) -> collections.OrderedDict[str, np.ndarray]:
        """The domain contract's observation dict.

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
        x_velocity = (data.qpos[_X] - data.userdata[_X_BEFORE]) / dt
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


# Version 1 bounds, chosen by measurement (docs/walker2d.md, made by
# benchmarks/walker2d_descriptor_bounds.py): low = 0, the value of a walker that keeps both
# legs alike or falls at once; high = the largest sum of the 161 scripted PD gaits that
# walked all 1000 steps, rounded up to the next 100. Sums grow with episode length, so
# early falls land in the low cells. To be revisited with trained policies (bump version).
DESCRIPTOR_SPACE = DescriptorSpace.uniform(
    "walker2d_joint_sums", version=1,
    low=(0.0,) * 6, high=(700.0, 500.0, 600.0, 1400.0, 1300.0, 900.0), bins=5,
    labels=DESCRIPTOR_LABELS,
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
        scenario: Scenario name or object (see :data:`SCENARIOS`).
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
    physics = Physics.from_xml_string(get_model_xml(scenario))
    task = Walk(random=random, **task_kwargs)
    return control.Environment(physics, task, n_sub_steps=N_SUB_STEPS, **environment_kwargs)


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

