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

from mmprl_rl.emitters.backend import AgentBackend, DDPGAgentsConfig
from mmprl_rl.emitters.gaussian import GaussianConfig, GaussianEmitter
from mmprl_rl.emitters.iso_line import IsoLineConfig, IsoLineEmitter, iso_line_parameters
from mmprl_rl.emitters.local_backend import LocalBackend
from mmprl_rl.emitters.mmprl import MMPRLConfig, MMPRLEmitter, starts_from_map
from mmprl_rl.emitters.standalone_ddpg import StandaloneDDPGConfig, StandaloneDDPGEmitter

__all__ = [
    "AgentBackend",
    "DDPGAgentsConfig",
    "GaussianConfig",
    "GaussianEmitter",
    "IsoLineConfig",
    "IsoLineEmitter",
    "LocalBackend",
    "MMPRLConfig",
    "MMPRLEmitter",
    "StandaloneDDPGConfig",
    "StandaloneDDPGEmitter",
    "iso_line_parameters",
    "starts_from_map",
]
