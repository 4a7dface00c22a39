"""The Walker2D model (Gymnasium's Walker2d-v5 walker) and the edits its scenarios make.

``walker2d.xml`` keeps every physical value of Gymnasium's ``walker2d_v5.xml``. The model is
parsed with ``dm_control.mjcf``, a scenario's edit changes the tree, and the tree is
written back as text to compile (paper Sec. III-A-2, IV-B-2).
"""

from __future__ import annotations

import functools
import importlib.resources
from collections.abc import Callable

from dm_control import mjcf

from domains.common.scenarios import cacheable_edit

__all__ = [
    "ACTUATORS",
    "GRAVITY",
    "TIMESTEP",
    "TORSO_RADIUS",
    "base_model",
    "limit_actuator",
    "model_xml",
    "set_gravity",
    "set_torso_radius",
]

TIMESTEP = 0.002
"""Physics timestep in seconds (``<option timestep>`` of walker2d.xml)."""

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

TORSO_RADIUS = 0.05
"""Radius of the torso capsule (the paper's "head") in scenario ``N``."""
GRAVITY = 9.81
"""Magnitude of gravity (MuJoCo's default), kept by the slope scenarios."""


@functools.cache
def _base_xml() -> str:
    return importlib.resources.files(__package__).joinpath("walker2d.xml").read_text()


def base_model() -> mjcf.RootElement:
    """A fresh ``dm_control.mjcf`` tree of the intact walker (scenario ``N``)."""
    return mjcf.from_xml_string(_base_xml())


def limit_actuator(root: mjcf.RootElement, *, actuator: str,
                   ctrlrange: tuple[float, float]) -> None:
    """Sets the control range of one actuator (scenario ``L<j>``)."""
    root.find("actuator", actuator).ctrlrange = ctrlrange


def set_torso_radius(root: mjcf.RootElement, *, radius: float) -> None:
    """Sets the torso capsule's radius, keeping its length (scenario ``H<l>``)."""
    geom = root.find("geom", "torso_geom")
    # size = (radius, half-length); mass and inertia follow from density at compile time.
    geom.size = (radius, geom.size[1])


def set_gravity(root: mjcf.RootElement, *, gravity: tuple[float, float, float]) -> None:
    """Sets the gravity vector (scenario ``S<d>``)."""
    root.option.gravity = gravity


def model_xml(edit: Callable[[mjcf.RootElement], None] | None = None) -> str:
    """MJCF text of the walker after an optional edit of its tree, ready to compile.

    The text of each value-typed edit (:class:`~domains.common.scenarios.MjcfEdit`, e.g.
    every built-in scenario's) is cached; other edits are applied anew.

    Args:
        edit: A scenario's ``mjcf_edit`` hook, or None for the intact walker.
    """
    if cacheable_edit(edit):
        return _cached_xml(edit)
    return _edited_xml(edit)


def _edited_xml(edit: Callable[[mjcf.RootElement], None] | None) -> str:
    root = base_model()
    if edit is not None:
        edit(root)
    return root.to_xml_string()


@functools.lru_cache(maxsize=64)
def _cached_xml(edit: Callable[[mjcf.RootElement], None] | None) -> str:
    return _edited_xml(edit)
