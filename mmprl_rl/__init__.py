"""mmprl-rl: Map-based Multi-Policy Reinforcement Learning (Kume et al.) on TorchRL.

One import per concept (paper sections in brackets):

- :func:`make_env`, :class:`BatchedDomainEnv`: the domains as TorchRL envs (IV-A, IV-B);
- :class:`GridArchive`: the behaviour-performance map (II-B-1, Algorithm 1);
- :class:`DDPGAgent`, :class:`DDPGEnsemble`, :class:`DDPGConfig`: the DDPG agents (II-A,
  IV-D);
- :class:`MapCreation`, :class:`MapCreationConfig`, :class:`LocalBackend`,
  :class:`RayBackend`: map creation, Algorithm 1 with several agents (III-C), in one
  process or on a Ray cluster;
- :class:`MBOA`, :func:`run_adaptation`: adaptation by M-BOA (II-B-2);
- :func:`evaluate_actors`: performance and descriptor of policies in simulation.
"""

from mmprl_rl.adapt_eval import adapt_in_scenario, mboa_for_archive
from mmprl_rl.adaptation import MBOA, MBOAConfig, run_adaptation
from mmprl_rl.agents import DDPGAgent, DDPGConfig, DDPGEnsemble, ddpg_preset
from mmprl_rl.archive import ArchiveFormatError, GridArchive
from mmprl_rl.descriptors import DescriptorSpace
from mmprl_rl.envs import BatchedDomainEnv, load_domain, make_dm_env, make_env, register_domain
from mmprl_rl.evaluation import EvaluationResult, evaluate_actors
from mmprl_rl.map_creation import (
    AgentBackend,
    Candidates,
    LocalBackend,
    MapCreation,
    MapCreationConfig,
    RayBackend,
    map_creation_preset,
)
from mmprl_rl.networks import NETWORK_PRESETS, NetworkConfig, build_actor, build_critic

__version__ = "0.1.0"

__all__ = [
    "AgentBackend",
    "ArchiveFormatError",
    "BatchedDomainEnv",
    "Candidates",
    "DDPGAgent",
    "DDPGConfig",
    "DDPGEnsemble",
    "DescriptorSpace",
    "EvaluationResult",
    "GridArchive",
    "LocalBackend",
    "MBOA",
    "MBOAConfig",
    "MapCreation",
    "MapCreationConfig",
    "NETWORK_PRESETS",
    "NetworkConfig",
    "RayBackend",
    "adapt_in_scenario",
    "build_actor",
    "build_critic",
    "ddpg_preset",
    "evaluate_actors",
    "load_domain",
    "make_dm_env",
    "make_env",
    "mboa_for_archive",
    "map_creation_preset",
    "register_domain",
    "run_adaptation",
]
