"""MJCF builder of the 18-DoF PhantomX-like hexapod (paper Sec. IV-A-1, Fig. 2).

The paper's robot is the HumaRobotics ``phantomx_description`` model. This module builds a
model of the same layout from its published numbers, instead of converting the URDF, because
the URDF's inertia values are not physical (e.g. 5e-3 kg m^2 for a 24 g link) and its
meshes are not needed for contact: here MuJoCo computes every inertia from the geoms. The
model is a ``dm_control.mjcf`` tree (:func:`build_model`), the type every scenario's
``mjcf_edit`` gets in every domain; :func:`model_xml` writes it as text to compile.

Frames and conventions (the docs page ``docs/hexapod.md`` has a figure):

* World: forward is +x, up is +z, the robot's left is +y.
* Legs are numbered as in the paper's Fig. 2 (a view from above with forward pointing down
  the page; legs 0, 1, 2 on the page's left, i.e. the robot's right side):
  0 front right, 1 middle right, 2 rear right, 3 front left, 4 middle left, 5 rear left.
  Legs 0, 2, 4 and 1, 3, 5 are the two tripods.
* Each leg frame has its x axis pointing outward along the leg (yaw -45, -90, -135, +45,
  +90, +135 degrees for legs 0..5).
* Joints, all hinges with zero at the neutral pose (coxa straight out, femur horizontal,
  tibia vertical): a positive coxa angle swings the foot forward (+x) on every leg (the
  left legs' coxa axis is mirrored), a positive femur angle lifts the knee, a positive tibia
  angle swings the foot outward.
* Angles are radians (``<compiler angle="radian"/>``; MJCF's default is degrees).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

from dm_control import mjcf

from domains.common.scenarios import cacheable_edit
from domains.hexapod import terrain as terrain_lib

__all__ = [
    "ACTUATOR_FORCE_LIMIT",
    "ACTUATOR_KP",
    "BODY_MASS",
    "BODY_SIZE",
    "CTRL_LIMIT",
    "JOINT_ARMATURE",
    "JOINT_DAMPING",
    "JOINT_KINDS",
    "LEG_MOUNTS",
    "LEG_NAMES",
    "LINK_MASS",
    "NUM_LEGS",
    "STUB_LENGTH",
    "TIBIA_LENGTH",
    "TIMESTEP",
    "TERRAIN_GROUP",
    "LegMount",
    "build_model",
    "joint_names",
    "model_xml",
    "neutral_body_height",
    "shorten_toes",
]

NUM_LEGS = 6
JOINT_KINDS = ("coxa", "femur", "tibia")

# Body: the PhantomX plate is about 0.27 x 0.23 x 0.045 m and 0.976 kg (URDF MP_BODY).
BODY_SIZE = (0.27, 0.23, 0.045)
BODY_MASS = 0.98
# Hexagonal outline (x, y) of the body plate, enclosing the six coxa mounts.
_BODY_OUTLINE = ((0.135, -0.07), (0.135, 0.07), (0.0, 0.115), (-0.135, 0.07),
                 (-0.135, -0.07), (0.0, -0.115))

# Leg segments (URDF: coxa 0.054 m; femur 0.0645 m along and 0.0145 m below the femur axis).
COXA_LENGTH = 0.054
FEMUR_LENGTH = 0.0645
FEMUR_DROP = 0.0145
# The tibia (the paper's "toe", the last link) runs from the knee axis to the centre of
# the rounded foot. 0.175 m instead of the real ~0.16 m puts the body centre at the
# paper's 0.2 m in the neutral pose (see neutral_body_height()).
TIBIA_LENGTH = 0.175
COXA_RADIUS = 0.015
FEMUR_RADIUS = 0.012
TIBIA_RADIUS = 0.010
# Scenario T<x>: the toe is replaced by a 1 mm link (paper Sec. IV-B-1).
STUB_LENGTH = 0.001
# Every URDF link weighs 0.0244 kg; the coxa is two URDF links (c1, c2) fused by a fixed
# joint, so one leg weighs 4 x 0.0244 kg and the robot 0.98 + 24 x 0.0244 = 1.56 kg.
LINK_MASS = 0.024357719
_COXA_MASS = 2 * LINK_MASS
MOUNT_Z = 0.001116

# Actuation (AX-12 servos): position servos, targets in [-0.785, 0.785] rad (paper).
CTRL_LIMIT = 0.785
ACTUATOR_KP = 10.0  # N m / rad; holding the pose takes 0.15 N m at a femur.
ACTUATOR_FORCE_LIMIT = 1.5  # N m, the AX-12's stall torque.
# Rotor inertia reflected through the gearbox. Without it the 24 g links make the joint
# dynamics far too fast for a 0.01 s step and every integrator diverges (SPEC probe).
JOINT_ARMATURE = 0.005  # kg m^2
# About stall torque / no-load speed (1.5 N m / 6 rad/s): keeps joint speeds near the
# servo's ~6 rad/s under random targets.
JOINT_DAMPING = 0.25  # N m s / rad
# Joint ranges: wider than the target range so a position servo never drives into them,
# narrow enough that links cannot fold through each other or the body.
JOINT_RANGES = {"coxa": (-1.0, 1.0), "femur": (-1.6, 1.6), "tibia": (-1.6, 1.6)}

TIMESTEP = 0.01  # s (paper)

# Collision bits. Terrain collides with everything; the body collides only with terrain;
# a leg collides with terrain and with its two neighbours around the body (legs in the
# cycle 0-1-2-5-4-3 alternate between two bits, so neighbours differ, same-bit legs skip).
_BIT_TERRAIN = 1
_BIT_BODY = 8
_BIT_LEG = (2, 4)
_LEG_CYCLE = (0, 1, 2, 5, 4, 3)
# Geom group of terrain geoms (visible in renders by default); observation rays see only
# this group, the robot is in group 0.
TERRAIN_GROUP = 2


@dataclass(frozen=True)
class LegMount:
    """Where a leg's coxa joint sits on the body.

    Attributes:
        name: Short name, e.g. ``"front_right"``.
        x: Mount x in the body frame (m).
        y: Mount y in the body frame (m).
        yaw: Direction of the leg's outward x axis (rad, about +z).
        side: +1 on the robot's right (-y), -1 on its left: sign of the coxa axis so that a
            positive coxa angle swings every foot forward.
    """

    name: str
    x: float
    y: float
    yaw: float
    side: int


LEG_MOUNTS: tuple[LegMount, ...] = (
    LegMount("front_right", 0.1248, -0.06164, -math.pi / 4, 1),
    LegMount("middle_right", 0.0, -0.1034, -math.pi / 2, 1),
    LegMount("rear_right", -0.1248, -0.06164, -3 * math.pi / 4, 1),
    LegMount("front_left", 0.1248, 0.06164, math.pi / 4, -1),
    LegMount("middle_left", 0.0, 0.1034, math.pi / 2, -1),
    LegMount("rear_left", -0.1248, 0.06164, 3 * math.pi / 4, -1),
)
LEG_NAMES = tuple(m.name for m in LEG_MOUNTS)


def joint_names() -> tuple[str, ...]:
    """The 18 joint names in qpos / actuator order: leg 0 coxa, femur, tibia, leg 1, ..."""
    return tuple(f"{kind}_{leg}" for leg in range(NUM_LEGS) for kind in JOINT_KINDS)


def neutral_body_height() -> float:
    """Body-centre height (m) over flat ground in the neutral pose, from the geometry.

    Knee below the mount by the femur drop, foot sphere below the knee by the tibia.
    The simulated value is a little lower (contact penetration, servo sag): see the docs.
    """
    return FEMUR_DROP + TIBIA_LENGTH + TIBIA_RADIUS - MOUNT_Z


def _r(*values: float) -> tuple[float, ...]:
    # Every number of the model is rounded to 10 significant digits, so that the compiled
    # model does not depend on the last bits of the arithmetic that made it.
    return tuple(float(f"{v:.10g}") for v in values)


def _capsule_volume(length: float, radius: float) -> float:
    return math.pi * radius**2 * length + 4.0 / 3.0 * math.pi * radius**3


_TIBIA_DENSITY = LINK_MASS / _capsule_volume(TIBIA_LENGTH, TIBIA_RADIUS)


def _camera_xyaxes(pos: tuple[float, float, float]) -> tuple[float, ...]:
    """xyaxes of a camera at ``pos`` (body frame) looking at the body origin."""
    d = [-p for p in pos]
    n = math.sqrt(sum(v * v for v in d))
    z = [-v / n for v in d]  # camera looks along -z
    x = [-z[1], z[0], 0.0]  # up x z  with up = (0, 0, 1)
    nx = math.hypot(x[0], x[1])
    x = [v / nx for v in x]
    y = [z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]]
    return _r(*x, *y)


def _add_leg(parent: mjcf.Element, leg: int) -> None:
    mount = LEG_MOUNTS[leg]
    bit = _BIT_LEG[_LEG_CYCLE.index(leg) % 2]
    other = _BIT_LEG[1 - _LEG_CYCLE.index(leg) % 2]
    collide = {"contype": bit, "conaffinity": _BIT_TERRAIN | other}

    coxa = parent.add("body", name=f"coxa_{leg}", pos=_r(mount.x, mount.y, MOUNT_Z),
                      euler=_r(0, 0, mount.yaw))
    coxa.add("joint", name=f"coxa_{leg}", axis=_r(0, 0, mount.side),
             range=_r(*JOINT_RANGES["coxa"]))
    coxa.add("site", name=f"coxa_{leg}", size=_r(0.005))
    coxa.add("geom", name=f"coxa_{leg}", type="capsule",
             fromto=_r(0, 0, 0, COXA_LENGTH, 0, 0), size=_r(COXA_RADIUS),
             mass=_r(_COXA_MASS)[0], material="servo", **collide)

    femur = coxa.add("body", name=f"femur_{leg}", pos=_r(COXA_LENGTH, 0, 0))
    femur.add("joint", name=f"femur_{leg}", axis=(0, -1, 0), range=_r(*JOINT_RANGES["femur"]))
    femur.add("site", name=f"femur_{leg}", size=_r(0.005))
    femur.add("geom", name=f"femur_{leg}", type="capsule",
              fromto=_r(0, 0, 0, FEMUR_LENGTH, 0, -FEMUR_DROP), size=_r(FEMUR_RADIUS),
              mass=_r(LINK_MASS)[0], material="limb", **collide)

    tibia = femur.add("body", name=f"tibia_{leg}", pos=_r(FEMUR_LENGTH, 0, -FEMUR_DROP))
    tibia.add("joint", name=f"tibia_{leg}", axis=(0, -1, 0), range=_r(*JOINT_RANGES["tibia"]))
    tibia.add("site", name=f"tibia_{leg}", size=_r(0.005))
    tibia.add("geom", name=f"tibia_{leg}", type="capsule",
              fromto=_r(0, 0, 0, 0, 0, -TIBIA_LENGTH), size=_r(TIBIA_RADIUS),
              mass=_r(LINK_MASS)[0], material="toe", **collide)
    tibia.add("site", name=f"foot_{leg}", pos=_r(0, 0, -TIBIA_LENGTH), size=_r(0.012),
              rgba=(1, 0.3, 0.2, 0.0))


def shorten_toes(root: mjcf.RootElement, *, legs: tuple[int, ...]) -> None:
    """Replaces the toe (tibia geom) of each leg in ``legs`` by a 1 mm link (scenario T).

    The stump keeps the tibia's radius and density, so its mass follows from its volume.

    Args:
        root: The model tree, edited in place.
        legs: Leg indices in 0..5.

    Raises:
        ValueError: If a leg index is out of range or its toe geom is missing.
    """
    for leg in legs:
        if not 0 <= int(leg) < NUM_LEGS:
            raise ValueError(f"leg index must be in 0..{NUM_LEGS - 1}, got {leg}")
        geom = root.find("geom", f"tibia_{leg}")
        if geom is None:
            raise ValueError(f"the MJCF has no toe geom 'tibia_{leg}'")
        geom.fromto = _r(0, 0, 0, 0, 0, -STUB_LENGTH)
        geom.mass = _r(_TIBIA_DENSITY * _capsule_volume(STUB_LENGTH, TIBIA_RADIUS))[0]
        site = root.find("site", f"foot_{leg}")
        if site is not None:
            site.pos = _r(0, 0, -STUB_LENGTH)


_FLAT = terrain_lib.layout("flat")


def build_model(*, terrain: terrain_lib.TerrainLayout = _FLAT) -> mjcf.RootElement:
    """Builds the hexapod's model tree (not yet compiled).

    Args:
        terrain: Floor height and number of step boxes (named ``step_<k>``, parked until
            the task places them, see :mod:`domains.hexapod.terrain`).

    Returns:
        The ``dm_control.mjcf`` root; edit it (e.g. :func:`shorten_toes`) and write it with
        ``to_xml_string()`` before compiling.
    """
    root = mjcf.RootElement(model="hexapod")
    root.compiler.angle = "radian"
    root.compiler.autolimits = True
    # implicitfast: joint damping (and any actuator kv) is integrated implicitly, stable at
    # the paper's 0.01 s step; at kv = 0 it matches Euler bit for bit over a 1000-step gait
    # and runs 3x faster than RK4 (docs/hexapod.md has the measurements).
    root.option.timestep = _r(TIMESTEP)[0]
    root.option.integrator = "implicitfast"
    root.size.memory = "4M"
    # Fixed scene statistics: the parked and "unbounded" terrain boxes would otherwise
    # inflate the model's extent, and with it the renderer's near clipping plane.
    root.statistic.extent = 2
    root.statistic.center = (0, 0, 0.2)

    visual = getattr(root.visual, "global")
    visual.offwidth, visual.offheight = 1280, 960
    root.visual.quality.shadowsize = 4096
    root.visual.headlight.ambient = (0.35, 0.35, 0.35)
    root.visual.headlight.diffuse = (0.5, 0.5, 0.5)

    default = root.default
    default.joint.armature = _r(JOINT_ARMATURE)[0]
    default.joint.damping = _r(JOINT_DAMPING)[0]
    default.geom.condim = 3
    default.geom.friction = (1, 0.005, 0.0001)
    default.site.group = 4
    default.position.kp = _r(ACTUATOR_KP)[0]
    default.position.ctrlrange = _r(-CTRL_LIMIT, CTRL_LIMIT)
    default.position.forcerange = _r(-ACTUATOR_FORCE_LIMIT, ACTUATOR_FORCE_LIMIT)

    asset = root.asset
    asset.add("texture", name="sky", type="skybox", builtin="gradient", rgb1=(0.4, 0.6, 0.8),
              rgb2=(0, 0, 0), width=512, height=512)
    asset.add("texture", name="grid", type="2d", builtin="checker", rgb1=(0.55, 0.57, 0.6),
              rgb2=(0.42, 0.44, 0.47), width=512, height=512, mark="edge",
              markrgb=(0.3, 0.3, 0.32))
    asset.add("material", name="terrain", texture="grid", texrepeat=(4, 4), texuniform=True,
              reflectance=0)
    asset.add("material", name="step0", rgba=(0.62, 0.55, 0.45, 1))
    asset.add("material", name="step1", rgba=(0.45, 0.52, 0.62, 1))
    asset.add("material", name="body", rgba=(0.15, 0.15, 0.17, 1))
    asset.add("material", name="servo", rgba=(0.1, 0.1, 0.1, 1))
    asset.add("material", name="limb", rgba=(0.75, 0.75, 0.78, 1))
    asset.add("material", name="toe", rgba=(0.85, 0.3, 0.2, 1))
    hz = BODY_SIZE[2] / 2
    vertices = [v for x, y in _BODY_OUTLINE for z in (-hz, hz) for v in (x, y, z)]
    asset.add("mesh", name="body", vertex=_r(*vertices))

    world = root.worldbody
    world.add("light", name="sun", pos=(0, 0, 4), dir=(0, 0.3, -1), directional=True,
              castshadow=True, diffuse=(0.6, 0.6, 0.6))
    ground = {"group": TERRAIN_GROUP, "contype": _BIT_TERRAIN, "conaffinity": 0}
    world.add("geom", name="floor", type="plane", size=(0, 0, 0.05),
              pos=_r(0, 0, terrain.floor_z), material="terrain", **ground)
    for k in range(terrain.n_boxes):
        # Parked far away (and not at the origin, which would make MuJoCo ignore geom_pos).
        world.add("geom", name=f"step_{k}", type="box", pos=_r(-5000 - k, 0, -10),
                  size=(0.01, 0.01, 0.01), material=f"step{k % 2}", **ground)

    torso = world.add("body", name="torso", pos=_r(0, 0, neutral_body_height()))
    torso.add("freejoint", name="root")
    torso.add("camera", name="track", mode="track", pos=(0.55, -0.75, 0.35),
              xyaxes=_camera_xyaxes((0.55, -0.75, 0.35)))
    torso.add("camera", name="top", mode="track", pos=(0, 0, 1.0), xyaxes=(0, -1, 0, 1, 0, 0))
    torso.add("geom", name="torso", type="mesh", mesh="body", mass=_r(BODY_MASS)[0],
              material="body", contype=_BIT_BODY, conaffinity=_BIT_TERRAIN)
    torso.add("site", name="torso", size=(0.01,))
    for leg in range(NUM_LEGS):
        _add_leg(torso, leg)

    for name in joint_names():
        root.actuator.add("position", name=name, joint=name)

    # Force/torque through each joint (the wrench the parent link exerts on the child),
    # for the reward's tau term: MuJoCo computes it inside mj_step (mj_rnePostConstraint).
    for name in joint_names():
        root.sensor.add("force", name=f"{name}_force", site=name)
        root.sensor.add("torque", name=f"{name}_torque", site=name)
    return root


def model_xml(edit: Callable[[mjcf.RootElement], None] | None = None, *,
              terrain: str = "flat") -> str:
    """MJCF text of the hexapod on a terrain kind, after an optional edit of its tree.

    The text of each value-typed edit (:class:`~domains.common.scenarios.MjcfEdit`, e.g.
    every built-in scenario's) and terrain kind is cached; other edits are applied anew.

    Args:
        edit: A scenario's ``mjcf_edit`` hook, or None.
        terrain: A kind of :data:`~domains.hexapod.terrain.TERRAIN_KINDS`.
    """
    if cacheable_edit(edit):
        return _cached_xml(edit, terrain)
    return _edited_xml(edit, terrain)


def _edited_xml(edit: Callable[[mjcf.RootElement], None] | None, terrain: str) -> str:
    root = build_model(terrain=terrain_lib.layout(terrain))
    if edit is not None:
        edit(root)
    return root.to_xml_string()


@functools.lru_cache(maxsize=64)
def _cached_xml(edit: Callable[[mjcf.RootElement], None] | None, terrain: str) -> str:
    return _edited_xml(edit, terrain)
