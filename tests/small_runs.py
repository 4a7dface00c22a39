"""The tests' small runs: a smoke preset's two agents alone, at the budget of 2 map updates a
round that the tests of the loop's records, resume and backends count in.

The ``smoke`` presets add wide iso+line children beside the agents, so that a user's smoke
map spreads over 10-30 cells (docs/map_creation.md, "Smoke maps"); these tests are about
the loop and the agents, not the map's spread.
"""

from __future__ import annotations

from mmprl_rl.presets import preset
from mmprl_rl.qd import RunConfig

AGENTS_ONLY = ["--set", "side_emitters.iso_line=null"]
"""The recipes' flags for the same run: the smoke preset without its children."""

_BUDGET = {"walker2d": 12, "hexapod": 8}


def agents_only(domain: str = "walker2d") -> RunConfig:
    """The MMPRL smoke preset of ``domain`` without its children (12 / 8 map updates)."""
    config = preset("mmprl", domain, "smoke")
    return config.replace(side_emitters={},
                          loop=config.loop.replace(total_map_updates=_BUDGET[domain]))
