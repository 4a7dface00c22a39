"""The DDPG learner of MMPRL: n agents trained at once on stacked parameters (Sec. III-C).

MMPRL runs several DDPG agents side by side (the paper: 8); one agent is ``num_agents=1``.
:class:`DDPGEnsemble` keeps every network's parameters stacked along a leading agent
dimension and does one batched forward/backward and one fused Adam step for all agents
(the losses are written out in :mod:`mmprl_rl.agents.batched`). Agents stay independent:

* each has its own replay buffer (paper: "each agent uses its own replay buffer at all
  times"), a TorchRL buffer with the :class:`~mmprl_rl.agents.replay.NewestEpisodeSampler`
  and its own seeded generator;
* the summed loss has per-agent gradients (no term mixes agents), and Adam is elementwise
  and runs on per-agent views (:mod:`mmprl_rl.agents.per_agent_adam`), so agent ``i``
  does the arithmetic of a lone agent whatever the ensemble's size;
* noise schedules and generators are per agent.

Agent ``i`` built with ``seeds[i]`` evolves like a one-agent learner built from TorchRL's
``DDPGLoss`` and ``SoftUpdate`` with the same seed and fed the same transitions (same
initial parameters, same replay draws, same noise draws, same maths), up to float rounding
of batched vs. single matrix products (``tests/reference_ddpg.py`` is that learner; tested
in tests/test_agents.py). With ``target_update="block"`` (the paper's) the target networks
are fixed during a block, so the TD targets of the whole block are computed in one batched
pass before the updates.

TD3 (``DDPGConfig(algorithm="td3")``, Fujimoto et al. 2018) is the same learner with a
second critic and its target (stacked like the first, initialised from the agent's own
``"critic2"`` seed), TD3's target (:func:`~mmprl_rl.agents.batched.td3_target`: the
minimum of the target twins at the target actor's action plus clipped smoothing noise
drawn from a per-agent generator), both critics updated on every update by one Adam and
the actor (``-Q1(s, mu(s))``, after the critics' step) by its own Adam on every
``policy_delay``-th update, with the soft target updates (``target_update="update"``)
only then; ``target_update="block"`` keeps one soft update after the block. Snapshots
stay ``{"actor", "critic"}`` with Q1 as the critic.

Switching to an elite (MMPRL, paper Alg. 1, :meth:`DDPGEnsemble.load_snapshot`): the
agent's actor and critic take the elite's parameters; its target networks are reset to
those same parameters (the elite's targets are not stored, and lagging targets of the
agent's old networks would pull the new critic's bootstrap towards a different policy's
values); its Adam moments, its replay buffer (paper: "each agent uses its own replay buffer
at all times") and its noise schedule position are kept (docs/agents.md says why).

Divergence: after each update block, an agent whose block losses, networks, targets or Adam
moments hold a non-finite value is put back to its state at the start of the block (its
networks, targets and Adam moments; that state is finite, being the end of the last good
block or a finite elite loaded since) or, if that state is not finite either, re-initialised
from its seed; :meth:`DDPGEnsemble.load_snapshot` refuses a non-finite elite and the agent
keeps its own state. Both are counted in ``train_block()``'s ``agents_restored``. Adam's step
counter is shared by the agents and goes on. Nothing changes when nothing diverges.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import ReplayBuffer

from mmprl_rl.agents.batched import (
    BatchedActor,
    BatchedCritic,
    actor_loss,
    critic_loss,
    ddpg_losses,
    flat_params,
    params_tensordict,
    td0_target,
    td3_target,
    to_compute_layout,
)
from mmprl_rl.agents.common import (
    TRANSITION_KEYS,
    agent_seeds,
    check_same_structure,
    check_transitions,
    init_critic,
    init_networks,
    sample_chunk_updates,
)
from mmprl_rl.agents.config import DDPGConfig
from mmprl_rl.agents.noise import ScheduledGaussianNoise
from mmprl_rl.agents.numerics import flush_denormal
from mmprl_rl.agents.per_agent_adam import PerAgentAdam
from mmprl_rl.agents.replay import agent_replay_buffer, extend_quietly
from mmprl_rl.checkpoint_rows import RingRows, full_rings
from mmprl_rl.networks import NetworkConfig

__all__ = ["DDPGEnsemble", "join_state_dicts", "split_state_dict"]


def _stacked(modules: Sequence[TensorDictModule]
             ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Online (trainable) and target compute-layout tensors of n agents' modules."""
    online = to_compute_layout(flat_params(torch.stack(
        [TensorDict.from_module(m).detach() for m in modules])))
    target = {k: v.clone() for k, v in online.items()}
    for name, _ in modules[0].module.named_parameters():
        online[name].requires_grad_(True)
    return online, target


class _EnsembleActorNet(nn.Module):
    """nn.Module face of the batched actor, for a TensorDictModule / collector."""

    def __init__(self, ensemble: DDPGEnsemble) -> None:
        super().__init__()
        self._ensemble = [ensemble]  # not a submodule: no parameters of its own

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self._ensemble[0].actor_forward(observation)


class DDPGEnsemble:
    """``num_agents`` independent DDPG agents updated together.

    Args:
        config: Hyper-parameters shared by all agents.
        network_config: Network sizes shared by all agents.
        num_agents: n.

    Keyword Args:
        seed: Agent ``i`` gets seed ``seed + i`` unless ``seeds`` is given.
        seeds: Explicit per-agent seeds (length n).

    Attributes:
        actor_params, critic_params: Stacked online parameters (TensorDicts of batch
            size ``[n]``, the layout of ``TensorDict.from_module`` per agent; views of the
            trained tensors, which hold Linear weights transposed, see
            :mod:`mmprl_rl.agents.batched`).
        target_actor_params, target_critic_params: Stacked target parameters (views too).
        critic2_params, target_critic2_params: TD3's second critic and its target
            (``None`` with DDPG).
        td3: Whether the agents learn with TD3 (``config.algorithm == "td3"``).
        adam: The :class:`~mmprl_rl.agents.per_agent_adam.PerAgentAdam` stepped on every
            update (DDPG: actor and critic groups; TD3: both critics; its ``optimizer``,
            one fused Adam over the stacked parameters, holds the state).
        actor_adam: TD3's actor Adam, stepped on every ``policy_delay``-th update
            (``None`` with DDPG).
        noise: Per-agent scheduled exploration (``num_agents=n``).
        exploration_policy: TensorDict module ``"observation" [n, ..., o] -> "action"``
            with noise, for a collector over an env of batch size ``[n]``.
        replays: The agents' own replay buffers.
        target_noise_generators: TD3's per-agent generators of the target smoothing
            noise (empty with DDPG).
    """

    def __init__(self, config: DDPGConfig, network_config: NetworkConfig, num_agents: int,
                 *, seed: int = 0, seeds: Sequence[int] | None = None) -> None:
        if int(num_agents) < 1:
            raise ValueError(f"DDPGEnsemble num_agents must be >= 1, got {num_agents}")
        self.num_agents = n = int(num_agents)
        if seeds is None:
            seeds = [seed + i for i in range(n)]
        if len(seeds) != n:
            raise ValueError(f"DDPGEnsemble: {n} agents need {n} seeds, got {len(seeds)}")
        self.seeds = [int(s) for s in seeds]
        self.config = config
        self.network_config = network_config
        self.td3 = config.algorithm == "td3"
        derived = [agent_seeds(s) for s in self.seeds]
        nets = [init_networks(network_config, d["networks"]) for d in derived]
        # the tensors that are trained: flat dicts in the compute layout (batched.py)
        self._actor_compute, self._target_actor_compute = _stacked([a for a, _ in nets])
        self._critic_compute, self._target_critic_compute = _stacked([c for _, c in nets])
        self._critics = [self._critic_compute]  # online critics, Q1 first
        self._target_critics = [self._target_critic_compute]
        if self.td3:
            # the twin: its own seed stream, so that the two critics start different
            self._critic2_compute, self._target_critic2_compute = _stacked(
                [init_critic(network_config, d["critic2"]) for d in derived])
            self._critics.append(self._critic2_compute)
            self._target_critics.append(self._target_critic2_compute)
        # module-layout views of the same memory (snapshots, checkpoints, loading elites)
        self.actor_params = params_tensordict(self._actor_compute, n)
        self.critic_params = params_tensordict(self._critic_compute, n)
        self.target_actor_params = params_tensordict(self._target_actor_compute, n)
        self.target_critic_params = params_tensordict(self._target_critic_compute, n)
        self.critic2_params = self.target_critic2_params = None
        if self.td3:
            self.critic2_params = params_tensordict(self._critic2_compute, n)
            self.target_critic2_params = params_tensordict(self._target_critic2_compute, n)
        # every network by its state-dict name (checkpoints, re-initialisation)
        self._networks: dict[str, TensorDict] = {
            "actor": self.actor_params, "critic": self.critic_params,
            "target_actor": self.target_actor_params,
            "target_critic": self.target_critic_params}
        if self.td3:
            self._networks.update(critic2=self.critic2_params,
                                  target_critic2=self.target_critic2_params)
        self._actor_trainable = [v for v in self._actor_compute.values() if v.requires_grad]
        self._critic_trainable = [v for c in self._critics for v in c.values()
                                  if v.requires_grad]
        self._sources = list(self._actor_compute.values()) + [
            v for c in self._critics for v in c.values()]
        self._targets = list(self._target_actor_compute.values()) + [
            v for c in self._target_critics for v in c.values()]
        if self.td3:
            # two Adams: TD3 steps the actor on every policy_delay-th update only
            self.adam = PerAgentAdam([(self._critic_trainable, config.lr_critic)], n)
            self.actor_adam: PerAgentAdam | None = PerAgentAdam(
                [(self._actor_trainable, config.lr_actor)], n)
        else:
            self.adam = PerAgentAdam([(self._actor_trainable, config.lr_actor),
                                      (self._critic_trainable, config.lr_critic)], n)
            self.actor_adam = None
        self._adams = [a for a in (self.adam, self.actor_adam) if a is not None]
        # the same weight SoftUpdate(tau=...) uses: lerp by 1 - (1 - tau)
        self._lerp_weight = 1 - (1 - config.tau)
        self.batched_actor = BatchedActor(network_config)
        self.batched_critic = BatchedCritic(network_config)
        self.noise = ScheduledGaussianNoise(
            network_config.action_low, network_config.action_high, network_config.action_dim,
            schedule=config.noise, num_agents=n, seed=[d["noise"] for d in derived])
        actor_module = TensorDictModule(_EnsembleActorNet(self), in_keys=["observation"],
                                        out_keys=["action"])
        self.exploration_policy = TensorDictSequential(actor_module, self.noise)
        self.replay_generators = [torch.Generator().manual_seed(d["replay"]) for d in derived]
        # TD3's target policy smoothing: per-agent generators, noise in action units
        self.target_noise_generators = [torch.Generator().manual_seed(d["target_noise"])
                                        for d in derived] if self.td3 else []
        half_range = (network_config.action_high - network_config.action_low) / 2
        self._smoothing_std = config.target_noise * half_range
        self._smoothing_clip = config.target_noise_clip * half_range
        self.replays = [
            agent_replay_buffer(config.buffer_size, fraction=config.newest_fraction,
                                batch_size=config.batch_size, newest=config.newest,
                                generator=g)
            for g in self.replay_generators]
        self.env_steps = torch.zeros(n, dtype=torch.long)
        self.episodes = torch.zeros(n, dtype=torch.long)
        self.updates = 0
        self.blocks = 0
        # the state every agent is put back to if its block diverges (_keep_good)
        self._good: list[torch.Tensor] | None = None
        self._restored = 0

    # -- acting -------------------------------------------------------------------------
    def actor_forward(self, observation: torch.Tensor) -> torch.Tensor:
        """Deterministic actions of all agents: ``[n, ..., obs_dim] -> [n, ..., act_dim]``."""
        n = self.num_agents
        if observation.ndim < 2 or observation.shape[0] != n:
            raise ValueError(f"DDPGEnsemble needs observations [num_agents={n}, ..., obs_dim],"
                             f" got {tuple(observation.shape)}")
        flat = observation.reshape(n, -1, observation.shape[-1]).to(torch.float32)
        action = self.batched_actor(self._actor_compute, flat)
        return action.reshape(*observation.shape[:-1], action.shape[-1])

    @torch.no_grad()
    def act(self, observation: torch.Tensor, explore: bool) -> torch.Tensor:
        """Actions of all agents for ``observation [n, ..., obs_dim]``.

        With ``explore`` each agent adds its own scheduled Gaussian noise.
        """
        action = self.actor_forward(observation)
        return self.noise.perturb(action) if explore else action

    # -- data ---------------------------------------------------------------------------
    def observe(self, transitions: TensorDictBase, *, agent: int | None = None
                ) -> torch.Tensor:
        """Stores transitions in the agents' own buffers and counts finished episodes.

        Args:
            transitions: ``[n, T]`` (one time-ordered stream per agent, e.g. a collector's
                output over an env of batch size ``[n]``), or ``[T]`` with ``agent``.
            agent: Only this agent.

        Returns:
            Episodes that ended, per agent (``[n]``; zeros for agents not observed).
        """
        n = self.num_agents
        ended = torch.zeros(n, dtype=torch.long)
        if agent is not None:
            if not 0 <= agent < n:
                raise IndexError(f"DDPGEnsemble.observe: agent {agent} out of range [0, {n})")
            streams = {agent: transitions}
        else:
            if transitions.ndim < 1 or transitions.shape[0] != n:
                raise ValueError(f"DDPGEnsemble.observe needs transitions [num_agents={n}, T]"
                                 f" (or agent=), got batch size "
                                 f"{tuple(transitions.batch_size)}")
            streams = {i: transitions[i] for i in range(n)}
        for i, stream in streams.items():
            data = check_transitions(stream, what=f"transitions of agent {i}")
            extend_quietly(self.replays[i], data)
            ended[i] = int(data.get(("next", "done")).sum())
            self.env_steps[i] += data.numel()
        if bool(ended.any()):
            self.episodes += ended
            self.noise.end_episode(ended)
        return ended

    def ready(self) -> bool:
        """Whether every agent's buffer holds enough transitions for an update block."""
        need = max(1, self.config.warmup_steps)
        return all(len(rb) >= need for rb in self.replays)

    # -- learning -----------------------------------------------------------------------
    def _sample_block(self) -> dict[str, torch.Tensor]:
        cfg = self.config
        U, B = cfg.updates_per_block, cfg.batch_size
        chunk = sample_chunk_updates(B)
        per_agent = []
        for rb in self.replays:
            rb.sampler.start_block()
            parts, done = [], 0
            while done < U:
                k = min(chunk, U - done)
                parts.append(rb.sample(k * B))
                done += k
            per_agent.append(torch.cat(parts) if len(parts) > 1 else parts[0])
        data = torch.stack(per_agent)  # [n, U * B]
        out = {}
        for key in TRANSITION_KEYS:
            value = data.get(key)
            # [n, U*B, ...] -> [U, n, B, ...], contiguous per update
            value = value.reshape(self.num_agents, U, B, *value.shape[2:]).transpose(0, 1)
            out[key if isinstance(key, str) else "next_" + key[1]] = value.contiguous()
        return out

    def _smoothing_noise(self, updates: int) -> torch.Tensor:
        """TD3's clipped target smoothing noise of a block, ``[U, n, B, action_dim]``.

        Agent ``i`` draws one ``[B, action_dim]`` standard normal per update from its own
        generator (as TorchRL's ``TD3Loss`` draws ``randn_like(action)`` per loss), scaled
        by ``target_noise`` and clipped to ``target_noise_clip`` half-widths.
        """
        cfg = self.config
        noise = torch.empty(updates, self.num_agents, cfg.batch_size,
                            self.network_config.action_dim)
        for i, g in enumerate(self.target_noise_generators):
            for u in range(updates):
                noise[u, i].normal_(generator=g)
        return (noise * self._smoothing_std).clamp(-self._smoothing_clip,
                                                   self._smoothing_clip)

    def _td_targets(self, next_obs: torch.Tensor, reward: torch.Tensor,
                    terminated: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        """The TD targets ``[n, B]``: DDPG's TD(0) or TD3's (twin minimum, smoothing)."""
        if not self.td3:
            return td0_target(self.batched_actor, self.batched_critic,
                              self._target_actor_compute, self._target_critic_compute,
                              next_obs=next_obs, reward=reward, terminated=terminated,
                              gamma=self.config.gamma)
        return td3_target(self.batched_actor, self.batched_critic, self._target_actor_compute,
                          self._target_critics, next_obs=next_obs, reward=reward,
                          terminated=terminated, gamma=self.config.gamma,
                          smoothing_noise=noise, action_low=self.network_config.action_low,
                          action_high=self.network_config.action_high)

    def _adam_step(self, loss: torch.Tensor) -> None:
        """DDPG: gradients of ``loss`` (``torch.autograd.grad``: no ``.grad`` to accumulate
        and zero) and one per-agent Adam step of actor and critic."""
        self.adam.step(torch.autograd.grad(loss, self._actor_trainable
                                           + self._critic_trainable))

    def _td3_update(self, obs: torch.Tensor, action: torch.Tensor, target: torch.Tensor,
                    *, delayed: bool) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """One TD3 update: both critics, then, if ``delayed``, the actor.

        The actor follows ``-Q1(s, mu(s))`` of the critic just updated, on the same batch
        (TD3 paper, Alg. 1; TorchRL's TD3 training loop). Returns ``(loss_actor or None,
        loss_value, pred_value)``, each ``[n]``.
        """
        loss_value, pred = critic_loss(self.batched_critic, self._critics, obs=obs,
                                       action=action, target=target)
        self.adam.step(torch.autograd.grad(loss_value.sum(), self._critic_trainable))
        if not delayed:
            return None, loss_value, pred
        loss_actor = actor_loss(self.batched_actor, self.batched_critic, self._actor_compute,
                                self._critic_compute, obs=obs)
        self.actor_adam.step(torch.autograd.grad(loss_actor.sum(), self._actor_trainable))
        return loss_actor, loss_value, pred

    def _soft_update(self) -> None:
        with torch.no_grad():
            torch._foreach_lerp_(self._targets, self._sources, self._lerp_weight)

    def train_block(self) -> dict[str, torch.Tensor]:
        """One block of ``updates_per_block`` updates for every agent, then soft updates.

        Returns:
            Per-agent block means ``loss_actor``, ``loss_value``, ``pred_value`` (each
            ``[n]``; a diverged agent's are its non-finite ones), ``updates`` (per agent)
            and ``agents_restored``: agents put back to a good state (module docstring)
            in this block, plus non-finite elites refused since the last block. With TD3,
            ``loss_value`` is the sum of the twins' losses, ``pred_value`` is Q1's, and
            ``loss_actor`` the mean over the block's actor updates (a block without one,
            ``updates_per_block < policy_delay``, reports the actor's loss on its last
            batch, without a step).
        """
        if not all(len(rb) for rb in self.replays):
            raise RuntimeError("DDPGEnsemble.train_block: an agent's replay buffer is empty;"
                               " call observe() first")
        self._keep_good()
        with flush_denormal(self.config.flush_denormal):
            stats = self._train_block()
        bad = ~(self._agents_finite(self._state_tensors())
                & torch.isfinite(torch.stack([stats["loss_actor"], stats["loss_value"],
                                              stats["pred_value"]])).all(0))
        if bool(bad.any()):
            self._restore([int(i) for i in torch.nonzero(bad).flatten()])
        stats["agents_restored"] = self._restored
        self._restored = 0
        return stats

    # -- divergence ---------------------------------------------------------------------
    def _state_tensors(self) -> list[torch.Tensor]:
        """Networks, targets, then the Adam moments once they exist; each ``[n, ...]``.

        TD3's actor Adam comes last: its moments appear after the critics' (the critics
        step first), so moments created during a block are always at the end.
        """
        return [t.detach() for t in self._sources] + self._targets + self._moments()

    def _moments(self) -> list[torch.Tensor]:
        """Every Adam's existing ``exp_avg`` / ``exp_avg_sq`` tensors (``[n, ...]``)."""
        return [adam.optimizer.state[p][name] for adam in self._adams
                for group in adam.optimizer.param_groups for p in group["params"]
                for name in ("exp_avg", "exp_avg_sq") if name in adam.optimizer.state[p]]

    def _agents_finite(self, tensors: Sequence[torch.Tensor]) -> torch.Tensor:
        """Per agent, whether all its values in ``tensors`` are finite (``[n]`` bool).

        One sum per tensor and agent: a NaN or an infinity propagates; a sum that
        overflows (values near 1e38) counts as divergence too.
        """
        n = self.num_agents
        with torch.no_grad():
            sums = torch.stack([t.reshape(n, -1).sum(1, dtype=torch.float32)
                                for t in tensors])
        return torch.isfinite(sums).all(0)

    @torch.no_grad()
    def _keep_good(self) -> None:
        """Copies every agent's state at the start of a block (see the module docstring)."""
        tensors = self._state_tensors()
        if self._good is None or len(self._good) != len(tensors):
            self._good = [t.clone() for t in tensors]
        else:
            for good, t in zip(self._good, tensors, strict=True):
                good.copy_(t)

    @torch.no_grad()
    def _restore(self, agents: Sequence[int]) -> None:
        """Puts ``agents`` back to the block's start state, or re-initialises them.

        Adam moments created during the block (the first one) are put back to zero.
        """
        tensors = self._state_tensors()
        good = self._good or []
        finite = self._agents_finite(good) if good else torch.zeros(self.num_agents,
                                                                    dtype=torch.bool)
        for i in agents:
            if bool(finite[i]):
                for j, live in enumerate(tensors):
                    if j < len(good):
                        live[i].copy_(good[j][i])
                    else:
                        live[i].zero_()
            else:
                self._reinitialise(i)
            self._restored += 1

    @torch.no_grad()
    def _reinitialise(self, i: int) -> None:
        """Agent ``i``'s initial networks (from its seed) as networks and targets, and
        zero Adam moments."""
        seeds = agent_seeds(self.seeds[i])
        actor, critic = init_networks(self.network_config, seeds["networks"])
        modules = {"actor": actor, "critic": critic}
        if self.td3:
            modules["critic2"] = init_critic(self.network_config, seeds["critic2"])
        for name, module in modules.items():
            fresh = TensorDict.from_module(module).detach()
            self._networks[name][i].update_(fresh)
            self._networks["target_" + name][i].update_(fresh)
        for moment in self._moments():
            moment[i].zero_()

    def _train_block(self) -> dict[str, torch.Tensor]:
        cfg = self.config
        per_update = cfg.target_update == "update"
        batch = self._sample_block()
        U, B, n = cfg.updates_per_block, cfg.batch_size, self.num_agents
        noise = self._smoothing_noise(U) if self.td3 else None
        next_obs, reward = batch["next_observation"], batch["next_reward"]
        terminated = batch["next_terminated"]
        targets = None
        if not per_update:
            # targets are fixed during the block: one pass for the whole block, done in
            # [n, chunk*B] slabs to bound memory
            step = max(1, (1 << 15) // B)
            parts = []
            for start in range(0, U, step):
                sl = slice(start, start + step)
                k = next_obs[sl].shape[0]

                def merge(x: torch.Tensor | None, k: int = k) -> torch.Tensor | None:
                    # [k, n, B, ...] -> [n, k*B, ...]
                    return None if x is None else x.transpose(0, 1).reshape(
                        n, k * B, *x.shape[3:])

                y = self._td_targets(merge(next_obs[sl]), merge(reward[sl]),
                                     merge(terminated[sl]),
                                     merge(None if noise is None else noise[sl]))
                parts.append(y.reshape(n, k, B).transpose(0, 1))
            targets = torch.cat(parts)  # [U, n, B]
        stats = torch.zeros(3, n)
        actor_updates = 0
        obs, action = batch["observation"], batch["action"]
        for u in range(U):
            y = targets[u] if targets is not None else self._td_targets(
                next_obs[u], reward[u], terminated[u], None if noise is None else noise[u])
            if self.td3:
                delayed = (self.updates + u + 1) % cfg.policy_delay == 0
                loss_actor, loss_value, pred = self._td3_update(obs[u], action[u], y,
                                                                delayed=delayed)
            else:
                delayed = True
                loss_actor, loss_value, pred = ddpg_losses(
                    self.batched_actor, self.batched_critic, self._actor_compute,
                    self._critic_compute, obs=obs[u], action=action[u], target=y)
                self._adam_step((loss_actor + loss_value).sum())
            if per_update and delayed:
                self._soft_update()
            with torch.no_grad():
                stats[1:] += torch.stack([loss_value, pred])
                if loss_actor is not None:
                    stats[0] += loss_actor
                    actor_updates += 1
        if not per_update:
            self._soft_update()
        if actor_updates == 0:  # TD3 with updates_per_block < policy_delay
            with torch.no_grad():
                stats[0] = actor_loss(self.batched_actor, self.batched_critic,
                                      self._actor_compute, self._critic_compute, obs=obs[-1])
            actor_updates = 1
        self.updates += U
        self.blocks += 1
        stats[0] /= actor_updates
        stats[1:] /= U
        return {"loss_actor": stats[0], "loss_value": stats[1], "pred_value": stats[2],
                "updates": U}

    # -- elites -------------------------------------------------------------------------
    def _check_agent(self, i: int) -> None:
        if not 0 <= i < self.num_agents:
            raise IndexError(f"DDPGEnsemble: agent {i} out of range [0, {self.num_agents})")

    def snapshot(self, i: int) -> TensorDict:
        """Agent ``i``'s actor and critic, cloned, as ``{"actor", "critic"}``.

        With TD3 the critic is Q1, so maps hold the same entries whichever algorithm made
        them (docs/agents.md, "TD3").

        Each entry has the layout of ``TensorDict.from_module`` of the agent's module
        (:func:`~mmprl_rl.networks.build_actor` / ``build_critic``); it does not change
        when the agent trains on.
        """
        self._check_agent(i)
        return TensorDict({"actor": self.actor_params[i].detach().clone(),
                           "critic": self.critic_params[i].detach().clone()}, batch_size=[])

    @torch.no_grad()
    def load_snapshot(self, i: int, snapshot: TensorDictBase) -> bool:
        """Agent ``i`` continues from an elite's actor AND critic (paper Alg. 1).

        Its targets are reset to the loaded parameters; its Adam moments, replay buffer and
        noise schedule position are kept. An elite with a non-finite value is refused: the
        agent keeps its own state and the next ``train_block()`` counts it in
        ``agents_restored``.

        With TD3 the elite's critic is loaded as Q1 (the critic :meth:`snapshot` stores,
        the one TD3's actor follows) and the agent keeps its own Q2 and Q2's target:
        loading the same critic into both would make the twins equal, and twins that
        start equal and learn from the same batches stay equal, which undoes the minimum
        of two estimates that TD3's target is built on.

        Returns:
            Whether the elite was loaded.
        """
        self._check_agent(i)
        for name, live in (("actor", self.actor_params), ("critic", self.critic_params)):
            if name not in snapshot.keys():
                raise KeyError(f"snapshot lacks {name!r}; it has {sorted(snapshot.keys())}")
            check_same_structure(live[i], snapshot[name], name)
        values = [v for name in ("actor", "critic")
                  for v in snapshot[name].values(include_nested=True, leaves_only=True)]
        if not all(bool(torch.isfinite(v).all()) for v in values):
            self._restored += 1
            return False
        for name, live, target in (
                ("actor", self.actor_params, self.target_actor_params),
                ("critic", self.critic_params, self.target_critic_params)):
            live[i].update_(snapshot[name])
            target[i].update_(snapshot[name])
        return True

    # -- checkpoints --------------------------------------------------------------------
    def state_dict(self, *, include_replay: bool = False) -> dict[str, Any]:
        """Everything needed to continue bit-exactly; replay buffers only if asked.

        TD3 adds ``"critic2"``, ``"target_critic2"``, ``"actor_optimizer"`` (the actor's
        Adam; ``"optimizer"`` is then the critics') and ``"target_noise_rng"``.
        """
        return {
            "config": self.config.to_dict(),
            "network_config": self.network_config.to_dict(),
            "seeds": list(self.seeds),
            **{name: td.detach().clone() for name, td in self._networks.items()},
            "optimizer": self.adam.state_dict(),
            **({"actor_optimizer": self.actor_adam.state_dict()} if self.td3 else {}),
            "noise": self.noise.state_dict(),
            "replay_rng": [g.get_state() for g in self.replay_generators],
            **({"target_noise_rng": [g.get_state() for g in self.target_noise_generators]}
               if self.td3 else {}),
            "replays": [_replay_state(rb) for rb in self.replays] if include_replay else None,
            "counters": {"env_steps": self.env_steps.clone(), "episodes": self.episodes.clone(),
                         "updates": self.updates, "blocks": self.blocks},
        }

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict` (without replay buffers, the buffers are emptied)."""
        if state["network_config"] != self.network_config.to_dict():
            raise ValueError(f"checkpoint networks {state['network_config']} differ from this"
                             f" ensemble's {self.network_config.to_dict()}")
        if len(state["seeds"]) != self.num_agents:
            raise ValueError(f"checkpoint has {len(state['seeds'])} agents, this ensemble "
                             f"{self.num_agents}")
        if ("critic2" in state) != self.td3:
            mine, theirs = ("TD3", "DDPG") if self.td3 else ("DDPG", "TD3")
            raise ValueError(f"checkpoint is of {theirs} agents, this ensemble's are {mine}")
        for name, td in self._networks.items():
            check_same_structure(td, state[name], name)
            td.update_(state[name])
        self.adam.load_state_dict(state["optimizer"])
        if self.td3:
            self.actor_adam.load_state_dict(state["actor_optimizer"])
            for g, rng in zip(self.target_noise_generators, state["target_noise_rng"],
                              strict=True):
                g.set_state(rng)
        self.noise.load_state_dict(state["noise"])
        for i, rb in enumerate(self.replays):
            if state["replays"] is not None:
                rb.load_state_dict(full_rings(state["replays"][i]))
            else:
                rb.empty()
            self.replay_generators[i].set_state(state["replay_rng"][i])
            rb.set_rng(self.replay_generators[i])
        counters = state["counters"]
        self.env_steps.copy_(counters["env_steps"])
        self.episodes.copy_(counters["episodes"])
        self.updates = int(counters["updates"])
        self.blocks = int(counters["blocks"])


def _replay_state(buffer: ReplayBuffer) -> dict[str, Any]:
    """``buffer.state_dict()`` with its transitions as a
    :class:`~mmprl_rl.checkpoint_rows.RingRows`, so that a run's checkpoint appends only
    the transitions written since the previous one (TorchRL loads it as the plain dict
    of columns it is)."""
    state = buffer.state_dict()
    storage = state["_storage"]
    if storage["initialized"] and storage["_storage"]:
        storage["_storage"] = RingRows(storage["_storage"],
                                       written=state["_writer"]["_write_count"])
    return state


# -- per-agent states (any grouping of a run's agents loads them) ---------------------
# the entries of a state dict that hold networks, Adams and per-agent generators (TD3's
# are absent from a DDPG ensemble's)
_NETWORKS = ("actor", "critic", "target_actor", "target_critic", "critic2", "target_critic2")
_OPTIMIZERS = ("optimizer", "actor_optimizer")
_GENERATORS = ("replay_rng", "target_noise_rng")


def _present(state: Mapping[str, Any], names: Sequence[str]) -> list[str]:
    return [name for name in names if name in state]


def _agent_optimizer(optimizer: Mapping[str, Any], j: int) -> dict[str, Any]:
    """Row ``j``'s Adam moments (copies) and the shared step counters."""
    moments = {key: {name: (value.clone() if name == "step" else value[j].clone())
                     for name, value in per_param.items()}
               for key, per_param in optimizer["state"].items()}
    return {"state": moments, "param_groups": optimizer["param_groups"]}


def _join_optimizers(optimizers: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One stacked Adam state of per-agent ones (:func:`_agent_optimizer`)."""
    first = optimizers[0]
    moments: dict[Any, dict[str, Any]] = {}
    for key, per_param in first["state"].items():
        moments[key] = {}
        for name, value in per_param.items():
            if name == "step":
                if any(not torch.equal(o["state"][key][name], value) for o in optimizers):
                    raise ValueError("the agents' optimisers took different numbers of steps")
                moments[key][name] = value.clone()
            else:
                moments[key][name] = torch.stack([o["state"][key][name] for o in optimizers])
    if any(len(o["state"]) != len(moments) for o in optimizers):
        raise ValueError("only some of the agents have optimiser state")
    return {"state": moments, "param_groups": first["param_groups"]}


def split_state_dict(ensemble_state: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Cuts a :meth:`DDPGEnsemble.state_dict` into one self-contained state per agent.

    Row ``j`` gets its slice of the stacked networks and Adam moments (copies, so that
    saving one agent does not save the ensemble's storage), its seed, noise counter and
    generator, its replay generator and buffer (and TD3's target noise generator), and its
    counters: nothing in it depends on which other agents shared the ensemble
    (:func:`join_state_dicts` regroups them).
    """
    noise = ensemble_state["noise"]
    counters = ensemble_state["counters"]
    replays = ensemble_state["replays"]
    out = []
    for j in range(len(ensemble_state["seeds"])):
        out.append({
            "seed": int(ensemble_state["seeds"][j]),
            **{name: ensemble_state[name][j].clone()
               for name in _present(ensemble_state, _NETWORKS)},
            **{name: _agent_optimizer(ensemble_state[name], j)
               for name in _present(ensemble_state, _OPTIMIZERS)},
            "noise": {"episode": noise["episode"][j].clone(),
                      "rng": noise["_extra_state"]["rng"][j]},
            **{name: ensemble_state[name][j]
               for name in _present(ensemble_state, _GENERATORS)},
            "replay": None if replays is None else replays[j],
            "counters": {"env_steps": int(counters["env_steps"][j]),
                         "episodes": int(counters["episodes"][j]),
                         "updates": int(counters["updates"]),
                         "blocks": int(counters["blocks"])},
        })
    return out


def join_state_dicts(template: Mapping[str, Any], agents: Sequence[Mapping[str, Any]]
                ) -> dict[str, Any]:
    """The :meth:`DDPGEnsemble.state_dict` of a group made of per-agent states.

    Args:
        template: A state dict of the ensemble that will load the result (its config,
            networks and optimiser layout).
        agents: One :func:`split_state_dict` state per row of that ensemble, in row order.

    Raises:
        ValueError: If the agents trained a different number of steps (they train in
            lock-step in a run) or only some of them carry replay buffers.
    """
    first = agents[0]
    replays = [a["replay"] for a in agents]
    if any(r is None for r in replays) and not all(r is None for r in replays):
        raise ValueError("only some of the agents carry their replay buffers")
    noise = dict(template["noise"])
    noise["episode"] = torch.stack([a["noise"]["episode"] for a in agents])
    noise["_extra_state"] = {"rng": [a["noise"]["rng"] for a in agents]}
    return {
        **template,
        "seeds": [a["seed"] for a in agents],
        **{name: torch.stack([a[name] for a in agents])
           for name in _present(template, _NETWORKS)},
        **{name: _join_optimizers([a[name] for a in agents])
           for name in _present(template, _OPTIMIZERS)},
        "noise": noise,
        **{name: [a[name] for a in agents] for name in _present(template, _GENERATORS)},
        "replays": None if replays[0] is None else replays,
        "counters": {"env_steps": torch.tensor([a["counters"]["env_steps"] for a in agents]),
                     "episodes": torch.tensor([a["counters"]["episodes"] for a in agents]),
                     "updates": first["counters"]["updates"],
                     "blocks": first["counters"]["blocks"]},
    }
