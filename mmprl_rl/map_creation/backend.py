"""The interface between the map-creation driver and whatever runs the agents.

The driver (:mod:`mmprl_rl.map_creation.driver`) owns the map, the selection RNG, the
switching rule of Algorithm 1, checkpoints and logs. A backend owns the agents and their
simulations and runs one synchronous iteration of every agent: the DDPG step
``mu', Q', R <- DDPG(mu, Q, R)`` and the evaluation ``simu(mu')``. The local backend
runs all agents in one process; the Ray backend
(:mod:`mmprl_rl.map_creation.ray_backend`) spreads groups of agents over a cluster.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = ["AgentBackend", "Candidates"]


@dataclass
class Candidates:
    """What one synchronous round of all agents offers to the map.

    Attributes:
        snapshots: TensorDict of batch ``[n]`` with ``"actor"`` and ``"critic"`` params.
        performance: Forward distance of each new actor, ``(n,)``.
        raw_descriptor: Raw behaviour descriptor of each, ``(n, d)``.
        episode_return: Return of the evaluation episode, ``(n,)``.
        env_steps: Environment steps this round took (training + evaluation).
        train_stats: Mean losses etc. of the round's updates, per name.
    """

    snapshots: TensorDictBase
    performance: np.ndarray
    raw_descriptor: np.ndarray
    episode_return: np.ndarray
    env_steps: int
    train_stats: dict[str, float]

    @classmethod
    def concatenate(cls, parts: Sequence[Candidates]) -> Candidates:
        """Joins the candidates of agent groups, in the order given (agent order).

        ``env_steps`` add up; each training statistic is the mean over the agents that
        report it (groups weighted by their number of agents).

        Raises:
            ValueError: If ``parts`` is empty.
        """
        if not parts:
            raise ValueError("Candidates.concatenate needs at least one part")
        sizes = [len(p.performance) for p in parts]
        stats: dict[str, float] = {}
        for key in sorted({k for p in parts for k in p.train_stats}):
            weighted = [(p.train_stats[key], n) for p, n in zip(parts, sizes, strict=True)
                        if key in p.train_stats]
            stats[key] = sum(v * n for v, n in weighted) / sum(n for _, n in weighted)
        return cls(snapshots=torch.cat([p.snapshots for p in parts]),
                   performance=np.concatenate([p.performance for p in parts]),
                   raw_descriptor=np.concatenate([p.raw_descriptor for p in parts]),
                   episode_return=np.concatenate([p.episode_return for p in parts]),
                   env_steps=sum(int(p.env_steps) for p in parts), train_stats=stats)


@runtime_checkable
class AgentBackend(Protocol):
    """Runs the agents of Algorithm 1 one synchronous iteration at a time."""

    num_agents: int

    def run_iteration(self, starts: Mapping[int, TensorDictBase]) -> Candidates:
        """One iteration of every agent.

        Args:
            starts: For the agents that continue from the map this iteration, the elite
                snapshot (actor AND critic) to load first; the others continue from
                their own mu', Q'.

        Returns:
            The agents' new actors and critics with their evaluations, in agent order.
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
