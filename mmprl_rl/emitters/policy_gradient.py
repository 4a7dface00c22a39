"""Policy-gradient children from a critic the whole run shares (PGA-ME's other half).

MMPRL (paper Sec. III-C) varies elites only through its DDPG agents, each with its own
critic. PGA-ME (Nilsson & Cully 2021; QDax's ``PGAMEEmitter``) pairs the genetic iso+line
children (:mod:`mmprl_rl.emitters.iso_line`) with policy-gradient ones made from ONE
critic trained on the transitions of every evaluated episode:

* the **shared critic** is a TD3 learner (twin critics, target smoothing, a delayed
  actor; :class:`~mmprl_rl.agents.DDPGEnsemble` with one agent and
  ``algorithm="td3"``) whose replay buffer is filled by this process's evaluation
  episodes: the round's iso+line children, its policy-gradient children, its greedy
  actor and the re-measured elites, all recorded by
  :func:`~mmprl_rl.evaluation.evaluate_actors` (``transitions=True``). After each round it
  does ``critic.updates_per_block`` TD3 updates on uniform draws from that buffer
  (``critic.newest_fraction = 0``). The agents' own training transitions stay in their
  workers and are not shared;
* a **policy-gradient child** is an elite's actor (drawn uniformly from the map as it
  stood before the round) after ``steps`` Adam steps of learning rate ``lr`` on
  ``-Q1(s, mu(s))`` of the shared critic, each step on a batch of states drawn from the
  buffer (:func:`policy_gradient_actors`). It carries its parent's critic, as an
  iso+line child does: the critics the map stores are of the agents' architecture;
* the **greedy actor** is the TD3 learner's own actor, trained against the shared
  critic; with ``greedy`` it is offered every round as one more candidate (QDax's
  actor injection), carrying the critic of the round's first policy-gradient parent.

Before the buffer holds ``critic.warmup_steps`` transitions a round makes no
policy-gradient children and no greedy candidate, and the critic does not learn.

An elite's OWN critic does not improve its actor (docs/results.md, "What a child adds
over its parent run again"): the critics in the map were trained on one agent's data,
for its policy of that time. The shared critic sees the episodes of many elites.

:class:`PolicyGradientOffspring` owns the learner, the parent generator and the
children's simulations; :class:`~mmprl_rl.emitters.MMPRLEmitter` runs it beside its
agents when ``MMPRLConfig.policy_gradient.offspring > 0`` (0, the paper's Algorithm 1,
by default).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from mmprl_rl.agents import DDPG_PRESETS, DDPGConfig, DDPGEnsemble
from mmprl_rl.agents.batched import (
    BatchedActor,
    BatchedCritic,
    actor_loss,
    flat_params,
    params_tensordict,
    to_compute_layout,
)
from mmprl_rl.config import Config
from mmprl_rl.envs import (
    BatchedDomainEnv,
    load_domain,
    restore_simulation_rngs,
    simulation_rngs,
    simulation_seed,
)
from mmprl_rl.evaluation import EvaluationResult, MedianJob
from mmprl_rl.networks import ActorNet, NetworkConfig, build_actor, run_network
from mmprl_rl.qd.emitter import Candidates

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.qd.config import RunConfig

__all__ = ["GREEDY_ID", "POLICY_GRADIENT_ID", "SHARED_CRITIC", "PolicyGradientConfig",
           "PolicyGradientOffspring", "policy_gradient_actors"]

POLICY_GRADIENT_ID = -2
"""``agent_id`` of a policy-gradient child in ``candidates.csv`` (an iso+line child: -1)."""
GREEDY_ID = -3
"""``agent_id`` of the shared learner's greedy actor."""

SHARED_CRITIC = DDPG_PRESETS["fast"].replace(
    algorithm="td3", lr_actor=3e-4, lr_critic=3e-4, buffer_size=1_000_000,
    updates_per_block=100, newest_fraction=0.0, warmup_steps=10_000)
"""The shared critic's TD3 learner: QDax's PGA-ME learning rates (3e-4), batch 256, soft
updates of 0.005 after every actor update, uniform replay over 1 M transitions; 100
updates a round (QDax: 300 a generation of 100 episodes; a round here has about 16-25)."""


@dataclass(frozen=True)
class PolicyGradientConfig(Config):
    """Policy-gradient children per round and the shared critic they follow.

    Attributes:
        offspring: Children per round, each one evaluation episode and one map update
            (0: none, the paper's Algorithm 1).
        steps: Adam steps on ``-Q1(s, mu(s))`` per child (QDax's PGA-ME: 100).
        lr: The children's Adam learning rate (QDax's PGA-ME: 1e-3).
        greedy: Offer the shared learner's own actor every round too.
        critic_hidden: Hidden sizes of the shared critic after its two input branches
            (QDax's PGA-ME: 256-256; the agents' critics are the paper's 64-32).
        critic: How the shared TD3 learner learns (:data:`SHARED_CRITIC`); its
            ``batch_size`` is also the children's batch of states, its
            ``updates_per_block`` the updates a round, its ``warmup_steps`` the
            transitions before the first children.
    """

    offspring: int = 0
    steps: int = 50
    lr: float = 1e-3
    greedy: bool = True
    critic_hidden: tuple[int, ...] = (256, 256)
    critic: DDPGConfig = field(default_factory=lambda: SHARED_CRITIC)

    def __post_init__(self) -> None:
        object.__setattr__(self, "critic_hidden", tuple(self.critic_hidden))
        if self.offspring < 0:
            raise ValueError(f"policy_gradient.offspring must be >= 0, got {self.offspring}")
        if self.steps < 0:
            raise ValueError(f"policy_gradient.steps must be >= 0, got {self.steps}")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"policy_gradient.lr must be finite and > 0, got {self.lr}")
        if not isinstance(self.greedy, bool):
            raise ValueError(f"policy_gradient.greedy must be true or false, got "
                             f"{self.greedy!r}")
        if not self.critic_hidden or any(int(s) < 1 for s in self.critic_hidden):
            raise ValueError(f"policy_gradient.critic_hidden needs sizes >= 1, got "
                             f"{list(self.critic_hidden)}")
        if self.critic.algorithm != "td3":
            raise ValueError(f"policy_gradient.critic.algorithm must be td3, got "
                             f"{self.critic.algorithm!r}")


def policy_gradient_actors(actors: TensorDictBase, critics: TensorDictBase,
                           network_config: NetworkConfig, observations: torch.Tensor, *,
                           lr: float) -> TensorDict:
    """Each actor after one Adam step per entry of ``observations`` on ``-Q(s, mu(s))``
    of its critic (the critics fixed), all actors at once on stacked parameters.

    The summed loss has no term that mixes actors and Adam is elementwise, so actor ``i``
    moves as it would alone (one fresh Adam per call, as QDax's policy-gradient
    variation starts one per offspring).

    Args:
        actors: Stacked actor parameters, batch ``[m]`` (``TensorDict.from_module`` of a
            :func:`~mmprl_rl.networks.build_actor` module), left unchanged.
        critics: Stacked critic parameters of batch ``[m]`` (one per actor) or ``[1]``
            (one critic for all), of ``network_config``'s critic.
        network_config: The sizes of both networks.
        observations: ``[steps, m, B, obs_dim]``: the batch of states of every step and
            actor.
        lr: Adam's learning rate.

    Returns:
        The new actors, batch ``[m]``, in the layout of ``actors``.
    """
    m = actors.batch_size[0]
    if observations.ndim != 4 or observations.shape[1] != m:
        raise ValueError(f"policy_gradient_actors: observations must be [steps, {m}, B, "
                         f"obs_dim], got {list(observations.shape)}")
    params = {k: v.detach().clone() for k, v in
              to_compute_layout(flat_params(actors.detach())).items()}
    with torch.device("meta"):
        trainable_names = [name for name, _ in ActorNet(network_config).named_parameters()]
    trainable = [params[name].requires_grad_(True) for name in trainable_names]
    critic = {k: v.expand(m, *v.shape[1:]) for k, v in
              to_compute_layout(flat_params(critics.detach())).items()}
    actor_net, critic_net = BatchedActor(network_config), BatchedCritic(network_config)
    optimiser = torch.optim.Adam(trainable, lr=lr)
    for obs in observations:
        loss = actor_loss(actor_net, critic_net, params, critic, obs=obs).sum()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    return params_tensordict({k: v.detach() for k, v in params.items()}, m).clone()


class PolicyGradientOffspring:
    """Makes and evaluates a round's policy-gradient children; trains the shared critic.

    Parents come from this object's generator, the children run one noise-free episode
    each in simulations of their own (seeded apart from every other family), and the
    learner has its own seeds: the children depend on the seed, the map and the episodes
    this process recorded, not on the backend.

    Args:
        run: The run's configuration (its domain, scenario, task and networks).
        config: How many children, and the shared critic.
        save_replay: Whether :meth:`state_dict` includes the shared buffer (needed for a
            bit-exact resume).
    """

    def __init__(self, run: RunConfig, config: PolicyGradientConfig, *,
                 save_replay: bool = True) -> None:
        if config.offspring < 1:
            raise ValueError(f"PolicyGradientOffspring needs policy_gradient.offspring >= 1,"
                             f" got {config.offspring}")
        self.config = config
        self.save_replay = save_replay
        self.domain = load_domain(run.domain)
        network = run_network(run)
        self.actor_template = build_actor(network)
        self.network_config = dataclasses.replace(network,
                                                  critic_hidden=config.critic_hidden)
        base = simulation_seed(run.seed, "policy_gradient")
        self.learner = DDPGEnsemble(config.critic, self.network_config, 1,
                                    seed=base % 2**31)
        self.envs = BatchedDomainEnv(run.domain, config.offspring + int(config.greedy),
                                     scenario=run.scenario, seed=base, **run.task_kwargs).envs
        self.generator = torch.Generator().manual_seed(int(run.seed) + 1_299_709)
        self.last_stats: dict[str, float] = {}

    @property
    def ready(self) -> bool:
        """Whether the shared buffer holds ``critic.warmup_steps`` transitions."""
        return self.learner.ready()

    def propose(self, archive: GridArchive) -> TensorDict | None:
        """The round's children (batch ``[offspring (+ 1 greedy)]``, ``actor`` and
        ``critic``), or None while the map is empty or the buffer is warming up."""
        if archive.empty or not self.ready:
            return None
        cfg = self.config
        parents = archive.sample(cfg.offspring, generator=self.generator).snapshots
        actors = parents["actor"]
        if cfg.steps > 0:
            actors = policy_gradient_actors(actors, self.learner.critic_params,
                                            self.network_config, self._states(), lr=cfg.lr)
        critics = parents["critic"].detach().clone()
        if cfg.greedy:
            actors = torch.cat([actors, self.learner.actor_params.detach().clone()])
            critics = torch.cat([critics, critics[:1]])
        return TensorDict({"actor": actors, "critic": critics}, batch_size=[len(critics)])

    def _states(self) -> torch.Tensor:
        """``[steps, offspring, B, obs_dim]`` states drawn uniformly from the buffer."""
        cfg, buffer = self.config, self.learner.replays[0]
        batch = cfg.critic.batch_size
        rows = torch.randint(len(buffer), (cfg.steps * cfg.offspring * batch,),
                             generator=self.generator)
        observations = buffer.storage[rows]["observation"]
        return observations.reshape(cfg.steps, cfg.offspring, batch, -1)

    def job(self, children: TensorDict) -> MedianJob:
        """The children's episodes, one each, as one job of a lockstep run."""
        return MedianJob(children["actor"], self.envs[:children.batch_size[0]], 1)

    def offer(self, children: TensorDict, median: EvaluationResult, every: EvaluationResult,
              *, iteration: int) -> Candidates:
        """The candidates of :meth:`job`'s result (``agent_id`` :data:`POLICY_GRADIENT_ID`,
        the greedy actor's :data:`GREEDY_ID`)."""
        n = children.batch_size[0]
        producer = np.full(n, POLICY_GRADIENT_ID, dtype=np.int64)
        if self.config.greedy:
            producer[-1] = GREEDY_ID
        return Candidates(snapshots=children, performance=median.performance,
                          raw_descriptor=median.raw_descriptor,
                          episode_return=median.episode_return,
                          env_steps=int(every.steps.sum()), agent_id=producer,
                          iteration=np.full(n, iteration, dtype=np.int64), from_map=n,
                          train_stats={"physics_errors": float(every.physics_errors),
                                       **self.last_stats})

    def learn(self, episodes: list[TensorDictBase]) -> dict[str, float]:
        """Stores the recorded episodes and, once warm, does one block of TD3 updates.

        Returns:
            The block's ``shared_critic_loss`` and ``shared_q`` (the mean Q1 of its
            batches), also carried by the next round's children; empty while warming up.
        """
        for episode in episodes:
            if episode.batch_size[0] > 0:
                self.learner.observe(episode, agent=0)
        if not self.ready:
            return {}
        stats = self.learner.train_block()
        self.last_stats = {"shared_critic_loss": float(stats["loss_value"][0]),
                           "shared_q": float(stats["pred_value"][0])}
        return dict(self.last_stats)

    def state_dict(self) -> dict[str, Any]:
        """The learner (with its buffer if ``save_replay``), the generator and every
        simulation's RNG."""
        return {"learner": self.learner.state_dict(include_replay=self.save_replay),
                "generator": self.generator.get_state(), "last_stats": dict(self.last_stats),
                "env_rng": simulation_rngs(self.envs)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: If the checkpoint's children ran in another number of simulations
                (another ``offspring`` or ``greedy``).
        """
        cfg = self.config
        restore_simulation_rngs(self.envs, state["env_rng"],
                                what="evaluates its policy-gradient children",
                                settings=f"policy_gradient.offspring {cfg.offspring}, "
                                         f"greedy {str(cfg.greedy).lower()}")
        self.learner.load_state_dict(state["learner"])
        self.generator.set_state(state["generator"])
        self.last_stats = dict(state["last_stats"])
