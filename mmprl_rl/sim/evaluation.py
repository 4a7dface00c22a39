"""Evaluating policies in simulation: performance and behaviour descriptor (Algorithm 1).

Algorithm 1 evaluates every new actor mu' once, ``simu(mu')``, to get its behaviour
descriptor and its performance (forward distance in at most ``EPISODE_STEPS`` control
steps, paper Sec. IV-A). Map creation evaluates one actor per agent per iteration, so
:func:`evaluate_actors` runs ``k`` different actors in lockstep in ``k`` simulations: the
``k`` forward passes are one ``torch.vmap`` call over the stacked actor parameters, and
each simulation is the domain's own dm_control ``Environment``.

Conventions (docs/design.md): the behaviour record of an episode holds the ``behavior``
entry observed after each control step (the reset state is not included); an episode that
terminates early (a fall) ends there, and its distance is the distance covered until then.
A simulation that diverges ends its episode the same way, as a fall at the last finite
state: its distance and behaviour record are those up to that state, and it is flagged in
:attr:`EvaluationResult.diverged`. Divergence is dm_control's ``PhysicsError``, raised on
MuJoCo's own checks of every physics step: a non-finite or huge state (BADQPOS, BADQVEL,
BADQACC) or a non-finite action (BADCTRL, which a non-finite actor or observation gives),
so the guard costs nothing on a step that does not diverge.

One episode is a noisy measure of a policy: the map keeps the best episode each cell was
offered, so lucky episodes crowd its top. :func:`evaluate_median_episodes` runs each actor
for ``K`` episodes and keeps its median one (:func:`median_episode`), the noise-aware rule
of the agents' candidates (``DDPGAgentsConfig.candidate_episodes``) and of any
:class:`~mmprl_rl.qd.Offspring` with ``episodes > 1``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import torch
from dm_control.rl import control
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torch.func import functional_call

from mmprl_rl.agents.batched import BatchedActor, to_compute_layout
from mmprl_rl.networks import ActorNet
from mmprl_rl.sim.batch import make_simulator

__all__ = ["EvaluationResult", "StackedActor", "concatenate_results", "evaluate_actors",
           "MedianJob", "evaluate_median_episodes", "evaluate_median_jobs", "median_episode",
           "median_results", "result_rows"]


@dataclass(frozen=True)
class EvaluationResult:
    """Outcome of one episode per evaluated actor.

    Attributes:
        performance: Forward distance ``x_final - x_initial`` (m), shape ``(k,)``.
        raw_descriptor: The domain's raw behaviour descriptor, shape ``(k, d)``.
        episode_return: Sum of rewards, shape ``(k,)``.
        steps: Control steps until the episode ended, shape ``(k,)``.
        terminated: Whether the episode ended by termination (a fall), shape ``(k,)``; a
            diverged simulation counts as a fall.
        diverged: Whether the simulation diverged (and the episode ended as a fall),
            shape ``(k,)``; ``None`` means none did (results built by other code).
        transitions: With ``transitions=True``, each episode's transitions, one TensorDict
            of batch ``[steps]`` per actor with the entries the agents learn from
            (:data:`~mmprl_rl.agents.TRANSITION_KEYS`); otherwise ``None``.
    """

    performance: np.ndarray
    raw_descriptor: np.ndarray
    episode_return: np.ndarray
    steps: np.ndarray
    terminated: np.ndarray
    diverged: np.ndarray | None = None
    transitions: list[TensorDict] | None = None

    @property
    def physics_errors(self) -> int:
        """How many of the episodes diverged."""
        return 0 if self.diverged is None else int(np.count_nonzero(self.diverged))


class StackedActor:
    """Runs ``k`` actors of one architecture as one batched call.

    The project's own actor (:class:`~mmprl_rl.networks.ActorNet`, exactly that class)
    runs as one ``baddbmm`` a layer on the stacked weights
    (:class:`~mmprl_rl.agents.batched.BatchedActor`, the agents' training forward); any
    other architecture, e.g. a user's, runs through ``torch.vmap(functional_call)``. The
    first is several times faster a step (``benchmarks/bench_stacked_actor.py``); both
    give the same actions up to float32 rounding.

    Args:
        template: An actor module of the architecture (its own parameters are not used;
            its buffers, e.g. the action scale, are).
        params: Stacked parameters, a TensorDict of batch ``[k]`` as
            ``TensorDict.stack([TensorDict.from_module(a) for a in actors])`` gives.
        batched: Use the ``baddbmm`` path when the template is an ``ActorNet`` (False:
            always ``torch.vmap``).
    """

    def __init__(self, template: nn.Module, params: TensorDictBase, *,
                 batched: bool = True) -> None:
        self.template = template
        self.params = params.detach()
        self.k = params.batch_size[0]
        flat = dict(self.params.flatten_keys(".").items())
        buffers = {name: b for name, b in template.named_buffers()}
        self._flat = flat
        self._batched: BatchedActor | None = None
        if batched and type(template) is ActorNet:
            self._batched = BatchedActor.of(template)
            weights = {name: value for name, value in flat.items() if name not in buffers}
            self._flat = to_compute_layout(
                {**weights, **{name: b.expand(self.k) for name, b in buffers.items()}})
            return

        def one(p: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
            return functional_call(template, ({**p, **buffers},), (obs,))

        self._forward = torch.vmap(one, in_dims=(0, 0))

    @torch.no_grad()
    def __call__(self, observation: torch.Tensor) -> torch.Tensor:
        """Maps observations ``(k, obs_dim)`` to actions ``(k, act_dim)``."""
        if self._batched is not None:
            return self._batched(self._flat, observation.unsqueeze(1)).squeeze(1)
        return self._forward(self._flat, observation)


def _actor_net(actor: nn.Module) -> nn.Module:
    # A TensorDictModule keeps the plain network in ``.module``.
    return getattr(actor, "module", actor)


@torch.no_grad()
def evaluate_actors(
    actor_template: nn.Module,
    actor_params: TensorDictBase,
    envs: Sequence[control.Environment],
    domain: ModuleType,
    *,
    max_steps: int | None = None,
    transitions: bool = False,
    batched: bool | None = None,
) -> EvaluationResult:
    """Runs each of ``k`` actors for one episode in its own simulation.

    Args:
        actor_template: The actor architecture: a TensorDictModule from
            :func:`mmprl_rl.networks.build_actor` or its plain network.
        actor_params: Stacked actor parameters, batch ``[k]``, keyed as
            ``TensorDict.from_module`` of ``actor_template`` (a TensorDictModule's
            parameters live under ``"module"``, which is accepted too).
        envs: ``k`` dm_control environments of the domain (reset here).
        domain: The domain module (for ``raw_descriptor`` and ``EPISODE_STEPS``).
        max_steps: Episode length cap; defaults to the domain's ``EPISODE_STEPS``.
        transitions: Also record every episode's transitions
            (:attr:`EvaluationResult.transitions`, e.g. for a critic that learns from the
            evaluated episodes). The last transition of an episode is ``done``; it is
            ``terminated`` only for a fall the task ends (a diverged simulation's episode
            ends at its last finite state, as a truncation).
        batched: Step the simulations as one ``mujoco.batch.Batch`` in native threads
            (:class:`~mmprl_rl.sim.batch.BatchSimulator`, the same episodes bit for bit);
            ``None``: wherever the domain allows it, ``False``: one by one.

    Returns:
        The per-actor :class:`EvaluationResult`. A simulation that diverges during the
        episode (``PhysicsError``: a non-finite state or action) ends it as a fall at its
        last finite state (``terminated`` and ``diverged`` set); with no step done, its
        behaviour record is the reset state's.

    Raises:
        dm_control.rl.control.PhysicsError: If a simulation diverges in its reset (the
            scenario, not the actor, is at fault).
    """
    k = actor_params.batch_size[0]
    if len(envs) != k:
        raise ValueError(f"need one env per actor: {k} actors, {len(envs)} envs")
    net = _actor_net(actor_template)
    if "module" in actor_params.keys() and net is not actor_template:
        actor_params = actor_params.get("module")
    policy = StackedActor(net, actor_params)
    max_steps = int(max_steps or domain.EPISODE_STEPS)
    sim = make_simulator(envs, domain, batched=batched)
    first = sim.reset()
    obs_arr = np.stack([o["observation"] for o in first]).astype(np.float64)
    reset_behaviors = [np.asarray(o["behavior"], dtype=np.float64) for o in first]
    x0 = np.array([float(np.asarray(o["x_position"]).reshape(-1)[0]) for o in first])
    x_last = x0.copy()
    active = np.ones(k, dtype=bool)
    steps = np.zeros(k, dtype=np.int64)
    returns = np.zeros(k)
    terminated = np.zeros(k, dtype=bool)
    diverged = np.zeros(k, dtype=bool)
    behaviors = np.zeros((k, max_steps, len(reset_behaviors[0])))
    record = _Recorder(k, max_steps, obs_arr.shape[1]) if transitions else None
    for _ in range(max_steps):
        ids = np.flatnonzero(active)
        if not len(ids):
            break
        actions = policy(torch.as_tensor(obs_arr, dtype=torch.float32)).numpy()
        if record is not None:
            record.before(ids, steps, obs_arr, actions)
        result = sim.step(ids, actions[ids].astype(np.float64))
        # a diverged simulation ends as a fall at its last finite state; its env is reset
        # by its next user
        lost = ids[result.diverged]
        active[lost] = False
        terminated[lost] = diverged[lost] = True
        ok = ~result.diverged
        rows, out = ids[ok], result.step
        obs_arr[rows] = out.observation[ok]
        behaviors[rows, steps[rows]] = out.behavior[ok]
        x_last[rows] = out.x_position[ok]
        returns[rows] += out.reward[ok]
        if record is not None:
            record.after(rows, steps[rows], obs_arr[rows], out.reward[ok],
                         result.terminated[ok])
        steps[rows] += 1
        ended = result.terminated[ok] | result.truncated[ok]
        active[rows[ended]] = False
        terminated[rows[ended]] = result.terminated[ok][ended]
    raw = np.stack([domain.raw_descriptor(behaviors[i, :n] if n else reset_behaviors[i][None])
                    for i, n in enumerate(steps.tolist())])
    return EvaluationResult(performance=x_last - x0, raw_descriptor=raw,
                            episode_return=returns, steps=steps, terminated=terminated,
                            diverged=diverged,
                            transitions=None if record is None else record.episodes(steps))


class _Recorder:
    """The transitions of a lockstep run, written in place per simulation and step."""

    def __init__(self, k: int, max_steps: int, obs_dim: int) -> None:
        self.obs = np.zeros((k, max_steps, obs_dim), np.float32)
        self.next_obs = np.zeros_like(self.obs)
        self.action: np.ndarray | None = None
        self.reward = np.zeros((k, max_steps), np.float32)
        self.terminal = np.zeros((k, max_steps), bool)
        self._k, self._max = k, max_steps

    def before(self, rows: np.ndarray, steps: np.ndarray, obs: np.ndarray,
               actions: np.ndarray) -> None:
        if self.action is None:
            self.action = np.zeros((self._k, self._max, actions.shape[1]), np.float32)
        self.obs[rows, steps[rows]] = obs[rows]
        self.action[rows, steps[rows]] = actions[rows]

    def after(self, rows: np.ndarray, steps: np.ndarray, next_obs: np.ndarray,
              reward: np.ndarray, terminal: np.ndarray) -> None:
        self.next_obs[rows, steps] = next_obs
        self.reward[rows, steps] = reward
        self.terminal[rows, steps] = terminal

    def episodes(self, steps: np.ndarray) -> list[TensorDict]:
        out = []
        for i, n in enumerate(int(t) for t in steps):
            done = np.zeros((n, 1), bool)
            done[n - 1:] = True  # the episode ends here: a fall, the time limit or a divergence
            action = (self.action[i, :n] if self.action is not None
                      else np.zeros((0, 0), np.float32))
            out.append(TensorDict({
                "observation": torch.from_numpy(self.obs[i, :n].copy()),
                "action": torch.from_numpy(action.copy()),
                "next": {"observation": torch.from_numpy(self.next_obs[i, :n].copy()),
                         "reward": torch.from_numpy(self.reward[i, :n, None].copy()),
                         "done": torch.from_numpy(done),
                         "terminated": torch.from_numpy(self.terminal[i, :n, None].copy())}},
                batch_size=[n]))
        return out


def median_episode(performance: np.ndarray) -> np.ndarray:
    """Per row of ``(n, K)`` episode distances, the column of the median episode: rank
    ``ceil(K / 2)`` by distance (for even ``K`` the lower of the two middle ones; ties
    keep the earlier episode)."""
    performance = np.asarray(performance)
    if performance.ndim != 2 or performance.shape[1] < 1:
        raise ValueError(f"median_episode needs an (n, K) array, got shape "
                         f"{performance.shape}")
    order = np.argsort(performance, axis=1, kind="stable")
    return order[:, (performance.shape[1] - 1) // 2]


def evaluate_median_episodes(
    actor_template: nn.Module,
    actor_params: TensorDictBase,
    envs: Sequence[control.Environment],
    domain: ModuleType,
    *,
    episodes: int,
) -> tuple[EvaluationResult, EvaluationResult]:
    """Runs each of ``k`` actors for ``episodes`` episodes and keeps its median one.

    The ``k * episodes`` episodes run in lockstep (one :func:`evaluate_actors` call);
    actor ``i``'s are in ``envs[i * episodes:(i + 1) * episodes]``. The median episode is
    the one of rank ``ceil(episodes / 2)`` by distance (:func:`median_episode`), offered
    with its own distance, descriptor and return, so what the map stores is one real
    episode of the policy.

    Args:
        actor_template: As for :func:`evaluate_actors`.
        actor_params: Stacked actor parameters, batch ``[k]``.
        envs: ``k * episodes`` environments of the domain.
        domain: The domain module.
        episodes: Episodes per actor (1: :func:`evaluate_actors` itself).

    Returns:
        ``(median, every)``: the median episode's result per actor (batch ``k``), and the
        result of every episode (batch ``k * episodes``, for its steps and divergences).

    Raises:
        ValueError: If ``episodes < 1`` or ``envs`` is not ``k * episodes`` long.
    """
    return evaluate_median_jobs(actor_template, [MedianJob(actor_params, envs, episodes)],
                                domain)[0]


@dataclass(frozen=True)
class MedianJob:
    """Actors to run for ``episodes`` episodes each, each offered as its median one.

    Attributes:
        actor_params: Stacked actor parameters, batch ``[k]``.
        envs: ``k * episodes`` environments; actor ``i``'s are
            ``envs[i * episodes:(i + 1) * episodes]``.
        episodes: Episodes per actor.
    """

    actor_params: TensorDictBase
    envs: Sequence[control.Environment]
    episodes: int


def result_rows(result: EvaluationResult, rows: np.ndarray | slice) -> EvaluationResult:
    """The episodes ``rows`` (indices or a slice) of ``result``, as a result of their own."""
    return EvaluationResult(
        performance=result.performance[rows], raw_descriptor=result.raw_descriptor[rows],
        episode_return=result.episode_return[rows], steps=result.steps[rows],
        terminated=result.terminated[rows],
        diverged=None if result.diverged is None else result.diverged[rows],
        transitions=None if result.transitions is None
        else [result.transitions[i] for i in np.arange(len(result.performance))[rows]])


def evaluate_median_jobs(actor_template: nn.Module, jobs: Sequence[MedianJob],
                         domain: ModuleType, *, transitions: bool = False
                         ) -> list[tuple[EvaluationResult, EvaluationResult]]:
    """Several :func:`evaluate_median_episodes` in one lockstep run.

    A lockstep run lasts as long as its longest episode, and each of its steps costs one
    batched forward pass whatever the number of simulations, so a small job run apart
    costs nearly a whole pass more (the offspring of several side emitters,
    :class:`~mmprl_rl.qd.OffspringEvaluator`). Each episode depends only on its actor and
    its simulation, so the results are those of the jobs run one by one.

    Args:
        actor_template: As for :func:`evaluate_actors`.
        jobs: The jobs, all with actors of ``actor_template``'s architecture.
        domain: The domain module.
        transitions: Record every episode's transitions (:func:`evaluate_actors`).

    Returns:
        ``(median, every)`` per job, as :func:`evaluate_median_episodes` returns them.

    Raises:
        ValueError: If a job has ``episodes < 1`` or not ``k * episodes`` envs.
    """
    for job in jobs:
        if job.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {job.episodes}")
        k = job.actor_params.batch_size[0]
        if len(job.envs) != k * job.episodes:
            raise ValueError(f"need {job.episodes} envs per actor: {k} actors, "
                             f"{len(job.envs)} envs")
    params = torch.cat([job.actor_params.repeat_interleave(job.episodes, dim=0)
                        for job in jobs])
    every = evaluate_actors(actor_template, params, [env for job in jobs for env in job.envs],
                            domain, transitions=transitions)
    return median_results([(job.actor_params.batch_size[0], job.episodes) for job in jobs],
                          every)


def median_results(shapes: Sequence[tuple[int, int]], every: EvaluationResult
                   ) -> list[tuple[EvaluationResult, EvaluationResult]]:
    """Splits the episodes of a lockstep run of several jobs into ``(median, every)`` per
    job, wherever the episodes ran.

    Args:
        shapes: ``(k, episodes)`` of each job: ``k`` actors of ``episodes`` episodes each.
        every: The jobs' episodes in order, actor ``i`` of a job in its rows
            ``i * episodes`` to ``(i + 1) * episodes - 1``.
    """
    out, start = [], 0
    for k, episodes in shapes:
        n = k * episodes
        own = result_rows(every, slice(start, start + n))
        rows = np.arange(k) * episodes + median_episode(own.performance.reshape(k, episodes))
        out.append((result_rows(own, rows), own))
        start += n
    return out


def concatenate_results(results: Sequence[EvaluationResult]) -> EvaluationResult:
    """The episodes of several results, in order, as one."""
    def cat(field: str) -> np.ndarray:
        return np.concatenate([getattr(r, field) for r in results])

    diverged = (None if any(r.diverged is None for r in results) else cat("diverged"))
    transitions = (None if any(r.transitions is None for r in results)
                   else [t for r in results for t in r.transitions])
    return EvaluationResult(performance=cat("performance"),
                            raw_descriptor=np.concatenate([r.raw_descriptor for r in results]),
                            episode_return=cat("episode_return"), steps=cat("steps"),
                            terminated=cat("terminated"), diverged=diverged,
                            transitions=transitions)
