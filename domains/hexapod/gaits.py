"""Open-loop reference gaits, for tests, benchmarks and figures (not learned policies)."""

from __future__ import annotations

import numpy as np

from domains.hexapod.model import CTRL_LIMIT, NUM_LEGS

__all__ = ["TRIPODS", "tripod_gait"]

# Legs 0, 2, 4 (front right, rear right, middle left) and 1, 3, 5 form the two tripods.
TRIPODS = ((0, 2, 4), (1, 3, 5))


def tripod_gait(t: float, *, frequency: float = 1.5, coxa: float = 0.35, femur: float = 0.5,
                tibia: float = 0.0) -> np.ndarray:
    """Joint targets (18,) of an alternating-tripod sine gait at time ``t`` (s).

    Each leg follows ``coxa * sin(theta)`` on its coxa (positive swings forward) and lifts
    its femur by ``femur * max(0, cos(theta))`` while the coxa swings forward, so it is in
    stance about half of each cycle; the second tripod runs half a cycle behind the first.

    Args:
        t: Time since the start of the gait (s).
        frequency: Steps per second of each leg (Hz).
        coxa: Coxa swing amplitude (rad).
        femur: Femur lift (rad).
        tibia: Tibia swing outward during the lift (rad).
    """
    action = np.zeros(3 * NUM_LEGS)
    for phase, legs in zip((0.0, np.pi), TRIPODS, strict=True):
        theta = 2 * np.pi * frequency * t + phase
        lift = max(0.0, np.cos(theta))
        for leg in legs:
            action[3 * leg: 3 * leg + 3] = (coxa * np.sin(theta), femur * lift, tibia * lift)
    return np.clip(action, -CTRL_LIMIT, CTRL_LIMIT)
