"""Where the DDPG agents of an emitter run: in this process or on a cluster.

An MMPRL emitter (:mod:`mmprl_rl.emitters.mmprl`) decides which agents start from an
elite (Algorithm 1's switching rule) and hands the round to a backend, which owns the
agents and their simulations and runs one synchronous iteration of every agent: the DDPG
step ``mu', Q', R <- DDPG(mu, Q, R)`` and the evaluation ``simu(mu')``.
:class:`~mmprl_rl.emitters.local_backend.LocalBackend` runs all agents in one process;
:class:`~mmprl_rl.emitters.ray_backend.RayBackend` spreads groups of agents over a Ray
cluster and gives the same candidates.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, runtime_checkable

from tensordict import TensorDictBase

from mmprl_rl.agents import DDPG_PRESETS, DDPGConfig
from mmprl_rl.networks import run_network
from mmprl_rl.qd.config import EmitterConfig, RunConfig
from mmprl_rl.qd.emitter import Candidates, Emitter

__all__ = ["AgentBackend", "AgentsEmitter", "BackendFactory", "DDPGAgentsConfig", "make_backend"]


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


BackendFactory = Callable[[RunConfig], AgentBackend]


@dataclass(frozen=True)
class DDPGAgentsConfig(EmitterConfig):
    """The DDPG agents an emitter runs (shared by the MMPRL and standalone emitters).

    Attributes:
        num_agents: DDPG agents (paper: 8). Agent ``i`` is seeded ``run.seed + i``.
        steps_per_iteration: Environment steps each agent collects per iteration before
            its block of updates (paper: 1000).
        ddpg: How each agent learns (paper Sec. IV-D: :data:`DDPG_PRESETS` ``"paper"``).
        save_replay: Whether checkpoints include the replay buffers. With them a resumed
            run is bit-identical to an uninterrupted one; without them (the ``paper``
            preset: 8 buffers of 2,000,000 transitions) the agents resume with empty
            buffers and the run continues, but not identically.
        candidate_episodes: Noise-free episodes each agent's candidate runs after its
            iteration; it is offered to the map as its median one
            (:func:`~mmprl_rl.sim.evaluation.evaluate_median_episodes`). Paper: 1, the
            single ``simu(mu')`` of Algorithm 1.
    """

    options: ClassVar[tuple[str, ...]] = ("backend",)
    num_agents: int = 8
    steps_per_iteration: int = 1000
    ddpg: DDPGConfig = field(default_factory=lambda: DDPG_PRESETS["paper"])
    save_replay: bool = True
    candidate_episodes: int = 1

    def __post_init__(self) -> None:
        if self.num_agents < 1:
            raise ValueError(f"num_agents must be >= 1, got {self.num_agents}")
        if self.steps_per_iteration < 1:
            raise ValueError(f"steps_per_iteration must be >= 1, got "
                             f"{self.steps_per_iteration}")
        if self.candidate_episodes < 1:
            raise ValueError(f"candidate_episodes must be >= 1, got "
                             f"{self.candidate_episodes}")

    def describe(self) -> str:
        """The agents and how they learn."""
        d = self.ddpg
        median = (f", candidates the median of {self.candidate_episodes} episodes"
                  if self.candidate_episodes > 1 else "")
        return (f"{self.num_agents} {d.algorithm.upper()} agents (lr {d.lr_actor:g}/"
                f"{d.lr_critic:g}, batch {d.batch_size}, {d.updates_per_block} updates per "
                f"{self.steps_per_iteration} steps{median})")


def make_backend(run: RunConfig, *, backend: AgentBackend | BackendFactory | None = None
                 ) -> AgentBackend:
    """The agents' backend: ``backend`` itself, ``backend(run)``, or a local one."""
    if backend is None:
        from mmprl_rl.emitters.local_backend import LocalBackend

        return LocalBackend(run)
    if isinstance(backend, AgentBackend):
        return backend
    return backend(run)


class AgentsEmitter(Emitter):
    """Base of the emitters whose candidates come from DDPG agents on a backend.

    Args:
        run: The run's configuration (``run.emitter`` a :attr:`config_type`).
        backend: Where the agents run: an :class:`AgentBackend`, a function building one
            from ``run``, or None for :class:`~mmprl_rl.emitters.local_backend.LocalBackend`.
            The emitter closes it.
    """

    config_type: type[DDPGAgentsConfig] = DDPGAgentsConfig

    def __init__(self, run: RunConfig, *, backend: AgentBackend | BackendFactory | None = None
                 ) -> None:
        if not isinstance(run.emitter, self.config_type):
            raise TypeError(f"{type(self).__name__} needs a {self.config_type.__name__}, got "
                            f"{type(run.emitter).__name__}")
        self.run = run
        self.config = run.emitter
        self.network_config = run_network(run)
        self.backend = make_backend(run, backend=backend)

    def offspring_evaluator(self, run: RunConfig, simulations: Mapping[str, int]) -> Any:
        """The backend's evaluator of side emitters' offspring, or None for one in the
        loop's process (:func:`~mmprl_rl.qd.group.make_offspring_evaluator`)."""
        offer = getattr(self.backend, "offspring_evaluator", None)
        return offer(run, simulations) if callable(offer) else None

    def close(self) -> None:
        """Closes the backend."""
        self.backend.close()
