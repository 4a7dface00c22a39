"""The Walker2D's adaptation scenarios by name (paper Sec. IV-B-2, Fig. 8).

Forms:

* ``N``: the intact walker on flat ground (the training situation).
* ``L<j>``, j in 0..5: the control range of joint j limited to [-0.01, 0.01].
* ``H<l>``, real l in [0.1, 200]: the torso ("head") capsule's radius l/10 * 0.05 m, from
  0.5 mm to 1 m: a larger head reaches the floor in the initial pose (the torso capsule
  runs from z 1.05 m to 1.45 m), a smaller one has no mass MuJoCo accepts (``H1e-5``).
* ``S<d>``, real d in (-90, 90): a slope of d degrees (d > 0 uphill), by tilting gravity.

Every scenario but ``N`` changes the model through its ``mjcf_edit`` (an
:class:`~domains.common.scenarios.MjcfEdit` of :mod:`domains.walker2d.model`); the task is
the same in all of them.
"""

from __future__ import annotations

import math
import re

from domains.common.scenarios import MjcfEdit, Scenario, ScenarioRegistry
from domains.walker2d import model

__all__ = ["DEFAULT_SET", "HEAD_SIZE_RANGE", "LIMITED_CTRLRANGE", "SCENARIOS"]

HEAD_SIZE_RANGE = (0.1, 200.0)
"""Accepted l of scenario ``H<l>`` (module docstring)."""

LIMITED_CTRLRANGE = (-0.01, 0.01)
"""Control range of the limited joint in scenario ``L<j>`` (paper IV-B-2)."""

DEFAULT_SET = ("N", "L0", "L1", "L2", "L3", "L4", "L5", "H5", "H8", "H15", "H20",
               "S-10", "S-5", "S5", "S10")
"""The paper's scenario list of Fig. 8 (``--all-scenarios``)."""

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
    if not 0 <= joint < len(model.ACTUATORS):
        raise ValueError(f"joint index must be in 0..{len(model.ACTUATORS) - 1}, got {joint}")
    actuator = model.ACTUATORS[joint]
    return Scenario(
        name=f"L{joint}", kind="limited_joint",
        params={"joint": joint, "actuator": actuator, "ctrlrange": LIMITED_CTRLRANGE},
        description=f"control range of joint {joint} ({actuator}) limited to "
                    f"[{LIMITED_CTRLRANGE[0]}, {LIMITED_CTRLRANGE[1]}]",
        mjcf_edit=MjcfEdit.of(model.limit_actuator, actuator=actuator,
                              ctrlrange=LIMITED_CTRLRANGE),
    )


def _head_size(match: re.Match[str]) -> Scenario:
    size = _finite(match.group(1), "head size l")
    low, high = HEAD_SIZE_RANGE
    if not low <= size <= high:
        raise ValueError(f"head size l must be in [{low:g}, {high:g}] (torso radius 0.5 mm "
                         f"to 1 m), got {match.group(1)}")
    radius = size / 10 * model.TORSO_RADIUS
    return Scenario(
        name=f"H{_canonical(size)}", kind="head_size",
        params={"l": size, "radius": radius},
        description=f"torso (head) capsule radius {radius:.6g} m = {size:g}/10 * "
                    f"{model.TORSO_RADIUS}; its mass follows from density",
        mjcf_edit=MjcfEdit.of(model.set_torso_radius, radius=radius),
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
    gravity = (-model.GRAVITY * math.sin(rad) + 0.0, 0.0, -model.GRAVITY * math.cos(rad))
    return Scenario(
        name=f"S{_canonical(degrees)}", kind="slope",
        params={"degrees": degrees, "gravity": gravity},
        description=f"{_slope_word(degrees)} slope of {abs(degrees):g} degrees, simulated by "
                    f"tilting gravity {degrees:g} degrees in the x-z plane",
        mjcf_edit=MjcfEdit.of(model.set_gravity, gravity=gravity),
    )


def _registry() -> ScenarioRegistry:
    registry = ScenarioRegistry("walker2d", default_set=DEFAULT_SET)
    registry.register("normal", r"N", _normal, usage="N (intact)")
    registry.register("limited_joint", r"L(\d+)", _limited_joint,
                      usage="L<j>, j in 0..5 (joint j's control range limited to "
                            "[-0.01, 0.01])")
    registry.register("head_size", rf"H({_NUMBER})", _head_size,
                      usage="H<l>, real l in [0.1, 200] (torso capsule radius "
                            "l/10 * 0.05 m)")
    registry.register("slope", rf"S({_NUMBER})", _slope,
                      usage="S<d>, real d in (-90, 90) (slope of d degrees, d > 0 uphill)")
    return registry


SCENARIOS: ScenarioRegistry = _registry()
"""Walker2D scenarios of the paper (IV-B-2); ``default_set`` is the list of its Fig. 8."""
