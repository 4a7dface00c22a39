"""Flushing subnormal floats to zero during DDPG updates.

The Adam moments of units whose gradient is zero (dead ReLUs) decay into the subnormal
range (``exp_avg`` shrinks by beta1 = 0.9 a step), and x86 arithmetic on subnormals is many
times slower (measured in docs/agents.md, "Speed"). ``torch.set_flush_denormal(True)`` sets
the CPU's FTZ/DAZ flags; only values below about 1.2e-38 change (to 0).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

__all__ = ["flush_denormal", "flush_denormal_is_on"]

_SUBNORMAL = 1e-39  # below float32's smallest normal number, 1.18e-38


def flush_denormal_is_on() -> bool:
    """Whether this thread currently flushes subnormals (torch has no getter)."""
    return bool((torch.tensor([_SUBNORMAL]) * 1.0)[0] == 0)


@contextlib.contextmanager
def flush_denormal(enabled: bool = True) -> Iterator[None]:
    """Flushes subnormal floats to zero inside the block, restoring the previous state.

    Args:
        enabled: ``False`` makes this a no-op (to keep IEEE subnormals).
    """
    if not enabled:
        yield
        return
    was_on = flush_denormal_is_on()
    supported = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if supported and not was_on:
            torch.set_flush_denormal(False)
