"""The emitters: what makes new candidates for the map (the mutation operators).

- :class:`MMPRLEmitter` (``kind: mmprl``): the paper's DDPG agents with Algorithm 1's
  switching rule (Sec. III-C);
- :class:`IsoLineEmitter` (``kind: iso_line``): iso+line children of the map's elites,
  run beside the agents as a side emitter (PGA-ME's genetic half);
- :class:`GaussianEmitter` (``kind: gaussian``): MAP-Elites' random and Gaussian variation,
  the map-creation baseline (Sec. IV-E-1);
- :class:`StandaloneDDPGEmitter` (``kind: ddpg``): DDPG agents that never read the map and
  keep their best policy, the adaptation baseline (Sec. IV-E-2).

The DDPG agents run on an :class:`AgentBackend`: :class:`LocalBackend` (this process) or
``RayBackend`` (:mod:`mmprl_rl.emitters.ray_backend`, ``pip install .[ray]``).
"""

import importlib
from typing import Any

_HOMES = {
    "AgentBackend": "backend", "AgentsEmitter": "backend", "DDPGAgentsConfig": "backend",
    "GaussianConfig": "gaussian", "GaussianEmitter": "gaussian",
    "IsoLineConfig": "iso_line", "IsoLineEmitter": "iso_line",
    "iso_line_parameters": "iso_line", "LocalBackend": "local_backend",
    "MMPRLConfig": "mmprl", "MMPRLEmitter": "mmprl", "starts_from_map": "mmprl",
    "StandaloneDDPGConfig": "standalone_ddpg", "StandaloneDDPGEmitter": "standalone_ddpg",
}
"""Where each public name lives; imported on first use, so that importing one emitter
module (e.g. :mod:`mmprl_rl.emitters.ddpg_policies`) does not import them all."""

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOMES))
