"""The emitters: what makes new candidates for the map (the mutation operators).

- :class:`MMPRLEmitter` (``kind: mmprl``): the paper's DDPG agents with Algorithm 1's
  switching rule (Sec. III-C);
  with, optionally, iso+line children of its elites each round
  (:class:`IsoLineConfig`, PGA-ME's genetic half), policy-gradient children from a
  critic the run shares (:class:`PolicyGradientConfig`, PGA-ME's other half), the top of
  the map re-measured
  (:class:`RemeasureConfig`), and challengers of measured elites measured before they
  may evict them (:class:`Challengers`);
- :class:`GaussianEmitter` (``kind: gaussian``): MAP-Elites' random and Gaussian variation,
  the map-creation baseline (Sec. IV-E-1);
- :class:`StandaloneDDPGEmitter` (``kind: ddpg``): DDPG agents that never read the map and
  keep their best policy, the adaptation baseline (Sec. IV-E-2).

The DDPG agents run on an :class:`AgentBackend`: :class:`LocalBackend` (this process) or
``RayBackend`` (:mod:`mmprl_rl.emitters.ray_agents`, ``pip install .[ray]``).
"""

from mmprl_rl.emitters.backend import AgentBackend
from mmprl_rl.emitters.challengers import Challengers
from mmprl_rl.emitters.gaussian import GaussianConfig, GaussianEmitter
from mmprl_rl.emitters.iso_line import IsoLineConfig, IsoLineOffspring, iso_line_parameters
from mmprl_rl.emitters.local_agents import LocalBackend
from mmprl_rl.emitters.mmprl import (
    DDPGAgentsConfig,
    MMPRLConfig,
    MMPRLEmitter,
    starts_from_map,
)
from mmprl_rl.emitters.policy_gradient import (
    PolicyGradientConfig,
    PolicyGradientOffspring,
    policy_gradient_actors,
)
from mmprl_rl.emitters.remeasure import RemeasureConfig, TopRemeasurement, remeasure_top
from mmprl_rl.emitters.standalone_ddpg import StandaloneDDPGConfig, StandaloneDDPGEmitter

__all__ = [
    "AgentBackend",
    "Challengers",
    "DDPGAgentsConfig",
    "GaussianConfig",
    "GaussianEmitter",
    "IsoLineConfig",
    "IsoLineOffspring",
    "PolicyGradientConfig",
    "PolicyGradientOffspring",
    "LocalBackend",
    "MMPRLConfig",
    "MMPRLEmitter",
    "RemeasureConfig",
    "StandaloneDDPGConfig",
    "StandaloneDDPGEmitter",
    "TopRemeasurement",
    "iso_line_parameters",
    "policy_gradient_actors",
    "remeasure_top",
    "starts_from_map",
]
