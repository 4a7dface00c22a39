"""Hexapod domain: an 18-DoF PhantomX-like robot walking forward (paper Sec. IV-A-1).

dm_control suite style, following the domain contract (:mod:`domains.common.contract`):
:mod:`domains.hexapod.model` builds the model tree, :mod:`domains.hexapod.scenarios` holds
the scenarios, :mod:`domains.hexapod.terrain` the stairs; this module holds the
:class:`Physics` (measurements), the :class:`Walk` task (observation, reward, termination,
terrain and scenario per episode), :data:`SUITE` and :func:`load`.

Paper facts implemented here: action = 18 target joint angles in [-0.785, 0.785] rad for
position servos; timestep 0.01 s, one action every 5 timesteps, 1000 actions an episode;
observation (41) = body height (1), orientation quaternion (4), joint angles (18), leg
contacts (6), relative heights of 12 grid points below the robot (12); reward
``R = dx + s + w0 C - w1 ||tau||^2 - w2 ||phi||^2`` with w = (0.03, 0.0005, 0.05); the
episode ends when the robot falls or jumps above a height; performance = forward distance;
descriptor = stance-time fraction of each leg, quantised to {0, .25, .5, .75, 1}.
The reward's open units (dx, phi, tau) are read as :mod:`domains.hexapod.rewards` names them
(task option ``reward``, default ``"literal"``).
Choices the paper leaves open are documented where they are made and in docs/hexapod.md.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import mujoco as mj
import numpy as np
from dm_control import mujoco
from dm_control.rl import control
from dm_control.suite import base
from dm_control.utils import containers

from domains.common.descriptors import DescriptorSpace
from domains.common.scenarios import Scenario
from domains.hexapod import model as hexapod_model
from domains.hexapod import terrain as terrain_lib
from domains.hexapod.rewards import DEFAULT_REWARD, REWARD_READINGS, RewardReading, reward_reading
from domains.hexapod.scenarios import DEFAULT_SET, SCENARIOS

__all__ = [
    "CONTROL_TIMESTEP",
    "DEFAULT_REWARD",
    "DEFAULT_SET",
    "DESCRIPTOR_SPACE",
    "EPISODE_STEPS",
    "FALL_HEIGHT",
    "GRID_X",
    "GRID_Y",
    "JUMP_HEIGHT",
    "MeasurementIndices",
    "NETWORK",
    "N_SUB_STEPS",
    "OBSERVATION_SIZE",
    "RESET_NOISE",
    "REWARD_READINGS",
    "REWARD_WEIGHTS",
    "SCENARIOS",
    "SUITE",
    "SURVIVAL_REWARD",
    "TRAINING_TERRAIN",
    "UPRIGHT_MIN",
    "Physics",
    "RewardReading",
    "Walk",
    "batched_task",
    "get_model_and_assets",
    "load",
    "make_physics",
    "raw_descriptor",
    "resolve_terrain",
    "scan_terrain_contacts",
    "reward_reading",
]

EPISODE_STEPS = 1000
N_SUB_STEPS = 5
CONTROL_TIMESTEP = N_SUB_STEPS * hexapod_model.TIMESTEP  # 0.05 s
OBSERVATION_SIZE = 41
_N_JOINTS = 3 * hexapod_model.NUM_LEGS

NETWORK: dict[str, Any] = {
    "obs_dim": OBSERVATION_SIZE,
    "action_dim": _N_JOINTS,
    "action_low": -hexapod_model.CTRL_LIMIT,
    "action_high": hexapod_model.CTRL_LIMIT,
    "actor_hidden": (400, 400, 200),
    "critic_obs_units": 300,
    "critic_action_units": 100,
    "critic_hidden": (400, 200),
}
"""The paper's networks for the hexapod (Sec. IV-D): actor 400-400-200; the critic's
observation and action branches have 300 and 100 units, then 400-200."""

# Reward (paper Sec. IV-A-1): w0 on the contact count, w1 on ||tau||^2, w2 on ||phi||^2.
REWARD_WEIGHTS = (0.03, 0.0005, 0.05)
SURVIVAL_REWARD = 0.1

# Termination thresholds ("falls down ... or jumps above a certain height"); the neutral
# stance puts the body centre 0.197 m above the ground. Fell: the body plate touches the
# terrain, or its centre is less than FALL_HEIGHT above the terrain under it, or it is
# tilted by more than 60 degrees. Jumped: the centre is more than JUMP_HEIGHT above the
# terrain at every one of the 12 grid points (so stepping down a staircase, with the rear
# legs on a higher step, is no jump).
FALL_HEIGHT = 0.05  # m (the plate's half thickness is 0.0225 m)
JUMP_HEIGHT = 0.4  # m: twice the stance height; random actions reached 0.27 m (docs)
UPRIGHT_MIN = 0.5  # cos(60 degrees), the z component of the body's up axis

# The 12-point grid, in metres, in the body's yaw frame (x forward, y left), centred on the
# body centre: 4 rows along x by 3 along y, 0.1 m apart; it spans the body (0.27 x 0.23 m).
# Flattened x-major: (x0, y0), (x0, y1), (x0, y2), (x1, y0), ...
GRID_X = (-0.15, -0.05, 0.05, 0.15)
GRID_Y = (-0.1, 0.0, 0.1)
_GRID = np.array([(x, y) for x in GRID_X for y in GRID_Y])
_GRID_X, _GRID_Y = _GRID[:, 0].copy(), _GRID[:, 1].copy()

# Initial state: the neutral pose on flat ground, joints perturbed by U(-noise, noise) rad.
RESET_NOISE = 0.01
_START_CLEARANCE = 0.005  # m above the neutral stance height: settles in a few steps

# Training terrain name (paper IV-B-1: "trained ... on the random stairs").
TRAINING_TERRAIN = "stairs"

# Rays start this high (m): above any terrain (staircases are kept within +-4 m).
_RAY_TOP = 10.0
_DOWN = np.array([0.0, 0.0, -1.0])

DESCRIPTOR_SPACE = DescriptorSpace.uniform(
    "hexapod_stance_fraction", version=1, low=[0.0] * 6, high=[1.0] * 6, bins=5,
    labels=tuple(f"stance_fraction_leg{i}" for i in range(hexapod_model.NUM_LEGS)),
)

SUITE = containers.TaggedTasks()


def raw_descriptor(behavior: np.ndarray) -> np.ndarray:
    """Stance-time fraction of each leg over one episode (paper Sec. IV-A-1, F_n).

    Args:
        behavior: ``(T, 6)`` stack of the per-step ``"behavior"`` entries (true leg-contact
            booleans, 1.0 = in contact) of one episode, T >= 1.

    Returns:
        The 6 fractions in [0, 1]; quantise with ``DESCRIPTOR_SPACE.index``.

    Raises:
        ValueError: If the shape is not ``(T, 6)`` with T >= 1 or values are not finite.
    """
    behavior = np.asarray(behavior, dtype=np.float64)
    if behavior.ndim != 2 or behavior.shape[1] != hexapod_model.NUM_LEGS or len(behavior) < 1:
        raise ValueError(f"behavior must have shape (T >= 1, {hexapod_model.NUM_LEGS}), got "
                         f"{behavior.shape}")
    if not np.all(np.isfinite(behavior)):
        raise ValueError("behavior has non-finite values")
    return behavior.mean(axis=0)


@dataclasses.dataclass(frozen=True)
class MeasurementIndices:
    """Where :class:`Physics`' measurements read MuJoCo's arrays: the same in every model
    of the domain (the terrain moves boxes, it adds none).

    Attributes:
        torso_body: Body id of the torso.
        torso_geom: Geom id of the body plate.
        qpos_adr: ``qpos`` address of each of the 18 joints, in action order.
        sensor_idx: ``sensordata`` indices of the joints' force and torque sensors,
            (18 x 6) flattened in :meth:`Physics.joint_wrenches`' order.
        link_bodies: Body moved by each joint, in action order.
        terrain_geoms: Per geom, whether it is terrain.
        leg_of_geom: Per geom, the leg it belongs to, or -1.
        floor_z: Height of the floor (where no terrain ray hits).
        ray_group: The geom-group mask of the terrain rays.
    """

    torso_body: int
    torso_geom: int
    qpos_adr: np.ndarray
    sensor_idx: np.ndarray
    link_bodies: np.ndarray
    terrain_geoms: tuple[bool, ...]
    leg_of_geom: tuple[int, ...]
    floor_z: float
    ray_group: np.ndarray


def scan_terrain_contacts(data: Any, *, terrain: Sequence[bool], leg_of: Sequence[int],
                          torso: int) -> tuple[np.ndarray, bool]:
    """The legs touching the terrain (6,) and whether the body plate does, from the
    contacts of ``data`` (an ``MjData``); ``terrain``, ``leg_of`` and ``torso`` as in
    :class:`MeasurementIndices`. Shared by :class:`Physics` and the batched task."""
    legs = np.zeros(hexapod_model.NUM_LEGS)
    body = False
    # A plain loop: a step has a handful of contacts, fewer than numpy's overhead.
    for g1, g2 in data.contact.geom[: data.ncon].tolist():
        if terrain[g1]:
            g1, g2 = g2, g1
        elif not terrain[g2]:
            continue
        if leg_of[g1] >= 0:
            legs[leg_of[g1]] = 1.0
        elif g1 == torso:
            body = True
    return legs, body


class Physics(mujoco.Physics):
    """Hexapod physics with the measurements the task needs.

    The measurements read MuJoCo's raw ``MjModel``/``MjData`` structs, fetched once per
    compiled model rather than through dm_control's ``physics.model`` / ``physics.data``
    on every access (measured in docs/hexapod.md, "Speed"). Code outside this class uses
    the public methods below, ``physics.data`` and ``physics.named``.
    """

    def _reload_from_data(self, data: Any) -> None:
        # dm_control's hook, run whenever this physics gets new structs (construction,
        # copy, reload): fetch the structs and indices again.
        super()._reload_from_data(data)
        self._index()

    # A counter bumped whenever the state or the terrain may have changed through this
    # object, so that the task's per-step measurement cache cannot go stale.
    stamp: int = 0

    def step(self, nstep: int = 1) -> None:
        """Advances the simulation by ``nstep`` timesteps (dm_control's step)."""
        super().step(nstep)
        self.stamp += 1

    def forward(self) -> None:
        """Recomputes derived quantities (``mj_forward``); runs on every reset too."""
        super().forward()
        self.stamp += 1

    def _index(self) -> None:
        m = self.model.ptr
        # The raw MuJoCo structs, read by the measurements below (see the class docstring).
        self._m, self._d = m, self.data.ptr
        name = lambda kind, i: mj.mj_id2name(m, kind, i) or ""  # noqa: E731
        self._torso_body = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "torso")
        self._torso_geom = mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, "torso")
        self._is_terrain = m.geom_group == hexapod_model.TERRAIN_GROUP
        self._geom_leg = np.full(m.ngeom, -1, dtype=np.int64)
        for g in range(m.ngeom):
            body = name(mj.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g]))
            kind, _, leg = body.partition("_")
            if kind in hexapod_model.JOINT_KINDS and leg.isdigit():
                self._geom_leg[g] = int(leg)
        joints = [mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, n) for n in hexapod_model.joint_names()]
        self._qpos_adr = m.jnt_qposadr[joints]
        self._link_bodies = m.jnt_bodyid[joints]
        sensors = [mj.mj_name2id(m, mj.mjtObj.mjOBJ_SENSOR, f"{n}_{kind}")
                   for n in hexapod_model.joint_names() for kind in ("force", "torque")]
        self._sensor_idx = (m.sensor_adr[sensors][:, None] + np.arange(3)).ravel()
        boxes = [g for g in range(m.ngeom) if name(mj.mjtObj.mjOBJ_GEOM, g).startswith("step_")]
        self._boxes = terrain_lib.TerrainBoxes(m, np.array(boxes, dtype=np.int64))
        floor = mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, "floor")
        self._floor_z = float(m.geom_pos[floor, 2])
        self._group = np.zeros(mj.mjNGROUP, dtype=np.uint8)
        self._group[hexapod_model.TERRAIN_GROUP] = 1
        self._ray_geom = np.zeros(1, dtype=np.int32)
        self._terrain_list = self._is_terrain.tolist()
        self._leg_list = self._geom_leg.tolist()
        self._pnt = np.zeros(3)

    @property
    def indices(self) -> MeasurementIndices:
        """Where the measurements read MuJoCo's arrays (for the batched task)."""
        return MeasurementIndices(
            torso_body=self._torso_body, torso_geom=self._torso_geom,
            qpos_adr=self._qpos_adr.copy(), sensor_idx=self._sensor_idx.copy(),
            link_bodies=self._link_bodies.copy(), terrain_geoms=tuple(self._terrain_list),
            leg_of_geom=tuple(self._leg_list), floor_z=self._floor_z,
            ray_group=self._group.copy())

    # --- terrain -------------------------------------------------------------------------
    @property
    def terrain_boxes(self) -> terrain_lib.TerrainBoxes:
        """The step boxes of this model (capacity 0 on flat terrain)."""
        return self._boxes

    def set_terrain(self, steps: list[terrain_lib.Step]) -> None:
        """Places ``steps`` (boxes) on the floor; unused boxes are parked out of the way.

        Edits the model, so every ``MjData`` of this model sees the change.
        """
        self._boxes.write(steps)
        self.stamp += 1

    def terrain_heights(self, xy: np.ndarray) -> np.ndarray:
        """Terrain height (m) at each point ``xy`` (n, 2), by ``mj_ray`` straight down.

        Rays see only terrain geoms (geom group ``TERRAIN_GROUP``), so legs never hide it.
        """
        m, d, ray, group, geom = self._m, self._d, mj.mj_ray, self._group, self._ray_geom
        pnt, out = self._pnt, np.empty(len(xy))
        pnt[2] = _RAY_TOP
        for i, (x, y) in enumerate(xy.tolist()):
            pnt[0] = x
            pnt[1] = y
            dist = ray(m, d, pnt, _DOWN, group, 1, -1, geom)
            out[i] = _RAY_TOP - dist if dist >= 0 else self._floor_z
        return out

    # --- robot state -------------------------------------------------------------------
    def body_position(self) -> np.ndarray:
        """Body centre in the world (m)."""
        return self._d.xpos[self._torso_body].copy()

    def body_x(self) -> float:
        """x of the body centre (m): the forward position."""
        return float(self._d.xpos[self._torso_body, 0])

    def body_quaternion(self) -> np.ndarray:
        """Body orientation (w, x, y, z) in the world."""
        return self._d.xquat[self._torso_body].copy()

    def upright(self) -> float:
        """z component of the body's up axis (1 upright, 0 on its side, -1 upside down)."""
        return float(self._d.xmat[self._torso_body, 8])

    def yaw(self) -> float:
        """Heading of the body's forward (x) axis about world z (rad)."""
        xmat = self._d.xmat[self._torso_body]
        return float(np.arctan2(xmat[3], xmat[0]))

    def joint_angles(self) -> np.ndarray:
        """The 18 joint angles (rad), leg 0 coxa, femur, tibia, then leg 1, ..."""
        return self._d.qpos[self._qpos_adr].copy()

    def set_joint_angles(self, angles: np.ndarray) -> None:
        """Sets the 18 joint angles (rad), in the order of :meth:`joint_angles`."""
        self._d.qpos[self._qpos_adr] = angles

    def grid_points(self) -> np.ndarray:
        """World xy (12, 2) of the observation grid (body yaw frame, see ``GRID_X``)."""
        return self._points()[1:]

    def _points(self) -> np.ndarray:
        # Body centre, then the grid points: the grid turned by the body's heading.
        d, b = self._d, self._torso_body
        x, y = d.xpos[b, :2].tolist()
        c, s = d.xmat[b, [0, 3]].tolist()
        norm = math.hypot(c, s)
        c, s = (c / norm, s / norm) if norm > 1e-9 else (1.0, 0.0)  # pointing straight up
        out = np.empty((len(_GRID) + 1, 2))
        out[0] = x, y
        out[1:, 0] = x + c * _GRID_X - s * _GRID_Y
        out[1:, 1] = y + s * _GRID_X + c * _GRID_Y
        return out

    def body_and_grid_heights(self) -> tuple[float, np.ndarray]:
        """:meth:`body_height` and :meth:`grid_heights` with one batch of 13 rays."""
        z = self._d.xpos[self._torso_body, 2]
        h = z - self.terrain_heights(self._points())
        return float(h[0]), h[1:]

    def body_height(self) -> float:
        """Body-centre height above the terrain directly under it (m)."""
        p = self._d.xpos[self._torso_body]
        return float(p[2] - self.terrain_heights(p[None, :2])[0])

    def grid_heights(self) -> np.ndarray:
        """Height of the body centre above the terrain at each of the 12 grid points (m)."""
        return self._d.xpos[self._torso_body, 2] - self.terrain_heights(self.grid_points())

    def terrain_contacts(self) -> tuple[np.ndarray, bool]:
        """:meth:`leg_contacts` and :meth:`body_touches_terrain` from one pass over the
        contacts."""
        return scan_terrain_contacts(self._d, terrain=self._terrain_list,
                                     leg_of=self._leg_list, torso=self._torso_geom)

    def leg_contacts(self) -> np.ndarray:
        """1.0 for each leg any of whose links touches the terrain, else 0.0 (6,)."""
        return self.terrain_contacts()[0]

    def body_touches_terrain(self) -> bool:
        """Whether the body plate touches the terrain."""
        return self.terrain_contacts()[1]

    def joint_wrenches(self) -> np.ndarray:
        """Force (3) and torque (3) each joint transmits to its child link, (18, 6).

        MuJoCo's force/torque sensors at the joint anchors: the interaction wrench between
        the child body and its parent (``cfrc_int`` from ``mj_rnePostConstraint``, about
        the anchor), from the last physics substep.
        """
        return self._d.sensordata[self._sensor_idx].reshape(-1, 6)

    def link_external_wrenches(self) -> np.ndarray:
        """External wrench on the link each joint moves, (18, 6), in action order.

        MuJoCo's ``cfrc_ext`` (torque, then force; com-based, i.e. about the robot's centre
        of mass, world axes): the contact forces the terrain and the other legs exert on
        the link, from the same pass as :meth:`joint_wrenches` (``mj_rnePostConstraint``,
        which the model's force and torque sensors make MuJoCo run) at the last substep.
        """
        return self._d.cfrc_ext[self._link_bodies]

    def joint_wrench_norms(self) -> np.ndarray:
        """tau of the reward: sqrt(|F|^2 + |T|^2) of each joint's wrench (18,)."""
        return np.sqrt(np.sum(self.joint_wrenches() ** 2, axis=1))


def resolve_terrain(scenario: Scenario, terrain: str | None) -> str:
    """The terrain kind of a scenario and an optional ``terrain`` override.

    Args:
        scenario: The parsed scenario (its ``params["terrain"]``, default ``"flat"``).
        terrain: ``None`` (the scenario's own), ``"flat"`` or ``"stairs"`` (training).

    Raises:
        ValueError: For an unknown terrain, or an override of a staircase scenario.
    """
    own = scenario.params.get("terrain", "flat")
    if terrain is None:
        return terrain_lib.layout(own).kind
    if terrain not in ("flat", TRAINING_TERRAIN):
        raise ValueError(f"terrain must be None, 'flat' or {TRAINING_TERRAIN!r}, got "
                         f"{terrain!r}")
    if own == "staircase":
        raise ValueError(f"scenario {scenario.name!r} brings its own staircase terrain; "
                         f"terrain={terrain!r} would replace it (pass terrain=None)")
    return terrain


def get_model_and_assets(scenario: str | Scenario = "N", terrain: str | None = None
                         ) -> tuple[str, dict[str, bytes]]:
    """MJCF text (and no assets) of a scenario on a terrain (dm_control convention).

    Args:
        scenario: Scenario name or object; its ``mjcf_edit`` gets the ``dm_control.mjcf``
            tree of :func:`domains.hexapod.model.build_model`.
        terrain: As in :class:`Walk`.
    """
    scenario = SCENARIOS.parse(scenario)
    return hexapod_model.model_xml(scenario.mjcf_edit,
                                   terrain=resolve_terrain(scenario, terrain)), {}


def make_physics(scenario: str | Scenario = "N", terrain: str | None = None) -> Physics:
    """Compiles the hexapod of a scenario (toes edited before compiling) on a terrain.

    Args:
        scenario: Scenario name or object.
        terrain: As in :class:`Walk`.
    """
    xml, assets = get_model_and_assets(scenario, terrain)
    return Physics.from_xml_string(xml, assets)


class Walk(base.Task):
    """Walk forward along +x (paper Sec. IV-A-1) in one scenario.

    The task keeps per-episode state (previous x, step count, delayed observations): use one
    instance per physics. Each step follows dm_control's order ``before_step``,
    ``physics.step``, ``after_step``, ``get_reward``, ``get_observation``,
    ``get_termination``; the reward's survival term needs ``after_step`` to have run.

    Args:
        scenario: Scenario name or object (see :data:`SCENARIOS`).
        terrain: ``None`` for the scenario's own terrain (flat, or its staircase),
            ``"flat"``, or ``"stairs"`` for the training's random stairs (new each episode).
        reset_noise: Half-width (rad) of the uniform noise on the initial joint angles.
        stairs: Distributions of the random stairs.
        reward: Name of the reward's reading in :data:`REWARD_READINGS` (default
            ``"literal"``, the paper's text as written); only the reward depends on it.
        random: Seed or ``numpy.random.RandomState`` for terrain and initial state.

    Raises:
        ValueError: For an unknown terrain or reward reading, or a bad option.
    """

    def __init__(self, *, scenario: str | Scenario = "N", terrain: str | None = None,
                 reset_noise: float = RESET_NOISE,
                 stairs: terrain_lib.StairsConfig = terrain_lib.DEFAULT_STAIRS,
                 reward: str = DEFAULT_REWARD,
                 random: int | np.random.RandomState | None = None) -> None:
        super().__init__(random=random)
        self.reward_reading = reward_reading(reward)
        self.reward = reward
        self.scenario = SCENARIOS.parse(scenario)
        self.terrain = resolve_terrain(self.scenario, terrain)
        if self.terrain == "staircase" and not self.scenario.params.get("stair_amplitude"):
            raise ValueError(f"scenario {self.scenario.name!r} asks for a staircase but sets "
                             f"no positive params['stair_amplitude'] (m)")
        self.delay = int(self.scenario.params.get("delay", 0))
        if self.delay < 0:
            raise ValueError(f"delay must be >= 0 control steps, got {self.delay}")
        if not reset_noise >= 0:
            raise ValueError(f"reset_noise must be >= 0 rad, got {reset_noise}")
        self.reset_noise = float(reset_noise)
        self.stairs = stairs
        self.terrain_steps: list[terrain_lib.Step] = []
        self._history: collections.deque[np.ndarray] = collections.deque(maxlen=self.delay + 1)
        self._step = 0
        self._x_before = 0.0
        self._action = np.zeros(18)
        self._measured: dict[str, Any] = {}

    # --- episode -------------------------------------------------------------------------
    def initialize_episode(self, physics: Physics) -> None:
        """Draws this episode's terrain, then the initial pose (neutral, noisy joints)."""
        if self.terrain == "stairs":
            self.terrain_steps = terrain_lib.sample_random_stairs(self.random,
                                                                  config=self.stairs)
        elif self.terrain == "staircase":
            self.terrain_steps = terrain_lib.sample_staircase(
                self.random, float(self.scenario.params["stair_amplitude"]))
        else:
            self.terrain_steps = []
        if physics.terrain_boxes.capacity:
            physics.set_terrain(self.terrain_steps)
        elif self.terrain_steps:
            raise ValueError(f"terrain {self.terrain!r} needs step boxes; build the physics "
                             f"with make_physics(..., terrain={self.terrain!r})")
        data = physics.data
        data.qpos[:] = 0.0
        data.qpos[2] = hexapod_model.neutral_body_height() + _START_CLEARANCE
        data.qpos[3] = 1.0
        physics.set_joint_angles(self.random.uniform(-self.reset_noise, self.reset_noise,
                                                     size=_N_JOINTS))
        data.qvel[:] = 0.0
        data.ctrl[:] = 0.0
        self._history.clear()
        self._step = 0
        self._action = np.zeros(18)
        self._measured = {}
        # Not delegating to base.Task.initialize_episode: it calls after_step, which here
        # counts a control step, before the physics has even been forwarded.

    def before_step(self, action: np.ndarray, physics: Physics) -> None:
        """Sets the 18 joint targets (clipped to [-0.785, 0.785] rad) and remembers x."""
        action = np.asarray(getattr(action, "continuous_actions", action), dtype=np.float64)
        if action.shape != (18,):
            raise ValueError(f"action must have shape (18,), got {action.shape}")
        self._action = np.clip(action, -hexapod_model.CTRL_LIMIT, hexapod_model.CTRL_LIMIT)
        physics.set_control(self._action)
        self._x_before = physics.body_x()
        self._measured = {}

    def after_step(self, physics: Physics) -> None:
        """Counts the step; with a delay, records this step's true observation."""
        self._step += 1
        self._measured = {}
        if self.delay:
            self._history.append(self._true_observation(physics))

    # --- measurements (cached within a step) ---------------------------------------------
    def _measure(self, physics: Physics) -> dict[str, Any]:
        key = (id(physics), physics.stamp)
        if self._measured.get("key") != key:
            legs, body_contact = physics.terrain_contacts()
            height, grid = physics.body_and_grid_heights()
            fell = (body_contact or height < FALL_HEIGHT or physics.upright() < UPRIGHT_MIN)
            self._measured = {"key": key, "legs": legs, "height": height, "grid": grid,
                              "fell": fell,
                              "jumped": bool(grid.min() > JUMP_HEIGHT)}
        return self._measured

    def _true_observation(self, physics: Physics) -> np.ndarray:
        m = self._measure(physics)
        return np.concatenate([[m["height"]], physics.body_quaternion(),
                               physics.joint_angles(), m["legs"], m["grid"]])

    def get_observation(self, physics: Physics) -> collections.OrderedDict[str, np.ndarray]:
        """``observation`` (41, delayed in D<t>), true ``behavior`` (6), ``x_position`` (1).

        With a delay of t steps the observation at step k is the true one of step
        max(0, k - t): the first t steps of an episode repeat the initial observation.
        """
        if self.delay:
            if not self._history:  # episode start: the initial observation
                self._history.append(self._true_observation(physics))
            observation = self._history[0]
        else:
            observation = self._true_observation(physics)
        return collections.OrderedDict(
            observation=observation.copy(),
            behavior=self._measure(physics)["legs"].copy(),
            x_position=np.array([physics.body_x()]),
        )

    def terminated(self, physics: Physics) -> bool:
        """Whether the robot fell or jumped (see ``FALL_HEIGHT``, ``JUMP_HEIGHT``)."""
        m = self._measure(physics)
        return bool(m["fell"] or m["jumped"])

    def reward_terms(self, physics: Physics, *, reading: str | RewardReading | None = None
                     ) -> dict[str, float]:
        """The reward's terms of this step, unweighted: dx, s, C, ||tau||^2, ||phi||^2.

        Args:
            physics: The physics this task steps.
            reading: The reading of dx, tau and phi (a name of :data:`REWARD_READINGS` or a
                :class:`RewardReading`); ``None``: this task's own (``reward=``).
        """
        if reading is None:
            r = self.reward_reading
        elif isinstance(reading, RewardReading):
            r = reading
        else:
            r = reward_reading(reading)
        m = self._measure(physics)
        dx = physics.body_x() - self._x_before
        if r.progress == "velocity":
            dx = dx / CONTROL_TIMESTEP
        if r.tau == "joint":
            tau_sq = float(np.sum(physics.joint_wrenches() ** 2))
        elif r.tau == "joint_quartic":
            per_joint = np.sum(physics.joint_wrenches() ** 2, axis=1)
            tau_sq = float(per_joint @ per_joint)
        elif r.tau == "external":
            tau_sq = float(np.sum(physics.link_external_wrenches() ** 2))
        else:  # "external_clipped"
            tau_sq = float(np.sum(np.clip(physics.link_external_wrenches(), -1.0, 1.0) ** 2))
        phi = self._action if r.phi == "radians" else self._action / hexapod_model.CTRL_LIMIT
        return {
            "dx": dx,
            "survival": 0.0 if self.terminated(physics) else SURVIVAL_REWARD,
            "contacts": float(m["legs"].sum()),
            "tau_sq": tau_sq,
            "phi_sq": float(phi @ phi),
        }

    @staticmethod
    def combine(terms: Mapping[str, float]) -> float:
        """R = dx + s + w0 C - w1 ||tau||^2 - w2 ||phi||^2 of :meth:`reward_terms`."""
        w0, w1, w2 = REWARD_WEIGHTS
        return (terms["dx"] + terms["survival"] + w0 * terms["contacts"]
                - w1 * terms["tau_sq"] - w2 * terms["phi_sq"])

    def get_reward(self, physics: Physics) -> float:
        """R = dx + s + w0 C - w1 ||tau||^2 - w2 ||phi||^2 (paper Sec. IV-A-1), its terms
        read as the task's ``reward`` names (see :mod:`domains.hexapod.rewards`)."""
        return self.combine(self.reward_terms(physics))

    def get_termination(self, physics: Physics) -> float | None:
        """0.0 (discount) when the robot fell or jumped, else None."""
        return 0.0 if self.terminated(physics) else None


@SUITE.add("benchmarking")
def walk(*, scenario: str | Scenario = "N", random: int | np.random.RandomState | None = None,
         environment_kwargs: Mapping[str, Any] | None = None, **task_kwargs: Any
         ) -> control.Environment:
    """Walk forward; flat ground unless the scenario or ``terrain=`` says otherwise.

    ``terrain="stairs"`` is the paper's training (random stairs, new each episode).

    Args:
        scenario: Scenario name or object (see :data:`SCENARIOS`), parsed once here.
        random: Seed or ``numpy.random.RandomState`` of the task (terrain, initial state).
        environment_kwargs: Extra ``control.Environment`` arguments (default time limit:
            ``EPISODE_STEPS`` control steps).
        **task_kwargs: :class:`Walk` options (``terrain``, ``reset_noise``, ``stairs``,
            ``reward``).
    """
    scenario = SCENARIOS.parse(scenario)
    task = Walk(scenario=scenario, random=random, **task_kwargs)  # resolves the terrain
    physics = Physics.from_xml_string(hexapod_model.model_xml(scenario.mjcf_edit,
                                                              terrain=task.terrain))
    kwargs = {"time_limit": EPISODE_STEPS * CONTROL_TIMESTEP, "n_sub_steps": N_SUB_STEPS}
    kwargs.update(environment_kwargs or {})
    return control.Environment(physics, task, **kwargs)


def batched_task(batch: Any, envs: Any) -> Any:
    """The batched twin of :class:`Walk`: the same steps over the simulations of a
    ``mujoco.batch.Batch`` (:mod:`domains.common.batched`)."""
    from domains.hexapod.batched import BatchedWalk  # imports this module

    return BatchedWalk(batch, envs)


def load(task_name: str = "walk", *, scenario: str | Scenario = "N",
         random: int | np.random.RandomState | None = None,
         environment_kwargs: Mapping[str, Any] | None = None,
         **task_kwargs: Any) -> control.Environment:
    """Builds a hexapod environment by task name (domain contract; paper Sec. IV).

    Args:
        task_name: A task of :data:`SUITE` (``"walk"``).
        scenario: Scenario name (``"N"``, ``"T3"``, ``"T25"``, ``"D2"``, ``"S10"``, ...) or
            object; see :data:`SCENARIOS`.
        random: Seed or ``numpy.random.RandomState`` of the task (terrain, initial state).
        environment_kwargs: Extra ``control.Environment`` arguments.
        **task_kwargs: :class:`Walk` options (``terrain``, ``reset_noise``, ``stairs``,
            ``reward``); ``terrain="stairs"`` is the paper's training terrain, ``reward``
            a reading of :data:`REWARD_READINGS` (default ``"literal"``).

    Returns:
        A ``dm_control.rl.control.Environment``.

    Raises:
        ValueError: For an unknown task, terrain or reward reading, or a bad option.
        domains.common.UnknownScenarioError: For a bad scenario name.
    """
    if task_name not in SUITE:
        raise ValueError(f"unknown hexapod task {task_name!r}; allowed: {', '.join(SUITE)}")
    return SUITE[task_name](scenario=scenario, random=random,
                            environment_kwargs=environment_kwargs, **task_kwargs)
