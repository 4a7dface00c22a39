"""Where the DDPG agents of an emitter run: in this process or on a cluster.

An MMPRL emitter (:mod:`mmprl_rl.emitters.mmprl`) decides which agents start from an
elite (Algorithm 1's switching rule) and hands the round to a backend, which owns the
agents and their simulations and runs one synchronous iteration of every agent: the DDPG
step ``mu', Q', R <- DDPG(mu, Q, R)`` and the evaluation ``simu(mu')``.
:class:`~mmprl_rl.emitters.local_agents.LocalBackend` runs all agents in one process;
:class:`~mmprl_rl.emitters.ray_agents.RayBackend` spreads groups of agents over a Ray
cluster and gives the same candidates.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from tensordict import TensorDictBase

from mmprl_rl.qd.emitter import Candidates

__all__ = ["AgentBackend"]


@runtime_checkable
class AgentBackend(Protocol):
    """Runs a group of DDPG agents one synchronous iteration at a time."""

    num_agents: int

    def run_iteration(self, starts: Mapping[int, TensorDictBase]) -> Candidates:
        """One iteration of every agent.

        Args:
            starts: For the agents that continue from the map this iteration, the elite
                snapshot (actor AND critic) to load first; the others continue from
                their own mu', Q'.

        Returns:
            The agents' new actors and critics with their evaluations, in agent order
            (``agent_id`` set; ``iteration`` is the emitter's to fill).
        """
        ...

    def state_dict(self, *, include_replay: bool = False) -> dict[str, Any]:
        """Everything needed to continue bit-exactly (networks, optimisers, RNGs)."""
        ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        ...

    def close(self) -> None:
        """Releases processes and simulations."""
        ...
