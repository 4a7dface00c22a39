"""MMPRL map creation with TD3 instead of DDPG as the mutation operator.

The paper (Sec. III-C) uses DDPG to improve the policies of the map and notes that "other
methods can also be used". In mmprl-rl the agents are a pluggable part: the loop
(:class:`~mmprl_rl.QDLoop`) owns the map, checkpoints and logs; the MMPRL emitter
(:class:`~mmprl_rl.MMPRLEmitter`) owns Algorithm 1's switching rule and calls an
:class:`~mmprl_rl.AgentBackend` once per round. This script writes a small backend whose
agents are TorchRL ``TD3Loss`` learners and hands it to the MMPRL emitter:

    python examples/map_creation_with_td3.py                 # Walker2D, 400 map updates
    python examples/map_creation_with_td3.py --smoke         # seconds (the test suite)

Each agent is one TD3 learner with its own simulation, ``Collector`` and replay buffer.
One iteration of an agent (``run_iteration``): load the elite the emitter picked, if any;
collect ``steps_per_iteration`` steps with Gaussian exploration; a block of TD3 updates;
evaluate the new actor for one noise-free episode (performance, behaviour descriptor).

What the map stores: the archive's elite is ``{"actor", "critic"}`` in the layout of
``domain_network(domain)`` (one critic). TD3 has two. The map keeps Q1, the critic that
TD3's actor loss follows (TorchRL's ``TD3Loss.actor_loss`` uses the first Q net); an agent
that restarts from an elite loads its actor and Q1 and keeps its own Q2, so the twins
stay two different estimates (loading the same critic into both would make them start
equal and move together).

Writes to ``--out``: ``map/`` (load with ``GridArchive.load``), ``metrics.csv``,
``config.json`` (the run; its ``emitter.ddpg`` part is unused here), ``td3.json`` (this
backend's settings), ``checkpoints/``, ``logs/``. A new emitter (not only new agents) is
``examples/custom_emitter.py``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import SoftUpdate, TD3Loss

from mmprl_rl import (
    AgentBackend,
    Candidates,
    GridArchive,
    MMPRLEmitter,
    QDLoop,
    RunConfig,
    build_actor,
    build_critic,
    domain_network,
    evaluate_actors,
    load_domain,
    make_env,
    preset,
)
from mmprl_rl.sim.envs import make_dm_env


@dataclass(frozen=True)
class TD3Settings:
    """TD3 hyper-parameters of every agent (Fujimoto et al. 2018 defaults, smaller batch)."""

    lr: float = 1e-3
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 100
    buffer_size: int = 200_000
    warmup_steps: int = 1000        # no updates before an agent has this many transitions
    updates_per_iteration: int = 1000
    policy_delay: int = 2           # actor and targets every 2nd critic update
    exploration_sigma: float = 0.1  # Gaussian action noise, fraction of the [-1, 1] range
    policy_noise: float = 0.2       # target policy smoothing
    noise_clip: float = 0.5


class TD3Agent:
    """One TD3 learner on the paper's actor and critic (``domain_network(domain)``)."""

    def __init__(self, domain: str, settings: TD3Settings, *, steps_per_iteration: int,
                 scenario: str, task_kwargs: dict[str, Any], seed: int) -> None:
        self.settings = s = settings
        cfg = domain_network(domain)
        torch.manual_seed(seed)
        self.actor = build_actor(cfg)
        self.env = make_env(domain, scenario=scenario, seed=seed, **task_kwargs)
        self.loss = TD3Loss(self.actor, build_critic(cfg), action_spec=self.env.action_spec,
                            num_qvalue_nets=2, policy_noise=s.policy_noise,
                            noise_clip=s.noise_clip)
        self.loss.make_value_estimator(gamma=s.gamma)
        self.target_update = SoftUpdate(self.loss, tau=s.tau)
        self.actor_opt = torch.optim.Adam(self.loss.actor_network_params.values(True, True),
                                          lr=s.lr)
        self.critic_opt = torch.optim.Adam(self.loss.qvalue_network_params.values(True, True),
                                           lr=s.lr)
        exploration = TensorDictSequential(
            self.actor, AdditiveGaussianModule(spec=self.env.action_spec,
                                               sigma_init=s.exploration_sigma,
                                               sigma_end=s.exploration_sigma,
                                               annealing_num_steps=1))
        # A fresh episode each iteration: after loading an elite the old one is not its.
        self.collector = Collector(self.env, exploration, frames_per_batch=steps_per_iteration,
                                   total_frames=-1, reset_at_each_iter=True,
                                   auto_register_policy_transforms=False)
        self._batches = iter(self.collector)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(s.buffer_size),
                                   batch_size=s.batch_size)
        self.updates = 0

    def snapshot(self) -> TensorDict:
        """The elite form: the actor and Q1, detached copies."""
        return TensorDict({"actor": TensorDict.from_module(self.actor).detach().clone(),
                           "critic": self.loss.qvalue_network_params[0].detach().clone()},
                          batch_size=[])

    @torch.no_grad()
    def load_snapshot(self, snapshot: TensorDictBase) -> None:
        """Continue from an elite: actor and Q1 from it, own Q2, targets reset to them."""
        self.loss.actor_network_params.update_(snapshot["actor"])
        self.loss.qvalue_network_params[0].update_(snapshot["critic"])
        self.loss.target_actor_network_params.update_(self.loss.actor_network_params)
        self.loss.target_qvalue_network_params.update_(self.loss.qvalue_network_params)

    def iterate(self) -> tuple[int, dict[str, float]]:
        """Collect one batch, then one block of TD3 updates; returns (steps, stats)."""
        batch = next(self._batches)
        self.buffer.extend(batch.reshape(-1))
        stats: dict[str, list[float]] = {"loss_qvalue": [], "loss_actor": []}
        if len(self.buffer) >= self.settings.warmup_steps:
            for _ in range(self.settings.updates_per_iteration):
                sample = self.buffer.sample()
                critic_loss = self.loss.value_loss(sample)[0]
                self.critic_opt.zero_grad()
                critic_loss.backward()
                self.critic_opt.step()
                stats["loss_qvalue"].append(critic_loss.item())
                self.updates += 1
                if self.updates % self.settings.policy_delay == 0:
                    actor_loss = self.loss.actor_loss(sample)[0]
                    self.actor_opt.zero_grad()
                    actor_loss.backward()
                    self.actor_opt.step()
                    self.target_update.step()
                    stats["loss_actor"].append(actor_loss.item())
        return int(batch.numel()), {k: float(np.mean(v)) for k, v in stats.items() if v}

    def state_dict(self, *, include_replay: bool) -> dict[str, Any]:
        state = {"loss": self.loss.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                 "critic_opt": self.critic_opt.state_dict(), "updates": self.updates,
                 "env_rng": self.env.task.random.get_state()}
        if include_replay:
            state["buffer"] = self.buffer.state_dict()
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.updates = state["updates"]
        self.env.task.random.set_state(state["env_rng"])
        if "buffer" in state:
            self.buffer.load_state_dict(state["buffer"])


class TD3Backend:
    """An :class:`~mmprl_rl.AgentBackend`: ``num_agents`` TD3 agents in one process."""

    def __init__(self, config: RunConfig, settings: TD3Settings = TD3Settings()) -> None:
        self.config = config
        self.num_agents = config.emitter.num_agents
        self.domain = load_domain(config.domain)
        seeds = [int(s.generate_state(1)[0])
                 for s in np.random.SeedSequence(config.seed).spawn(2 * self.num_agents)]
        self.agents = [TD3Agent(config.domain, settings,
                                steps_per_iteration=config.emitter.steps_per_iteration,
                                scenario=config.scenario, task_kwargs=config.task_kwargs,
                                seed=seeds[i]) for i in range(self.num_agents)]
        # Evaluation simulations, apart from the training ones (as the LocalBackend does).
        self.eval_envs = [make_dm_env(config.domain, scenario=config.scenario,
                                      seed=seeds[self.num_agents + i], **config.task_kwargs)
                          for i in range(self.num_agents)]
        self._actor_template = build_actor(domain_network(config.domain))

    def run_iteration(self, starts: Mapping[int, TensorDictBase]) -> Candidates:
        for agent, snapshot in starts.items():
            self.agents[agent].load_snapshot(snapshot)
        env_steps, stats = 0, []
        for agent in self.agents:
            steps, agent_stats = agent.iterate()
            env_steps += steps
            stats.append(agent_stats)
        snapshots = torch.stack([agent.snapshot() for agent in self.agents])
        result = evaluate_actors(self._actor_template, snapshots["actor"], self.eval_envs,
                                 self.domain)
        train_stats = {k: float(np.mean([s[k] for s in stats if k in s]))
                       for k in ("loss_qvalue", "loss_actor") if any(k in s for s in stats)}
        return Candidates(snapshots=snapshots, performance=result.performance,
                          raw_descriptor=result.raw_descriptor,
                          episode_return=result.episode_return,
                          env_steps=env_steps + int(result.steps.sum()),
                          agent_id=np.arange(self.num_agents),
                          iteration=np.zeros(self.num_agents, dtype=np.int64),
                          from_map=len(starts), train_stats=train_stats)

    def state_dict(self, *, include_replay: bool = False) -> dict[str, Any]:
        return {"agents": [a.state_dict(include_replay=include_replay) for a in self.agents],
                "eval_rng": [env.task.random.get_state() for env in self.eval_envs],
                "torch_rng": torch.get_rng_state()}  # exploration and TD3's target noise

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for agent, agent_state in zip(self.agents, state["agents"], strict=True):
            agent.load_state_dict(agent_state)
        for env, rng in zip(self.eval_envs, state["eval_rng"], strict=True):
            env.task.random.set_state(rng)
        torch.set_rng_state(state["torch_rng"])

    def close(self) -> None:
        for agent in self.agents:
            agent.collector.shutdown()


SMOKE_TD3 = TD3Settings(batch_size=32, buffer_size=10_000, warmup_steps=100,
                        updates_per_iteration=10)


def main(*, smoke: bool = False, out: str | Path | None = None, seed: int = 0,
         map_updates: int = 400) -> dict:
    torch.set_num_threads(1)
    if smoke:  # the MMPRL smoke preset's 2 agents alone, 6 rounds
        config = preset("mmprl", "walker2d", "smoke")
        config = config.replace(seed=seed, side_emitters={},
                                loop=config.loop.replace(total_map_updates=12))
        settings = SMOKE_TD3
    else:  # 4 agents (2 start from the map after 10 iterations, 2 after 20), 1000 steps each
        config = preset("mmprl", "walker2d", "demo")
        config = config.replace(
            seed=seed, emitter=config.emitter.replace(num_agents=4, i_init=(10, 10, 20, 20)),
            loop=config.loop.replace(total_map_updates=map_updates))
        settings = TD3Settings(updates_per_iteration=250)
    out = Path(out or f"runs/td3_map_{'smoke' if smoke else 'demo'}")

    backend = TD3Backend(config, settings)
    assert isinstance(backend, AgentBackend)  # the protocol is runtime-checkable
    emitter = MMPRLEmitter(config, backend=backend)  # Algorithm 1 on TD3 agents
    run = QDLoop(config, out_dir=out, emitter=emitter, tensorboard=False)
    # config.json holds the run's config; the TD3 settings are this backend's own.
    out.mkdir(parents=True, exist_ok=True)
    (out / "td3.json").write_text(json.dumps(asdict(settings), indent=2))
    try:
        archive = run.run(progress=not smoke)
    finally:
        emitter.close()  # an emitter passed in is the caller's to close

    stats = archive.stats
    print(f"{len(archive)} elites ({100 * stats.coverage:.2f}% of the map) after "
          f"{run.map_updates} map updates; best {stats.obj_max:.2f} m, "
          f"mean {stats.obj_mean:.2f} m; map in {out / 'map'}")
    return {"archive": archive, "out": out, "config": config, "settings": settings,
            "map": GridArchive.load(out / "map", expected_domain=config.domain),
            "backend": backend, "map_updates": run.map_updates}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="a few seconds (the tests)")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--map-updates", type=int, default=400,
                        help="stop after this many map updates (4 per round)")
    ns = parser.parse_args()
    main(smoke=ns.smoke, out=ns.out, seed=ns.seed, map_updates=ns.map_updates)
