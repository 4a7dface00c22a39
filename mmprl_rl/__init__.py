"""mmprl-rl: Map-based Multi-Policy Reinforcement Learning (Kume et al.) on TorchRL.

One import per concept (paper sections in brackets):

- :func:`make_env`, :class:`BatchedDomainEnv`: the domains as TorchRL envs (IV-A, IV-B);
- :class:`GridArchive`: the behaviour-performance map (II-B-1, Algorithm 1);
- :class:`QDLoop`, :class:`RunConfig`, :class:`Emitter`: the quality-diversity loop that
  makes every map, and what an emitter (a mutation operator) is;
- :class:`MMPRLEmitter` (III-C, Algorithm 1), :class:`GaussianEmitter` (MAP-Elites,
  IV-E-1), :class:`StandaloneDDPGEmitter` (IV-E-2): the emitters; their DDPG agents run
  on a :class:`LocalBackend` or a ``RayBackend`` (:mod:`mmprl_rl.emitters.ray_backend`);
- :class:`DDPGEnsemble`, :class:`DDPGConfig`: the DDPG agents (II-A, IV-D);
- :class:`MBOA`, :func:`run_adaptation`: adaptation by M-BOA (II-B-2);
- :func:`evaluate_actors`: performance and descriptor of policies in simulation;
- :func:`preset`: the recipes' named configurations.

Names are imported on first use, so ``import mmprl_rl`` stays light.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

__version__ = "0.1.0"

# Intel MKL (PyTorch's CPU BLAS) picks kernels by the operands' memory alignment and a
# batch's size, so one agent's ``baddbmm`` rounded differently with the number of agents
# beside it (one hexapod agent per Ray worker gave another map than two in one process).
# Its conditional numerical reproducibility fixes the code path: the same seed gives the
# same map on any grouping of the agents and on any x86 node with AVX2. Read by MKL at its
# first call, so it is set before any: a user's MKL_CBWR is kept (docs/design.md).
os.environ.setdefault("MKL_CBWR", "AVX2")

_HOMES = {
    "AgentBackend": "mmprl_rl.emitters",
    "ArchiveFormatError": "mmprl_rl.archive",
    "BatchedDomainEnv": "mmprl_rl.sim.envs",
    "Candidates": "mmprl_rl.qd",
    "DDPGConfig": "mmprl_rl.agents",
    "DDPGEnsemble": "mmprl_rl.agents",
    "DescriptorSpace": "domains.common",
    "Emitter": "mmprl_rl.qd",
    "EmitterConfig": "mmprl_rl.qd",
    "EvaluationResult": "mmprl_rl.sim.evaluation",
    "GaussianConfig": "mmprl_rl.emitters",
    "GaussianEmitter": "mmprl_rl.emitters",
    "GridArchive": "mmprl_rl.archive",
    "LocalBackend": "mmprl_rl.emitters",
    "LoopConfig": "mmprl_rl.qd",
    "MBOA": "mmprl_rl.adaptation",
    "MBOAConfig": "mmprl_rl.adaptation",
    "MMPRLConfig": "mmprl_rl.emitters",
    "MMPRLEmitter": "mmprl_rl.emitters",
    "NetworkConfig": "mmprl_rl.networks",
    "QDLoop": "mmprl_rl.qd",
    "RunConfig": "mmprl_rl.qd",
    "StandaloneDDPGConfig": "mmprl_rl.emitters",
    "StandaloneDDPGEmitter": "mmprl_rl.emitters",
    "adapt_in_scenario": "mmprl_rl.adaptation.experiments",
    "build_actor": "mmprl_rl.networks",
    "build_critic": "mmprl_rl.networks",
    "domain_network": "mmprl_rl.networks",
    "evaluate_actors": "mmprl_rl.sim.evaluation",
    "load_domain": "domains.common.registry",
    "make_dm_env": "mmprl_rl.sim.envs",
    "make_env": "mmprl_rl.sim.envs",
    "mboa_for_archive": "mmprl_rl.adaptation.experiments",
    "preset": "mmprl_rl.presets",
    "register_domain": "domains.common.registry",
    "run_adaptation": "mmprl_rl.adaptation",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        value = getattr(importlib.import_module(_HOMES[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mmprl_rl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_HOMES))
