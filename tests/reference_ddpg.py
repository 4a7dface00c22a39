"""The one-agent DDPG of TorchRL parts that the library's batched learner is tested against.

:class:`DDPGAgent` wires TorchRL's :class:`~torchrl.objectives.DDPGLoss` (target actor
and target critic, TD(0)), :class:`~torchrl.objectives.SoftUpdate`, Adam, a
:class:`~torchrl.data.ReplayBuffer` over a :class:`~torchrl.data.LazyTensorStorage` with the
:class:`~mmprl_rl.agents.replay.NewestEpisodeSampler`, and the paper's scheduled Gaussian
exploration (:class:`~mmprl_rl.agents.noise.ScheduledGaussianNoise`); :func:`train_ddpg`
drives it through a TorchRL :class:`~torchrl.collectors.Collector` (paper Sec. II-A, IV-D).

It is the straightforward reading of the paper with stock TorchRL objectives, kept out of
the library on purpose: :class:`~mmprl_rl.agents.DDPGEnsemble` (n = 1 included) is the
project's one learner, and tests/test_agents.py checks that its agent ``i`` evolves like
``DDPGAgent(config, network_config, seed=seeds[i])`` fed the same transitions (same
initial networks, replay draws and noise draws via :mod:`mmprl_rl.agents.common`).
``benchmarks/bench_ddpg_update.py`` times it as the baseline of the batched learner
(``from tests.reference_ddpg import DDPGAgent`` from the repository root).

Switching to an elite (:meth:`DDPGAgent.load_snapshot`) has the ensemble's semantics:
actor and critic loaded, targets reset to them, Adam moments, replay buffer and noise
position kept.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from mmprl_rl.agents.common import (
    agent_seeds,
    check_same_structure,
    check_transitions,
    init_networks,
    sample_chunk_updates,
)
from mmprl_rl.agents.config import DDPGConfig
from mmprl_rl.agents.noise import ScheduledGaussianNoise
from mmprl_rl.agents.numerics import flush_denormal
from mmprl_rl.agents.replay import agent_replay_buffer, extend_quietly
from mmprl_rl.networks import NetworkConfig

__all__ = ["DDPGAgent", "TrainResult", "train_ddpg"]


class DDPGAgent:
    """A DDPG agent: actor, critic, targets, Adam, own replay buffer, scheduled noise.

    Args:
        config: Hyper-parameters (:data:`~mmprl_rl.agents.config.DDPG_PRESETS`).
        network_config: Sizes of actor and critic
            (:func:`~mmprl_rl.networks.domain_network`).

    Keyword Args:
        seed: The agent derives the seeds of its networks, replay sampling and noise from
            it (:func:`~mmprl_rl.agents.common.agent_seeds`); it never touches the global
            torch RNG.

    Attributes:
        actor: The policy mu(s), a TensorDictModule ``"observation" -> "action"``.
        critic: Q(s, a), a ValueOperator writing ``"state_action_value"``.
        loss: TorchRL's DDPGLoss with target actor and target critic (TD(0), ``gamma``).
        target_updater: TorchRL's SoftUpdate with ``tau``.
        optimizer: One Adam with two parameter groups (actor, critic).
        noise: The scheduled exploration module.
        exploration_policy: ``actor`` then ``noise`` (give this to a collector).
        replay: The agent's own replay buffer.
    """

    def __init__(self, config: DDPGConfig, network_config: NetworkConfig, *,
                 seed: int = 0) -> None:
        self.config = config
        self.network_config = network_config
        self.seed = int(seed)
        seeds = agent_seeds(self.seed)
        self.actor, self.critic = init_networks(network_config, seeds["networks"])
        self.loss = DDPGLoss(self.actor, self.critic, delay_actor=True, delay_value=True)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=config.gamma)
        self.target_updater = SoftUpdate(self.loss, tau=config.tau)
        self.optimizer = torch.optim.Adam([
            {"params": list(self.loss.actor_network_params.values(True, True)),
             "lr": config.lr_actor},
            {"params": list(self.loss.value_network_params.values(True, True)),
             "lr": config.lr_critic},
        ], fused=True)
        self.noise = ScheduledGaussianNoise(
            network_config.action_low, network_config.action_high, network_config.action_dim,
            schedule=config.noise, seed=seeds["noise"])
        self.exploration_policy = TensorDictSequential(self.actor, self.noise)
        self.replay_generator = torch.Generator().manual_seed(seeds["replay"])
        self.replay = agent_replay_buffer(
            config.buffer_size, fraction=config.newest_fraction, batch_size=config.batch_size,
            newest=config.newest, generator=self.replay_generator)
        self.env_steps = 0
        self.episodes = 0
        self.updates = 0
        self.blocks = 0

    # -- acting -------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, td: TensorDictBase, explore: bool) -> TensorDictBase:
        """Writes ``"action"`` into ``td`` (with exploration noise iff ``explore``)."""
        mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
        with set_exploration_type(mode):
            return self.exploration_policy(td)

    # -- data ---------------------------------------------------------------------------
    def observe(self, transitions: TensorDictBase) -> int:
        """Stores a time-ordered batch of transitions and counts finished episodes.

        Args:
            transitions: Shape ``[T]`` (one env, in time order, as a collector gives
                them), with :data:`TRANSITION_KEYS`.

        Returns:
            The number of episodes that ended in this batch (the noise schedule advances
            by as many).
        """
        data = check_transitions(transitions)
        extend_quietly(self.replay, data)
        ended = int(data.get(("next", "done")).sum())
        self.env_steps += data.numel()
        if ended:
            self.episodes += ended
            self.noise.end_episode(ended)
        return ended

    def ready(self) -> bool:
        """Whether the buffer holds enough transitions for an update block."""
        return len(self.replay) > 0 and len(self.replay) >= self.config.warmup_steps

    # -- learning -----------------------------------------------------------------------
    def train_block(self) -> dict[str, float]:
        """One block of ``updates_per_block`` DDPG updates, then the soft target update.

        The whole block is drawn from the buffer first (the buffer does not change during
        a block, so this equals drawing batch by batch, and the newest-episode guarantee
        applies to the block as a whole), then each update computes TorchRL's DDPG loss,
        back-propagates ``loss_actor + loss_value`` (their gradients touch disjoint
        parameters: the actor loss sees a detached critic, the critic loss only target
        networks) and steps Adam.

        Returns:
            Block means of ``loss_actor``, ``loss_value``, ``pred_value`` and the number of
            ``updates``.
        """
        if not len(self.replay):
            raise RuntimeError("DDPGAgent.train_block: the replay buffer is empty; call "
                               "observe() first")
        with flush_denormal(self.config.flush_denormal):
            return self._train_block()

    def _train_block(self) -> dict[str, float]:
        cfg = self.config
        per_update = cfg.target_update == "update"
        self.replay.sampler.start_block()
        stats = torch.zeros(3)
        chunk = sample_chunk_updates(cfg.batch_size)
        done = 0
        while done < cfg.updates_per_block:
            n = min(chunk, cfg.updates_per_block - done)
            data = self.replay.sample(n * cfg.batch_size).reshape(n, cfg.batch_size)
            for u in range(n):
                out = self.loss(data[u])
                (out["loss_actor"] + out["loss_value"]).backward()
                self.optimizer.step()
                self.optimizer.zero_grad(set_to_none=True)
                if per_update:
                    self.target_updater.step()
                with torch.no_grad():
                    stats += torch.stack([out["loss_actor"], out["loss_value"],
                                          out["pred_value"].mean()])
            done += n
        if not per_update:
            self.target_updater.step()
        self.updates += cfg.updates_per_block
        self.blocks += 1
        stats /= cfg.updates_per_block
        return {"loss_actor": float(stats[0]), "loss_value": float(stats[1]),
                "pred_value": float(stats[2]), "updates": cfg.updates_per_block}

    # -- elites -------------------------------------------------------------------------
    def snapshot(self) -> TensorDict:
        """The agent's current policy and critic, cloned, as ``{"actor", "critic"}``.

        Each entry is ``TensorDict.from_module`` of the module (parameters and buffers),
        detached and cloned: it does not change when the agent trains on.
        """
        return TensorDict({
            "actor": TensorDict.from_module(self.actor).detach().clone(),
            "critic": TensorDict.from_module(self.critic).detach().clone(),
        }, batch_size=[])

    @torch.no_grad()
    def load_snapshot(self, snapshot: TensorDictBase) -> None:
        """Continues from an elite: loads its actor AND critic (paper Alg. 1).

        Targets are reset to the loaded parameters; Adam moments, the replay buffer and
        the noise schedule position are kept (module docstring, docs/agents.md).

        Raises:
            KeyError / ValueError: ``snapshot`` lacks an entry or has other shapes.
        """
        for name, module, target in (
                ("actor", self.actor, self.loss.target_actor_network_params),
                ("critic", self.critic, self.loss.target_value_network_params)):
            if name not in snapshot.keys():
                raise KeyError(f"snapshot lacks {name!r}; it has {sorted(snapshot.keys())}")
            live = TensorDict.from_module(module)
            source = snapshot[name]
            check_same_structure(live, source, name)
            live.update_(source)
            target.update_(source)

    # -- checkpoints --------------------------------------------------------------------
    def state_dict(self, *, include_replay: bool = False) -> dict[str, Any]:
        """Everything needed to continue bit-exactly (networks, targets, Adam, noise, RNG).

        Args:
            include_replay: Also store the replay buffer (its whole allocated storage,
                which can be large: 2e6 Walker2D transitions are about 0.4 GB).
        """
        return {
            "config": self.config.to_dict(),
            "network_config": self.network_config.to_dict(),
            "seed": self.seed,
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "noise": self.noise.state_dict(),
            "replay_rng": self.replay_generator.get_state(),
            "replay": self.replay.state_dict() if include_replay else None,
            "counters": {"env_steps": self.env_steps, "episodes": self.episodes,
                         "updates": self.updates, "blocks": self.blocks},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict` (a checkpoint without replay empties the buffer)."""
        if state["network_config"] != self.network_config.to_dict():
            raise ValueError(f"checkpoint networks {state['network_config']} differ from this"
                             f" agent's {self.network_config.to_dict()}")
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.noise.load_state_dict(state["noise"])
        if state["replay"] is not None:
            self.replay.load_state_dict(state["replay"])
        else:
            self.replay.empty()
        # after the buffer, whose state may carry a generator state of its own
        self.replay_generator.set_state(state["replay_rng"])
        self.replay.set_rng(self.replay_generator)
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.episodes = int(counters["episodes"])
        self.updates = int(counters["updates"])
        self.blocks = int(counters["blocks"])


@dataclass
class TrainResult:
    """What :func:`train_ddpg` returns.

    Attributes:
        episode_returns: Undiscounted return of every episode finished during training.
        episode_end_steps: Env steps (since the start of training) at each episode's end.
        block_stats: The :meth:`DDPGAgent.train_block` statistics of every block.
        frames: Env steps collected.
    """

    episode_returns: list[float] = field(default_factory=list)
    episode_end_steps: list[int] = field(default_factory=list)
    block_stats: list[dict[str, float]] = field(default_factory=list)
    frames: int = 0


def train_ddpg(env_factory: Callable[[], EnvBase], agent: DDPGAgent, *, total_frames: int,
               frames_per_batch: int = 1000, seed: int | None = None,
               max_frames_per_traj: int | None = None,
               init_random_frames: int | None = None,
               callback: Callable[[DDPGAgent, TrainResult], bool | None] | None = None
               ) -> TrainResult:
    """Trains one agent with a TorchRL :class:`~torchrl.collectors.Collector` (paper loop).

    Every ``frames_per_batch`` env steps (paper: 1000) the collector hands a batch to
    :meth:`DDPGAgent.observe`, then (once the buffer holds ``warmup_steps``) the agent runs
    one :meth:`DDPGAgent.train_block`. The collector runs in this process on the agent's
    own :attr:`~DDPGAgent.exploration_policy` object, so updated weights act at once.

    Args:
        env_factory: Builds the (single, non-batched) TorchRL env.
        agent: The agent to train.

    Keyword Args:
        total_frames: Env steps to collect (rounded up to whole blocks).
        frames_per_batch: Env steps between two update blocks.
        seed: Seed of the env (``collector.set_seed``); default ``agent.seed``.
        max_frames_per_traj: Truncate episodes after this many steps (collector option).
        init_random_frames: Uniformly random actions for the first frames (collector
            option; the paper uses none).
        callback: Called after every block with the agent and the running result;
            returning ``True`` stops training.

    Returns:
        The :class:`TrainResult`.
    """
    from torchrl.collectors import Collector  # torchrl >= 0.13 name

    if total_frames < 1:
        raise ValueError(f"train_ddpg: total_frames must be >= 1, got {total_frames}")
    block = int(frames_per_batch)
    total = int(math.ceil(total_frames / block) * block)
    collector = Collector(env_factory, agent.exploration_policy, frames_per_batch=block,
                          total_frames=total, max_frames_per_traj=max_frames_per_traj,
                          init_random_frames=init_random_frames,
                          exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)
    collector.set_seed(agent.seed if seed is None else seed)
    result = TrainResult()
    running = 0.0
    try:
        for batch in collector:
            batch = batch.reshape(-1) if batch.ndim > 1 and batch.shape[0] == 1 else batch
            rewards = batch.get(("next", "reward")).reshape(-1).tolist()
            dones = batch.get(("next", "done")).reshape(-1).tolist()
            for r, d in zip(rewards, dones, strict=True):
                running += r
                result.frames += 1
                if d:
                    result.episode_returns.append(running)
                    result.episode_end_steps.append(result.frames)
                    running = 0.0
            agent.observe(batch)
            if agent.ready():
                result.block_stats.append(agent.train_block())
            if callback is not None and callback(agent, result) is True:
                break
    finally:
        collector.shutdown()
    return result
