"""A planar two-legged crawler: a user's own robot as an MMPRL domain (docs/domains.md).

Copy this directory to start a robot of your own. It is one MJCF file (``crawler.xml``)
and this one module, in the shape of a dm_control suite domain, with every member of the
domain contract (:mod:`domains.common.contract`, docs/domains.md "The contract"):

* :class:`Physics` and the :class:`Crawl` task: walk forward; reward = forward velocity
  minus a small control cost; the performance the map keeps is the distance walked, final
  minus initial ``x_position``; an episode fails (discount 0) when the body flips over;
* :data:`SCENARIOS`: ``N`` (intact) and ``L<j>`` (joint j locked), the damage M-BOA
  adapts to;
* the behaviour descriptor: how often each foot touches the floor (:func:`raw_descriptor`
  on a 10 x 10 grid, :data:`DESCRIPTOR_SPACE`);
* small :data:`NETWORK` sizes, so that a map of a few minutes on a laptop fills cells;
* :data:`OBSERVATION_LAYOUT`, the named parts of the observation that
  ``recipes/export_policy.py`` writes into ``policy.json``.

The last line registers the domain, so the recipes take it with
``--plugin examples/crawler/crawler.py --domain crawler`` (docs/domains.md, "An example
robot"). A plugin file is imported by path, not as a package: keep it one module and find
files next to it through ``__file__``.
"""

from __future__ import annotations

import collections
import functools
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from dm_control import mjcf, mujoco
from dm_control.rl import control
from dm_control.suite import base
from dm_control.utils import containers
from dm_env import specs

from domains.common import (
    DescriptorSpace,
    MjcfEdit,
    Scenario,
    ScenarioRegistry,
    cacheable_edit,
    register_domain,
)

# --- constants --------------------------------------------------------------------------
ACTUATORS = ("front_hip", "front_knee", "back_hip", "back_knee")
"""Actuated joints j0..j3, in the order of the action vector and of ``qpos[3:7]``."""
ACTION_MEANING = "motor commands in [-1, 1], gear 5 (N m = 5 x command)"
"""What the action's numbers command (exported into policy.json beside ACTUATORS)."""
FEET = ("front_foot", "back_foot")
"""The geoms whose floor contacts make the behaviour descriptor."""
N_SUB_STEPS = 4
"""Physics steps (0.005 s, crawler.xml) per control step."""
CONTROL_TIMESTEP = 0.005 * N_SUB_STEPS
"""Seconds per control step (the exported policy's control period)."""
EPISODE_STEPS = 250
"""Control steps of one episode: 5 s of simulated time."""
VELOCITY_CLIP = 10.0
"""The observation clips joint velocities to [-10, 10]."""
FLIP_ANGLE = 1.5
"""The body has flipped over (the episode fails) once |pitch| exceeds this (rad)."""
CTRL_COST_WEIGHT = 1e-2
RESET_NOISE = 0.01
LOCK_RANGE = (-0.01, 0.01)
"""Joint range of a locked joint in scenario ``L<j>`` (rad)."""

_X, _Z, _PITCH = 0, 1, 2  # qpos of rootx, rootz, rooty; the joints follow
_JOINTS = slice(3, 3 + len(ACTUATORS))

OBSERVATION_LAYOUT: list[dict[str, Any]] = [
    {"name": "body_z", "start": 0, "stop": 1, "meaning": "body height qpos[1] (m)"},
    {"name": "body_pitch", "start": 1, "stop": 2, "meaning": "body pitch qpos[2] (rad)"},
    {"name": "joint_angles", "start": 2, "stop": 6,
     "meaning": f"angles of {', '.join(ACTUATORS)} (rad)"},
    {"name": "velocities", "start": 6, "stop": 13,
     "meaning": "qvel of rootx, rootz, rooty and the joints, clipped to [-10, 10]",
     "clip": [-VELOCITY_CLIP, VELOCITY_CLIP]},
    {"name": "foot_contacts", "start": 13, "stop": 15,
     "meaning": "1.0 when the front / back foot touches the floor, else 0.0"},
]
"""Named slices of the observation (``mmprl_rl.export.observation_layout`` reads it)."""
OBSERVATION_SIZE = OBSERVATION_LAYOUT[-1]["stop"]

NETWORK: dict[str, Any] = {
    "obs_dim": OBSERVATION_SIZE,
    "action_dim": len(ACTUATORS),
    "action_low": -1.0,
    "action_high": 1.0,
    "actor_hidden": (32, 32),
    "critic_obs_units": 32,
    "critic_action_units": 8,
    "critic_hidden": (64, 32),
}
"""Actor and critic sizes (the fields of ``mmprl_rl.networks.NetworkConfig``): small, so
that DDPG trains quickly on a laptop."""


# --- model and scenarios ----------------------------------------------------------------
def lock_joint(root: mjcf.RootElement, *, joint: str) -> None:
    """Locks a joint near 0 by narrowing its range (scenario ``L<j>``)."""
    root.find("joint", joint).range = LOCK_RANGE


@functools.lru_cache(maxsize=16)
def _xml(edit: Callable[[mjcf.RootElement], None] | None) -> str:
    root = mjcf.from_path(str(Path(__file__).with_name("crawler.xml")))
    if edit is not None:
        edit(root)
    return root.to_xml_string()


def get_model_and_assets(scenario: str | Scenario = "N") -> tuple[str, dict[str, bytes]]:
    """MJCF text (and no assets) of the crawler in a scenario (dm_control convention)."""
    edit = SCENARIOS.parse(scenario).mjcf_edit
    # An MjcfEdit is equal by value, so its text is built once (docs/domains.md).
    return (_xml(edit) if cacheable_edit(edit) else _xml.__wrapped__(edit)), {}


def _normal(_: Any) -> Scenario:
    return Scenario("N", "normal", {}, "intact crawler on flat ground (training)")


def _locked(match: Any) -> Scenario:
    j = int(match.group(1))
    if not 0 <= j < len(ACTUATORS):
        raise ValueError(f"joint index must be in 0..{len(ACTUATORS) - 1}, got {j}")
    return Scenario(f"L{j}", "locked_joint", {"joint": j, "range": LOCK_RANGE},
                    f"joint {j} ({ACTUATORS[j]}) locked to {LOCK_RANGE} rad",
                    MjcfEdit.of(lock_joint, joint=ACTUATORS[j]))


SCENARIOS = ScenarioRegistry("crawler", default_set=("N", "L0", "L1", "L2", "L3"))
"""Scenario names: ``N`` and ``L<j>``; ``default_set`` is ``--all-scenarios``' list."""
SCENARIOS.register("normal", r"N", _normal, usage="N (intact)")
SCENARIOS.register("locked_joint", r"L(\d+)", _locked,
                   usage="L<j>, j in 0..3 (joint j locked near 0)")


# --- physics and task -------------------------------------------------------------------
class Physics(mujoco.Physics):
    """The crawler's physics with the measurements the task reads."""

    def x_position(self) -> float:
        """Body x in metres (forward)."""
        return float(self.data.qpos[_X])

    def body_height(self) -> float:
        """Body z in metres."""
        return float(self.data.qpos[_Z])

    def pitch(self) -> float:
        """Body pitch in radians."""
        return float(self.data.qpos[_PITCH])

    def joint_angles(self) -> np.ndarray:
        """Angles of j0..j3 in radians, a copy."""
        return self.data.qpos[_JOINTS].copy()

    def foot_contacts(self) -> np.ndarray:
        """``[front, back]``: 1.0 where that foot touches the floor, else 0.0."""
        floor = self.model.name2id("floor", "geom")
        feet = [self.model.name2id(name, "geom") for name in FEET]
        touching = np.zeros(len(FEET))
        contacts = self.data.contact
        for g1, g2 in zip(contacts.geom1, contacts.geom2, strict=True):
            for i, foot in enumerate(feet):
                if {int(g1), int(g2)} == {floor, foot}:
                    touching[i] = 1.0
        return touching


class Crawl(base.Task):
    """Crawl forward. Reward each control step: forward velocity - 0.01 * ||a||^2.

    Args:
        random: Seed or ``numpy.random.RandomState`` of the reset noise (the library
            reseeds it in place, docs/domains.md "Seeding").
        episode_steps: Control steps of an episode.
    """

    def __init__(self, *, random: int | np.random.RandomState | None = None,
                 episode_steps: int = EPISODE_STEPS) -> None:
        super().__init__(random=random)
        self.episode_steps = int(episode_steps)
        self._x_before = 0.0

    def initialize_episode(self, physics: Physics) -> None:
        """Small uniform noise on the joint angles; the crawler then falls onto its feet."""
        qpos = physics.model.qpos0.copy()
        qpos[_JOINTS] += self.random.uniform(-RESET_NOISE, RESET_NOISE, len(ACTUATORS))
        physics.data.qpos[:] = qpos
        physics.data.qvel[:] = 0.0
        self._x_before = physics.x_position()
        super().initialize_episode(physics)

    def action_spec(self, physics: Physics) -> specs.BoundedArray:
        """Motor commands in [-1, 1]^4 in every scenario (a locked joint ignores its)."""
        return specs.BoundedArray((len(ACTUATORS),), np.float64, -1.0, 1.0,
                                  name="\t".join(ACTUATORS))

    def before_step(self, action: Any, physics: Physics) -> None:
        """Remembers x for the reward and sets the controls."""
        self._x_before = physics.x_position()
        super().before_step(action, physics)

    def get_observation(self, physics: Physics) -> collections.OrderedDict[str, np.ndarray]:
        """The three entries of the domain contract (docs/domains.md, "Observation")."""
        data = physics.data
        contacts = physics.foot_contacts()
        obs = collections.OrderedDict()
        obs["observation"] = np.concatenate(
            [data.qpos[1:], np.clip(data.qvel, -VELOCITY_CLIP, VELOCITY_CLIP), contacts])
        obs["behavior"] = contacts  # the descriptor's per-step input, true values
        obs["x_position"] = data.qpos[_X:_X + 1].copy()
        return obs

    def get_reward(self, physics: Physics) -> float:
        """Forward velocity minus the control cost."""
        velocity = (physics.x_position() - self._x_before) / CONTROL_TIMESTEP
        return float(velocity - CTRL_COST_WEIGHT * np.sum(np.square(physics.data.ctrl)))

    def get_termination(self, physics: Physics) -> float | None:
        """Discount 0 once flipped over (failure), 1 at the time limit, else ``None``."""
        if abs(physics.pitch()) > FLIP_ANGLE:
            return 0.0
        steps = round(float(physics.data.time) / CONTROL_TIMESTEP)
        return 1.0 if steps >= self.episode_steps else None


# --- behaviour descriptor ---------------------------------------------------------------
DESCRIPTOR_SPACE = DescriptorSpace.uniform(
    "crawler_foot_contact", version=1, low=(0.0, 0.0), high=(1.0, 1.0), bins=10,
    labels=("front foot on floor", "back foot on floor"))
"""Fractions of the episode's steps each foot touches the floor, 10 bins each."""


def raw_descriptor(behavior: np.ndarray) -> np.ndarray:
    """Fraction of steps each foot touches the floor, from the ``(T, 2)`` contact rows."""
    rows = np.asarray(behavior, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != len(FEET) or len(rows) == 0:
        raise ValueError(f"behavior must have shape (T >= 1, {len(FEET)}), got {rows.shape}")
    return rows.mean(axis=0)


# --- suite ------------------------------------------------------------------------------
SUITE = containers.TaggedTasks()


# The library builds a domain's environments with the first task of its SUITE
# (mmprl_rl.sim.envs.make_dm_env), the domain contract's default.
@SUITE.add()
def crawl(*, scenario: str | Scenario = "N", random: int | np.random.RandomState | None = None,
          environment_kwargs: Mapping[str, Any] | None = None,
          **task_kwargs: Any) -> control.Environment:
    """The crawling task in a scenario (parsed once here)."""
    scenario = SCENARIOS.parse(scenario)
    physics = Physics.from_xml_string(*get_model_and_assets(scenario))
    task = Crawl(random=random, **task_kwargs)
    return control.Environment(physics, task, n_sub_steps=N_SUB_STEPS,
                               **dict(environment_kwargs or {}))


def load(task_name: str = "crawl", *, scenario: str | Scenario = "N",
         random: int | np.random.RandomState | None = None,
         environment_kwargs: Mapping[str, Any] | None = None,
         **task_kwargs: Any) -> control.Environment:
    """Builds a crawler environment by task name (domain contract)."""
    if task_name not in SUITE:
        raise ValueError(f"crawler: unknown task {task_name!r}; tasks: {sorted(SUITE)}")
    return SUITE[task_name](scenario=scenario, random=random,
                            environment_kwargs=environment_kwargs, **task_kwargs)


# Checks this module against the contract and makes ``--domain crawler`` known.
register_domain("crawler", sys.modules[__name__])
