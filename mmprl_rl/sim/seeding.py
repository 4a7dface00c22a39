"""The seeds of a run's random streams: one rule, by stream name.

Every family of simulations and every generator of a run is a named stream, seeded from
the run's seed and its name only, so the same seed gives the same map on any backend and
whatever other emitters a run has. Simulation family ``name`` starts at child
``index(name)`` of ``numpy.random.SeedSequence(run_seed)``; a generator is seeded by
``generator_seed``. The library's first streams keep the numbers they had before streams
were named (so earlier maps reproduce); any other name gets its index from a CRC of the
name, far above them.
"""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["RESERVED_STREAMS", "generator_seed", "simulation_seed", "stream_index"]

_FIRST_STREAMS = ("training", "evaluation", "iso_line")
"""Simulation families by their historical SeedSequence child index."""

_FIRST_GENERATOR_OFFSETS = {"mmprl": 7919, "iso_line": 104_729}
"""Generators seeded ``run_seed + offset`` before streams were named."""

RESERVED_STREAMS = frozenset({"training", "evaluation"})
"""Streams of the DDPG agents' own simulations; no other emitter may take their names."""

_NAMED_BASE = 1 << 20  # far above any batch of simulations of a first stream


def stream_index(stream: str) -> int:
    """The SeedSequence child index of simulation family ``stream``."""
    if not stream or not isinstance(stream, str):
        raise ValueError(f"a stream name is a non-empty string, got {stream!r}")
    if stream in _FIRST_STREAMS:
        return _FIRST_STREAMS.index(stream)
    return _NAMED_BASE + zlib.crc32(stream.encode())


def simulation_seed(run_seed: int, stream: str) -> int:
    """The base seed of the simulations of ``stream``: simulation ``i`` of the family is
    child ``i`` of ``SeedSequence(simulation_seed(...))``
    (:class:`~mmprl_rl.sim.envs.BatchedDomainEnv`)."""
    child = np.random.SeedSequence(int(run_seed), spawn_key=(stream_index(stream),))
    return int(child.generate_state(1)[0])


def generator_seed(run_seed: int, stream: str) -> int:
    """The seed of the torch generator of ``stream`` (an emitter's parent draws and
    variation)."""
    if stream in _FIRST_GENERATOR_OFFSETS:
        return int(run_seed) + _FIRST_GENERATOR_OFFSETS[stream]
    child = np.random.SeedSequence(int(run_seed), spawn_key=(stream_index(stream), 1))
    return int(child.generate_state(1)[0])
