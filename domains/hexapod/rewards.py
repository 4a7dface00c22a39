"""Readings of the hexapod's reward (paper Sec. IV-A-1): one table, one validator.

The paper defines ``R_t = dx_t + s_t + w0 C_t - w1 ||tau_t||^2 - w2 ||phi_t||^2`` with
w = (0.03, 0.0005, 0.05) but leaves the units of three terms open to reading: dx ("the
covered distance of the robot in the current time step") per 0.05 s control step or as a
velocity, phi ("the target joint angles (the actions)") in radians or normalised by the
target range, and tau ("the vector of squared sum of external forces and torques on each
joint") as the wrench each joint transmits, that wrench squared once more, or the external
(contact) wrench on each link, as is or clipped as OpenAI Gym's Ant clips it. A
:class:`RewardReading` fixes one choice per term; :data:`REWARD_READINGS` names the
readings a task's ``reward=`` option accepts, and :func:`reward_reading` validates a name.
Only the reward depends on the reading: observation, termination, performance (distance)
and descriptor do not. The readings and their measured rewards of standing and walking
are in docs/hexapod.md ("Reward readings").
"""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

__all__ = ["DEFAULT_REWARD", "REWARD_READINGS", "RewardReading", "reward_reading"]

Progress = Literal["distance", "velocity"]
Phi = Literal["radians", "normalised"]
Tau = Literal["joint", "joint_quartic", "external", "external_clipped"]


@dataclasses.dataclass(frozen=True)
class RewardReading:
    """How each open term of the paper's reward is read (Sec. IV-A-1).

    Attributes:
        progress: ``"distance"``: dx is the body's forward displacement over the control
            step (m); ``"velocity"``: dx is that displacement over ``CONTROL_TIMESTEP``
            (m/s), the forward reward of OpenAI Gym's MuJoCo walkers.
        phi: ``"radians"``: phi is the 18 clipped targets (rad, in [-0.785, 0.785]);
            ``"normalised"``: the targets divided by the target limit (in [-1, 1]).
        tau: ``"joint"``: tau_j = sqrt(|F_j|^2 + |T_j|^2) of the wrench joint j transmits
            to its child link, so ||tau||^2 = sum_j (|F_j|^2 + |T_j|^2);
            ``"joint_quartic"``: tau_j = |F_j|^2 + |T_j|^2 (the "squared sum" taken
            literally), so ||tau||^2 = sum_j (|F_j|^2 + |T_j|^2)^2; ``"external"``:
            tau_j = the norm of the external (contact) wrench on the link joint j moves
            (MuJoCo's ``cfrc_ext``), so ||tau||^2 = the sum of its squared entries over the
            18 links, the contact cost of OpenAI Gym's Ant (weight 5e-4 there too) without
            its clipping; ``"external_clipped"``: as ``"external"`` with each of the 108
            entries clipped to [-1, 1] first, exactly Gym's Ant contact cost.
        summary: One line for tables and error messages.
    """

    progress: Progress
    phi: Phi
    tau: Tau
    summary: str

    def __post_init__(self) -> None:
        for field, allowed in (("progress", Progress), ("phi", Phi), ("tau", Tau)):
            value = getattr(self, field)
            if value not in get_args(allowed):
                raise ValueError(f"RewardReading.{field} must be one of "
                                 f"{', '.join(map(repr, get_args(allowed)))}, got {value!r}")


REWARD_READINGS: dict[str, RewardReading] = {
    "literal": RewardReading(
        "distance", "radians", "joint",
        "dx in m per control step, phi in rad, tau = joint wrench norms (the paper's words)"),
    "velocity": RewardReading(
        "velocity", "radians", "joint", "as literal, dx in m/s (dx / control period)"),
    "normalised": RewardReading(
        "distance", "normalised", "joint", "as literal, phi / 0.785 in [-1, 1]"),
    "velocity_normalised": RewardReading(
        "velocity", "normalised", "joint", "dx in m/s and phi / 0.785"),
    "quartic": RewardReading(
        "distance", "radians", "joint_quartic",
        "as literal, tau_j = |F_j|^2 + |T_j|^2 (squared again in ||tau||^2)"),
    "external": RewardReading(
        "distance", "radians", "external",
        "as literal, tau = external (contact) wrench on each of the 18 links"),
    "velocity_external": RewardReading(
        "velocity", "radians", "external",
        "dx in m/s, tau = external wrench on each link"),
    "gym_ant": RewardReading(
        "velocity", "radians", "external_clipped",
        "dx in m/s, tau = external wrench entries clipped to [-1, 1] (Gym Ant's terms)"),
}
"""The named readings of the reward; ``"literal"`` is the paper's text read as written."""

DEFAULT_REWARD = "literal"


def reward_reading(name: str) -> RewardReading:
    """The reading called ``name`` in :data:`REWARD_READINGS`.

    Raises:
        ValueError: One line naming the bad value and the allowed names.
    """
    try:
        return REWARD_READINGS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown hexapod reward reading {name!r}; allowed: "
                         f"{', '.join(REWARD_READINGS)}") from None
