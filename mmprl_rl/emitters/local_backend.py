"""The local backend: a group of DDPG agents batched in one process.

One vectorised learner over stacked parameters (:class:`~mmprl_rl.agents.DDPGEnsemble`)
and one TorchRL env whose batch holds a simulation per agent
(:class:`~mmprl_rl.sim.envs.BatchedDomainEnv`, the collector's overhead paid once per batch);
docs/agents.md has the measurements.

One iteration of every agent (docs/design.md):

1. agents chosen by the emitter load an elite's actor AND critic;
2. a TorchRL ``Collector`` gathers ``steps_per_iteration`` steps per agent with the
   agents' scheduled exploration noise, starting fresh episodes (``reset_at_each_iter``);
   the last step of the batch is marked truncated so that episode bookkeeping (noise
   schedule, newest-episode sampler) sees the boundary; bootstrapping is unaffected
   (DDPG cuts it on ``terminated`` only);
3. one block of DDPG updates for all agents at once;
4. each new actor mu' runs one noise-free episode in its own evaluation simulation, or
   ``candidate_episodes = K`` episodes in K simulations of its own and is offered as its
   median one (:func:`~mmprl_rl.sim.evaluation.evaluate_median_episodes`).

Checkpoints hold one self-contained state per agent (:func:`split_agents`): its slice of
the ensemble, its replay buffer, noise and generators, and its simulations' RNG states.
Any grouping of the run's agents (this backend, or the Ray backend's workers) loads them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector

from domains.common import load_domain
from mmprl_rl.agents import DDPGEnsemble
from mmprl_rl.agents.ensemble import join_state_dicts, split_state_dict
from mmprl_rl.networks import build_actor, run_network
from mmprl_rl.qd.config import RunConfig
from mmprl_rl.qd.emitter import Candidates
from mmprl_rl.sim.envs import BatchedDomainEnv, simulation_seed
from mmprl_rl.sim.evaluation import evaluate_median_episodes

__all__ = ["LocalBackend", "agent_states", "split_agents"]


class LocalBackend:
    """Runs DDPG agents of a run in this process (see module docstring).

    Args:
        config: The run's configuration; ``config.emitter`` is a
            :class:`~mmprl_rl.emitters.mmprl.DDPGAgentsConfig` (the MMPRL or the
            standalone DDPG emitter's).
        agents: Which of the run's agents (indices into ``range(num_agents)``,
            contiguous and increasing) this backend runs; default all of them. Agent
            ``i`` gets the same seeds (networks, noise, replay draws, simulations)
            whichever group runs it, so a run split over processes (the Ray backend)
            gives the same agents as one process.

    Raises:
        ValueError: If ``agents`` is empty, not contiguous and increasing, or out of range.
    """

    def __init__(self, config: RunConfig, *, agents: Sequence[int] | None = None) -> None:
        self.config = config
        spec = config.emitter
        total = spec.num_agents
        agents = list(range(total)) if agents is None else [int(a) for a in agents]
        if (not agents or agents != list(range(agents[0], agents[0] + len(agents)))
                or agents[0] < 0 or agents[-1] >= total):
            raise ValueError(f"agents must be a non-empty contiguous increasing range inside "
                             f"[0, {total}), got {agents}")
        self.agents = agents
        self.num_agents = n = len(agents)
        self.domain = load_domain(config.domain)
        self.network_config = run_network(config)
        self.ensemble = DDPGEnsemble(spec.ddpg, self.network_config, n,
                                     seeds=[config.seed + a for a in agents])
        self.train_env = BatchedDomainEnv(config.domain, n, scenario=config.scenario,
                                          seed=simulation_seed(config.seed, "training"),
                                          seed_index=agents[0], **config.task_kwargs)
        # agent a's candidate runs its K episodes in evaluation simulations a*K .. a*K+K-1
        self.episodes = k = spec.candidate_episodes
        self.eval_env = BatchedDomainEnv(config.domain, n * k, scenario=config.scenario,
                                         seed=simulation_seed(config.seed, "evaluation"),
                                         seed_index=agents[0] * k, **config.task_kwargs)
        self.collector = Collector(
            self.train_env, self.ensemble.exploration_policy,
            frames_per_batch=n * spec.steps_per_iteration, total_frames=-1,
            reset_at_each_iter=True, auto_register_policy_transforms=False)
        self._batches = iter(self.collector)
        self._actor_template = build_actor(self.network_config)

    def run_iteration(self, starts: Mapping[int, TensorDictBase]) -> Candidates:
        """One iteration of this backend's agents (see the module docstring).

        Args:
            starts: Elite snapshot per agent (the run's agent indices) to load first.
        """
        for agent, snapshot in starts.items():
            if int(agent) not in self.agents:
                raise ValueError(f"start given for agent {agent}, this backend runs agents "
                                 f"{self.agents}")
            self.ensemble.load_snapshot(int(agent) - self.agents[0], snapshot)
        batch = next(self._batches)
        # The iteration boundary ends every training episode (truncation, not a fall).
        batch[:, -1].set(("next", "truncated"), torch.ones_like(batch[:, -1]["next", "done"]))
        batch[:, -1].set(("next", "done"), torch.ones_like(batch[:, -1]["next", "done"]))
        self.ensemble.observe(batch)
        train_stats: dict[str, float] = {}
        if self.ensemble.ready():
            stats = self.ensemble.train_block()
            train_stats = {k: float(torch.as_tensor(v, dtype=torch.float64).mean())
                           for k, v in stats.items()}
        result, every = evaluate_median_episodes(
            self._actor_template, self.ensemble.actor_params, self.eval_env.envs,
            self.domain, episodes=self.episodes)
        # diverged simulations ended as falls (mmprl_rl.sim.evaluation, BatchedDomainEnv)
        train_stats["physics_errors"] = float(every.physics_errors
                                              + self.train_env.take_physics_errors())
        snapshots = torch.stack([self.ensemble.snapshot(i) for i in range(self.num_agents)])
        env_steps = int(batch.numel()) + int(every.steps.sum())
        return Candidates(snapshots=snapshots, performance=result.performance,
                          raw_descriptor=result.raw_descriptor,
                          episode_return=result.episode_return, env_steps=env_steps,
                          agent_id=np.asarray(self.agents, dtype=np.int64),
                          iteration=np.zeros(self.num_agents, dtype=np.int64),
                          from_map=len(starts),
                          train_stats=train_stats)

    def state_dict(self, *, include_replay: bool = False) -> dict[str, Any]:
        """One state per agent (see :func:`split_agents`), for any grouping to load."""
        return {"written_by": "local", "network_config": self.network_config.to_dict(),
                "agent_states": split_agents(
                    self.ensemble.state_dict(include_replay=include_replay), self.agents,
                    train_rng=[env.task.random.get_state() for env in self.train_env.envs],
                    eval_rng=self._eval_rng_states())}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores this backend's agents from a state of any backend and grouping.

        ``state`` is a :meth:`state_dict` of this or any other :class:`LocalBackend` or
        :class:`~mmprl_rl.emitters.ray_backend.RayBackend` that holds at least this
        backend's agents (older, one-entry-per-group states load too).

        Raises:
            ValueError: If ``state`` lacks some of this backend's agents, holds other
                networks, was seeded otherwise or evaluated another number of episodes
                per candidate.
        """
        by_agent = agent_states(state)
        missing = [a for a in self.agents if a not in by_agent]
        if missing:
            raise ValueError(f"checkpoint holds agents {sorted(by_agent)}, this backend runs "
                             f"{self.agents} (agents {missing} are missing)")
        own, stored = self.network_config.to_dict(), state.get("network_config")
        if stored is not None and stored != own:
            raise ValueError(f"checkpoint networks {stored} differ from this backend's {own}")
        mine = [by_agent[a] for a in self.agents]
        for a, agent, seed in zip(self.agents, mine, self.ensemble.seeds, strict=True):
            if int(agent["seed"]) != seed:
                raise ValueError(f"checkpoint seeds agent {a} with {agent['seed']}, this run "
                                 f"with {seed}")
        for a, agent in zip(self.agents, mine, strict=True):
            rngs = agent["eval_rng"]
            held = len(rngs) if isinstance(rngs, list) else 1
            if held != self.episodes:
                raise ValueError(f"checkpoint evaluates agent {a}'s candidates on {held} "
                                 f"episodes, this run on {self.episodes} "
                                 f"(candidate_episodes)")
        self.ensemble.load_state_dict(
            join_state_dicts(self.ensemble.state_dict(include_replay=False), mine))
        for env, agent in zip(self.train_env.envs, mine, strict=True):
            env.task.random.set_state(agent["train_rng"])
        for i, agent in enumerate(mine):
            rngs = agent["eval_rng"]
            own = self.eval_env.envs[i * self.episodes:(i + 1) * self.episodes]
            for env, rng in zip(own, rngs if self.episodes > 1 else [rngs], strict=True):
                env.task.random.set_state(rng)

    def _eval_rng_states(self) -> list[Any]:
        """Per agent, its evaluation simulation's RNG state (one episode per candidate,
        the older layout) or the list of its ``candidate_episodes`` simulations' states."""
        states = [env.task.random.get_state() for env in self.eval_env.envs]
        if self.episodes == 1:
            return states
        k = self.episodes
        return [states[i * k:(i + 1) * k] for i in range(self.num_agents)]

    def close(self) -> None:
        """Shuts the collector down."""
        self.collector.shutdown()



# -- per-agent states ---------------------------------------------------------------------
def split_agents(ensemble_state: Mapping[str, Any], agents: Sequence[int], *,
                 train_rng: Sequence[Any], eval_rng: Sequence[Any]) -> list[dict[str, Any]]:
    """One self-contained state per agent of this backend: the ensemble's slice
    (:func:`~mmprl_rl.agents.ensemble.split_state_dict`), the run's agent index, and the
    RNG states of the agent's training and evaluation simulations."""
    return [{"agent": int(agent), **state, "train_rng": train, "eval_rng": evaluation}
            for agent, state, train, evaluation in zip(
                agents, split_state_dict(ensemble_state), train_rng, eval_rng, strict=True)]


def agent_states(state: Mapping[str, Any]) -> dict[int, dict[str, Any]]:
    """The per-agent states in a backend's state, by agent index.

    Reads :meth:`LocalBackend.state_dict` and
    :meth:`~mmprl_rl.emitters.ray_backend.RayBackend.state_dict`, and the older layouts
    with one ensemble state per group (``"ensemble"``; Ray's ``"states"``).
    """
    if "agent_states" in state:
        return {int(a["agent"]): a for a in state["agent_states"]}
    if "states" in state:  # older Ray layout: one older local state per group
        return {a: s for group in state["states"] for a, s in agent_states(group).items()}
    agents = [int(a) for a in state["agents"]]
    return dict(zip(agents, split_agents(state["ensemble"], agents,
                                         train_rng=state["train_rng"],
                                         eval_rng=state["eval_rng"]), strict=True))
