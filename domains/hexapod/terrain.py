"""Terrain of the hexapod domain: a plane plus box steps moved each episode (paper IV-B-1).

The ground is a plane; steps are a fixed number of box geoms of the world body, compiled
once and then moved and resized in ``Task.initialize_episode`` (``model.geom_pos``,
``geom_size`` and the bounding volumes MuJoCo's collision uses), so one compiled model
serves every episode of a terrain kind without recompiling. Measured against the
alternative, a height field regenerated each episode, boxes gave exact vertical step edges
and 1.6x the physics speed (docs/hexapod.md, "Terrain").

Terrain kinds (each a model layout: box count and floor depth):

* ``"flat"``: the plane alone (scenarios N, T, D).
* ``"stairs"``: the training's random stairs: the first metre flat, then boxes of height
  U(0.02, 0.1), width (y) U(4, 12) and depth (x) U(0.1, 1.0) m at random x (uniform over
  [1, 45] m) and random y (chosen so that every box covers the strip |y| <= 1 m the robot
  starts in). Overlapping boxes form two- and three-level stairs.
* ``"staircase"`` (scenario S<a>): the first metre flat, then full-width steps one after
  another, each of depth U(0.1, 1.0) m and each rising by U(-a, a) from the previous one, so
  the staircase goes up and down; the floor plane sits 5 m down and the boxes reach it.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = [
    "DEFAULT_STAIRS",
    "FAR",
    "STAIRCASE_FLOOR",
    "TERRAIN_KINDS",
    "TERRAIN_X_END",
    "Step",
    "StairsConfig",
    "TerrainBoxes",
    "TerrainLayout",
    "layout",
    "sample_random_stairs",
    "sample_staircase",
]

# Steps are placed up to this x (m); beyond it the ground is flat (the paper's best policy
# walked 25.5 m in an episode).
TERRAIN_X_END = 45.0
# "Unbounded" extent of full-width and end boxes (m).
FAR = 1000.0
# Depth of the floor under a staircase (m): steps go down as well as up.
STAIRCASE_FLOOR = -5.0
# Parked (unused) boxes sit far away and tiny.
_PARK = np.array([-5.0 * FAR, 0.0, -10.0])
_PARK_SIZE = np.array([0.01, 0.01, 0.01])


@dataclass(frozen=True)
class Step:
    """An axis-aligned box of the terrain.

    Attributes:
        x0: Start along x (m).
        x1: End along x (m).
        y0: Start along y (m).
        y1: End along y (m).
        height: Height of its top above the flat ground (m).
        bottom: Height of its bottom (m).
    """

    x0: float
    x1: float
    y0: float
    y1: float
    height: float
    bottom: float = 0.0


@dataclass(frozen=True)
class StairsConfig:
    """Distributions of the training's random stairs (paper Sec. IV-B-1).

    Attributes:
        height: (low, high) of a step's height H (m).
        width: (low, high) of its width W along y (m).
        depth: (low, high) of its depth D along x (m).
        flat_start: The first metres (from x = 0) that stay flat.
        steps_per_metre: Number of steps per metre of ground after ``flat_start`` (the paper
            says "some steps"; 0.5 gives 22 steps on [1, 45] m, one every 2 m on average).
        path_half_width: Every step covers ``|y| <= path_half_width``.
    """

    height: tuple[float, float] = (0.02, 0.1)
    width: tuple[float, float] = (4.0, 12.0)
    depth: tuple[float, float] = (0.1, 1.0)
    flat_start: float = 1.0
    steps_per_metre: float = 0.5
    path_half_width: float = 1.0

    @property
    def n_steps(self) -> int:
        """How many boxes the training stairs use."""
        return int(round(self.steps_per_metre * (TERRAIN_X_END - self.flat_start)))


DEFAULT_STAIRS = StairsConfig()


@dataclass(frozen=True)
class TerrainLayout:
    """What a terrain kind needs compiled into the model.

    Attributes:
        kind: ``"flat"``, ``"stairs"`` or ``"staircase"``.
        n_boxes: Number of box geoms.
        floor_z: Height of the floor plane (m).
    """

    kind: str
    n_boxes: int
    floor_z: float


_LAYOUTS = {
    "flat": TerrainLayout("flat", 0, 0.0),
    "stairs": TerrainLayout("stairs", DEFAULT_STAIRS.n_steps, 0.0),
    # Platform + steps of mean depth 0.55 m to x = 45 m: about 81 boxes; 128 run short
    # with probability < 1e-15 (then the last step simply continues flat).
    "staircase": TerrainLayout("staircase", 128, STAIRCASE_FLOOR),
}
TERRAIN_KINDS = tuple(_LAYOUTS)


def layout(kind: str) -> TerrainLayout:
    """The layout of a terrain kind.

    Raises:
        ValueError: If ``kind`` is not one of :data:`TERRAIN_KINDS`.
    """
    try:
        return _LAYOUTS[kind]
    except KeyError:
        raise ValueError(f"unknown terrain {kind!r}; allowed: {', '.join(TERRAIN_KINDS)}"
                         ) from None


def sample_random_stairs(random: np.random.RandomState, *,
                         config: StairsConfig = DEFAULT_STAIRS) -> list[Step]:
    """Samples the training's random stairs (boxes standing on the floor).

    Args:
        random: The task's random state (one draw sequence per episode).
        config: The distributions.

    Returns:
        ``config.n_steps`` steps, in sampling order.
    """
    steps = []
    for _ in range(config.n_steps):
        h = random.uniform(*config.height)
        w = random.uniform(*config.width)
        d = random.uniform(*config.depth)
        x0 = random.uniform(config.flat_start, TERRAIN_X_END - d)
        shift = max(w / 2 - config.path_half_width, 0.0)
        yc = random.uniform(-shift, shift)
        steps.append(Step(x0, x0 + d, yc - w / 2, yc + w / 2, h))
    return steps


def sample_staircase(random: np.random.RandomState, amplitude: float, *,
                     max_steps: int = _LAYOUTS["staircase"].n_boxes,
                     depth: tuple[float, float] = DEFAULT_STAIRS.depth,
                     flat_start: float = DEFAULT_STAIRS.flat_start) -> list[Step]:
    """Samples an S<a> staircase: consecutive full-width steps rising by U(-a, a) each.

    Args:
        random: The task's random state.
        amplitude: a in metres (S10 -> 0.10).
        max_steps: Box budget, the start platform included.
        depth: (low, high) of each step's depth along x (m).
        flat_start: The first metres that stay flat (the start platform).

    Returns:
        The platform (height 0, from far behind to ``flat_start``) and the steps; the last
        one continues to the far end. A rise that would take a step within 1 m of the floor
        or above 4 m is mirrored (-rise).

    Raises:
        ValueError: If ``amplitude`` is not positive.
    """
    if not amplitude > 0:
        raise ValueError(f"staircase amplitude must be > 0 m, got {amplitude}")
    lo, hi = STAIRCASE_FLOOR + 1.0, -STAIRCASE_FLOOR - 1.0
    floor = STAIRCASE_FLOOR
    steps = [Step(-FAR, flat_start, -FAR, FAR, 0.0, floor)]
    x, h = flat_start, 0.0
    while x < TERRAIN_X_END and len(steps) < max_steps:
        d = random.uniform(*depth)
        rise = random.uniform(-amplitude, amplitude)
        h = h + rise if lo <= h + rise <= hi else h - rise
        steps.append(Step(x, x + d, -FAR, FAR, h, floor))
        x += d
    last = steps[-1]
    steps[-1] = Step(last.x0, FAR, last.y0, last.y1, last.height, floor)
    return steps


class TerrainBoxes:
    """Writes steps into the box geoms of a compiled model.

    MuJoCo's collision pipeline bounds static geoms with ``geom_rbound``, ``geom_aabb``
    and the world body's bounding-volume hierarchy (``bvh_aabb``), all computed at compile
    time; moving a box means refreshing all three, which this class does (no MuJoCo call
    does it for an existing model).

    Args:
        model: The compiled model (``mujoco.MjModel``), edited in place.
        geom_ids: Ids of the box geoms, all children of the world body.

    Raises:
        ValueError: If a geom is not a box of the world body.
    """

    def __init__(self, model: mujoco.MjModel, geom_ids: np.ndarray) -> None:
        self.model = model
        self.geom_ids = np.asarray(geom_ids, dtype=np.int64)
        for g in self.geom_ids:
            if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX or model.geom_bodyid[g] != 0:
                raise ValueError(f"geom {g} is not a box of the world body")
        adr, num = int(model.body_bvhadr[0]), int(model.body_bvhnum[0])
        nodes = np.arange(adr, adr + num)
        nodeid = model.bvh_nodeid[nodes]
        leaf_of = {int(g): int(n) for n, g in zip(nodes, nodeid, strict=True) if g >= 0}
        missing = [int(g) for g in self.geom_ids if int(g) not in leaf_of]
        if missing:
            raise ValueError(f"geoms {missing} have no leaf in the world body's BVH")
        self._leaves = np.array([leaf_of[int(g)] for g in self.geom_ids], dtype=np.int64)
        internal = nodes[nodeid < 0]
        depth = model.bvh_depth[internal]
        # Internal nodes, deepest level first, with their two children (absolute index).
        self._levels = [
            (internal[depth == k], adr + model.bvh_child[internal[depth == k]])
            for k in sorted(set(depth.tolist()), reverse=True)
        ]

    @property
    def capacity(self) -> int:
        """Number of boxes."""
        return len(self.geom_ids)

    def write(self, steps: list[Step]) -> None:
        """Places ``steps`` (at most :attr:`capacity`); the remaining boxes are parked.

        Raises:
            ValueError: If there are more steps than boxes, or a step is empty.
        """
        if len(steps) > self.capacity:
            raise ValueError(f"{len(steps)} steps but the model has {self.capacity} boxes")
        pos = np.tile(_PARK, (self.capacity, 1))
        pos[:, 0] -= np.arange(self.capacity)
        size = np.tile(_PARK_SIZE, (self.capacity, 1))
        for i, s in enumerate(steps):
            if not (s.x1 > s.x0 and s.y1 > s.y0 and s.height > s.bottom):
                raise ValueError(f"empty step {s}")
            pos[i] = ((s.x0 + s.x1) / 2, (s.y0 + s.y1) / 2, (s.height + s.bottom) / 2)
            size[i] = ((s.x1 - s.x0) / 2, (s.y1 - s.y0) / 2, (s.height - s.bottom) / 2)
        m = self.model
        m.geom_pos[self.geom_ids] = pos
        m.geom_size[self.geom_ids] = size
        m.geom_aabb[self.geom_ids, :3] = 0.0
        m.geom_aabb[self.geom_ids, 3:] = size
        m.geom_rbound[self.geom_ids] = np.linalg.norm(size, axis=1)
        # Leaves: boxes are axis-aligned in the world frame.
        m.bvh_aabb[self._leaves, :3] = pos
        m.bvh_aabb[self._leaves, 3:] = size
        for parents, children in self._levels:
            lo = np.minimum(m.bvh_aabb[children[:, 0], :3] - m.bvh_aabb[children[:, 0], 3:],
                            m.bvh_aabb[children[:, 1], :3] - m.bvh_aabb[children[:, 1], 3:])
            hi = np.maximum(m.bvh_aabb[children[:, 0], :3] + m.bvh_aabb[children[:, 0], 3:],
                            m.bvh_aabb[children[:, 1], :3] + m.bvh_aabb[children[:, 1], 3:])
            m.bvh_aabb[parents, :3] = (lo + hi) / 2
            m.bvh_aabb[parents, 3:] = (hi - lo) / 2

    def heights_at(self, x: np.ndarray, y: np.ndarray, floor_z: float) -> np.ndarray:
        """Terrain height at points, from the boxes' current placement (for tests/docs)."""
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        out = np.full(x.shape, floor_z)
        m = self.model
        for g in self.geom_ids:
            p, s = m.geom_pos[g], m.geom_size[g]
            inside = (np.abs(x - p[0]) <= s[0]) & (np.abs(y - p[1]) <= s[1])
            out = np.where(inside, np.maximum(out, p[2] + s[2]), out)
        return out
