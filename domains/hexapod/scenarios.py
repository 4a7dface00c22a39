"""The hexapod's adaptation scenarios by name (paper Sec. IV-B-1, Fig. 6).

Forms:

* ``N``: the intact robot on flat ground.
* ``T<x>``: the toe (last link) of leg ``x`` replaced by a 1 mm link, flat ground.
* ``T<xy>``: the toes of two different legs ``x`` and ``y`` (unordered: ``T52`` is ``T25``).
* ``D<t>``: observations delayed by ``t`` control steps (1 <= t < 1000), flat ground.
* ``S<a>``: a staircase whose steps each rise by U(-a, a) cm (0 < a <= 50).

A scenario's ``params`` carry what the task needs: ``toes`` (legs whose toe is
shortened), ``delay`` (steps), ``terrain`` (``"flat"`` or ``"staircase"``) and
``stair_amplitude`` (metres). User-registered scenarios may set the same keys and an
``mjcf_edit`` hook of their own, which gets the ``dm_control.mjcf`` tree of
:func:`domains.hexapod.model.build_model`, as every domain's hook does.
"""

from __future__ import annotations

import re

from domains.common.scenarios import MjcfEdit, Scenario, ScenarioRegistry
from domains.hexapod import model

__all__ = ["DEFAULT_SET", "MAX_STAIR_AMPLITUDE_CM", "SCENARIOS", "toe_scenario_name"]

MAX_STAIR_AMPLITUDE_CM = 50.0
_MAX_DELAY = 999  # an episode has 1000 control steps

_PAIRS = tuple(f"T{i}{j}" for i in range(model.NUM_LEGS) for j in range(i + 1, model.NUM_LEGS))
DEFAULT_SET: tuple[str, ...] = (
    ("N",) + tuple(f"T{i}" for i in range(model.NUM_LEGS)) + _PAIRS
    + ("D1", "D2", "D3", "D5", "S5", "S10", "S15")
)


def toe_scenario_name(legs: tuple[int, ...]) -> str:
    """Canonical name of a toe scenario, e.g. ``(5, 2) -> "T25"``."""
    return "T" + "".join(str(leg) for leg in sorted(legs))


def _normal(_: re.Match[str]) -> Scenario:
    return Scenario("N", "normal", {"terrain": "flat"}, "intact robot, flat ground")


def _toes(match: re.Match[str]) -> Scenario:
    digits = match.group(1)
    legs = tuple(int(c) for c in digits)
    bad = [leg for leg in legs if leg >= model.NUM_LEGS]
    if bad:
        raise ValueError(f"leg index {bad[0]} out of range, legs are 0..{model.NUM_LEGS - 1}")
    if len(set(legs)) != len(legs):
        raise ValueError(f"the two legs must differ, got {digits}")
    legs = tuple(sorted(legs))
    which = " and ".join(f"leg {leg}" for leg in legs)
    return Scenario(
        toe_scenario_name(legs), "toe", {"toes": legs, "terrain": "flat"},
        f"toe of {which} replaced by a 1 mm link, flat ground",
        mjcf_edit=MjcfEdit.of(model.shorten_toes, legs=legs),
    )


def _delay(match: re.Match[str]) -> Scenario:
    t = int(match.group(1))
    if not 1 <= t <= _MAX_DELAY:
        raise ValueError(f"delay must be 1..{_MAX_DELAY} control steps, got {t} (use N for none)")
    return Scenario(f"D{t}", "delay", {"delay": t, "terrain": "flat"},
                    f"observation delayed by {t} control steps, flat ground")


def _stairs(match: re.Match[str]) -> Scenario:
    a_cm = float(match.group(1))
    if not 0 < a_cm <= MAX_STAIR_AMPLITUDE_CM:
        raise ValueError(f"step amplitude must be in (0, {MAX_STAIR_AMPLITUDE_CM:g}] cm, got "
                         f"{match.group(1)} (use N for flat ground)")
    return Scenario(f"S{a_cm:g}", "stairs",
                    {"terrain": "staircase", "stair_amplitude": a_cm / 100.0},
                    f"staircase, each step rising by U(-{a_cm:g}, {a_cm:g}) cm")


def _registry() -> ScenarioRegistry:
    registry = ScenarioRegistry("hexapod", default_set=DEFAULT_SET)
    registry.register("normal", r"N", _normal, usage="N (intact, flat)")
    registry.register("toe", r"T(\d{1,2})", _toes,
                      usage="T<x> or T<xy>: toe of leg x (and y != x) shortened, legs 0..5")
    registry.register("delay", r"D(\d+)", _delay,
                      usage=f"D<t>: observation delayed t steps, t in 1..{_MAX_DELAY}")
    registry.register("stairs", r"S(\d+(?:\.\d+)?)", _stairs,
                      usage="S<a>: staircase with rises U(-a, a) cm, 0 < a <= "
                            f"{MAX_STAIR_AMPLITUDE_CM:g}")
    return registry


SCENARIOS: ScenarioRegistry = _registry()
