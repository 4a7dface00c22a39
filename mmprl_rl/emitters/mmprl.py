"""MMPRL's emitter: several DDPG agents as the mutation operator of MAP-Elites (Sec. III-C).

Algorithm 1 with ``num_agents`` agents sharing one map, synchronously. Each round every
agent runs one iteration: it continues from its own mu', Q' or, when the switching rule
says so, from a uniformly random elite of the map (actor AND critic); it does its DDPG
step; its new actor is evaluated for one episode. The candidates enter the map in agent
order (:class:`~mmprl_rl.qd.QDLoop`), so the same seed gives the same map.

The emitter owns the switching rule and the elite draw (its own generator); the agents
run on a backend (:mod:`mmprl_rl.emitters.backend`): in this process, or in groups on a
Ray cluster, with the same result. With ``iso_line.offspring > 0`` a round also adds
iso+line children of the map's elites (:mod:`mmprl_rl.emitters.iso_line`, PGA-ME's genetic
half), evaluated in this process while the agents run; they enter the map after the
agents' candidates. With ``policy_gradient.offspring > 0`` it also adds policy-gradient
children of elites made from one critic shared by the run and trained on every episode
this process evaluates (:mod:`mmprl_rl.emitters.policy_gradient`, PGA-ME's other half);
they enter after the iso+line children. With ``remeasure.top > 0`` this process also
re-runs the map's top elites that entered on one lucky episode
(:mod:`mmprl_rl.emitters.remeasure`), and the loop stores their fresh medians before the
round's candidates enter; with ``remeasure.challengers > 0`` a one-episode candidate
that would evict a measured elite is held and measured the next round before it may
(:mod:`mmprl_rl.emitters.challengers`).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDictBase

from mmprl_rl.agents import DDPG_PRESETS, DDPGConfig
from mmprl_rl.emitters.backend import AgentBackend
from mmprl_rl.emitters.challengers import Challengers
from mmprl_rl.emitters.iso_line import IsoLineConfig, IsoLineOffspring
from mmprl_rl.emitters.policy_gradient import PolicyGradientConfig, PolicyGradientOffspring
from mmprl_rl.emitters.remeasure import RemeasureConfig, TopRemeasurement
from mmprl_rl.evaluation import MedianJob, evaluate_median_jobs
from mmprl_rl.networks import run_network
from mmprl_rl.qd.config import EmitterConfig, RunConfig
from mmprl_rl.qd.emitter import COUNT_STATS, Candidates, Emitter

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive

__all__ = ["DDPGAgentsConfig", "MMPRLConfig", "MMPRLEmitter", "make_backend",
           "starts_from_map"]

BackendFactory = Callable[[RunConfig], AgentBackend]


def starts_from_map(iteration: int, i_init: int, freq: int) -> bool:
    """Algorithm 1's switching rule for one agent.

    An agent continues from its own mu', Q' when ``iteration < I_init`` or
    ``iteration mod FREQ != 0``; otherwise it starts from a random elite of the map.
    """
    return iteration >= i_init and iteration % freq == 0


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
            (:func:`~mmprl_rl.evaluation.evaluate_median_episodes`). Paper: 1, the
            single ``simu(mu')`` of Algorithm 1.
    """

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


def make_backend(run: RunConfig, *, backend: AgentBackend | BackendFactory | None = None
                 ) -> AgentBackend:
    """The agents' backend: ``backend`` itself, ``backend(run)``, or a local one."""
    if backend is None:
        from mmprl_rl.emitters.local_agents import LocalBackend

        return LocalBackend(run)
    if isinstance(backend, AgentBackend):
        return backend
    return backend(run)


@dataclass(frozen=True)
class MMPRLConfig(DDPGAgentsConfig):
    """MMPRL's emitter (Algorithm 1; the paper's values are the defaults).

    Attributes:
        i_init: Per-agent I_init: before this iteration an agent never starts from the
            map (paper: 4 x 10,000 and 4 x 20,000). Length ``num_agents``.
        freq: FREQ of Algorithm 1: after I_init, an agent starts from a random elite on
            iterations with ``iteration % freq == 0``. The paper does not state its
            value (docs/design.md).
        iso_line: Iso+line children of the map's elites added to every round (default
            none: the paper's Algorithm 1; :mod:`mmprl_rl.emitters.iso_line`). Each child
            is one more map update a round, so a budget of ``R`` rounds is
            ``R * (num_agents + iso_line.offspring)`` map updates.
        policy_gradient: Policy-gradient children of the map's elites from a critic
            shared by the run (default none: the paper's Algorithm 1;
            :mod:`mmprl_rl.emitters.policy_gradient`); each child, and the greedy actor,
            is one more map update a round once the shared buffer is warm.
        remeasure: Which of the map's top elites are re-run each round, their fresh
            median replacing the lucky episode they entered with (default none: the
            paper's Algorithm 1; :mod:`mmprl_rl.emitters.remeasure`), and how many
            challengers of measured elites are measured a round
            (:mod:`mmprl_rl.emitters.challengers`). A re-measure is not a map update; a
            challenger is one when it is offered, after its measure.
    """

    kind: ClassVar[str] = "mmprl"
    i_init: tuple[int, ...] = (10_000,) * 4 + (20_000,) * 4
    freq: int = 5
    iso_line: IsoLineConfig = field(default_factory=IsoLineConfig)
    policy_gradient: PolicyGradientConfig = field(default_factory=PolicyGradientConfig)
    remeasure: RemeasureConfig = field(default_factory=RemeasureConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.i_init) != self.num_agents:
            raise ValueError(f"i_init needs one value per agent ({self.num_agents}), got "
                             f"{len(self.i_init)}: {self.i_init}")
        if self.freq < 1:
            raise ValueError(f"freq must be >= 1, got {self.freq}")

    def build(self, run: RunConfig, *, backend: AgentBackend | BackendFactory | None = None,
              **options: Any) -> MMPRLEmitter:
        """The emitter; ``backend``: where the agents run (default: this process)."""
        if options:
            raise TypeError(f"MMPRLConfig.build: unknown options {sorted(options)}")
        return MMPRLEmitter(run, backend=backend)


class MMPRLEmitter(Emitter):
    """MMPRL's DDPG agents as an emitter (module docstring).

    Args:
        run: The run's configuration (``run.emitter`` an :class:`MMPRLConfig`).
        backend: Where the agents run: an :class:`AgentBackend`, a function building one
            from ``run``, or None for :class:`~mmprl_rl.emitters.local_agents.LocalBackend`.
            The emitter closes it.
    """

    name = "MMPRL"

    def __init__(self, run: RunConfig, *, backend: AgentBackend | BackendFactory | None = None
                 ) -> None:
        if not isinstance(run.emitter, MMPRLConfig):
            raise TypeError(f"MMPRLEmitter needs an MMPRLConfig, got "
                            f"{type(run.emitter).__name__}")
        self.run = run
        self.config: MMPRLConfig = run.emitter
        self.network_config = run_network(run)
        self.backend = make_backend(run, backend=backend)
        self.generator = torch.Generator().manual_seed(int(run.seed) + 7919)
        self.iteration = 0
        self.offspring: IsoLineOffspring | None = None
        self.policy_gradient: PolicyGradientOffspring | None = None
        self.remeasure: TopRemeasurement | None = None
        self.challengers: Challengers | None = None
        self._pool: ThreadPoolExecutor | None = None
        if self.config.iso_line.offspring > 0:
            self.offspring = IsoLineOffspring(run, self.config.iso_line)
        if self.config.policy_gradient.offspring > 0:
            self.policy_gradient = PolicyGradientOffspring(
                run, self.config.policy_gradient, save_replay=self.config.save_replay)
        if self.config.remeasure.top > 0:
            self.remeasure = TopRemeasurement(run, self.config.remeasure)
        if self.config.remeasure.challengers > 0:
            self.challengers = Challengers(run, self.config.remeasure)
        if (self.offspring is not None or self.policy_gradient is not None
                or self.remeasure is not None):
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mmprl-agents")

    def select_starts(self, archive: GridArchive, iteration: int) -> dict[int, TensorDictBase]:
        """The agents that start from the map this iteration, each with its elite."""
        if len(archive) == 0:
            return {}
        cfg = self.config
        agents = [a for a in range(cfg.num_agents)
                  if starts_from_map(iteration, cfg.i_init[a], cfg.freq)]
        if not agents:
            return {}
        sampled = archive.sample(len(agents), generator=self.generator)
        return {a: sampled.snapshots[j] for j, a in enumerate(agents)}

    def ask(self, archive: GridArchive, *, max_candidates: int = 0) -> Candidates:
        """One iteration of every agent (Algorithm 1 counts iterations from 1), then the
        round's iso+line and policy-gradient children, if any, and the re-measured top
        elites, if any.

        The agents run in a second thread while this one evaluates the children and
        re-measures (a Ray backend's workers and this process then share the cores); all
        read the map as it stood before the round, so the candidates do not depend on
        the timing.
        """
        iteration = self.iteration + 1
        starts = self.select_starts(archive, iteration)
        children = self.offspring.propose(archive) if self.offspring is not None else None
        if self._pool is None:
            candidates = self.backend.run_iteration(starts)
        else:
            agents = self._pool.submit(self.backend.run_iteration, starts)
            parts, measured, challenged = self._driver_work(archive, children, iteration)
            candidates = Candidates.concatenate([agents.result(), *parts])
            stats: dict[str, float] = {}
            if measured is not None:
                candidates.remeasured, remeasure_stats, steps = measured
                stats.update(remeasure_stats)
                candidates.env_steps += steps
            if self.challengers is not None:
                # Held out first, so the measured challengers are offered last.
                candidates, hold_stats = self.challengers.hold(candidates, archive)
                offered, offer_stats = challenged
                stats.update(hold_stats | offer_stats)
                if offered is not None:  # concatenate keeps the round's re-measures
                    candidates = Candidates.concatenate([candidates, offered])
            for key, value in stats.items():
                earlier = candidates.train_stats.get(key, 0.0) if key in COUNT_STATS else 0.0
                candidates.train_stats[key] = earlier + value
        self.iteration = iteration
        candidates.iteration = np.full(len(candidates), iteration, dtype=np.int64)
        return candidates

    def _driver_work(self, archive: GridArchive, children: TensorDictBase | None,
                     iteration: int) -> tuple[list[Candidates], Any, Any]:
        """The children's candidates, the re-measures and the measured challengers,
        evaluated in this process; their episodes run in one lockstep run
        (:func:`~mmprl_rl.evaluation.evaluate_median_jobs`), except the iso+line
        children's when they are confirmed in two steps. With policy-gradient children
        that run's episodes are recorded and the shared critic learns from them.

        Returns:
            ``(parts, measured, challenged)``: the children's candidates (iso+line, then
            policy-gradient; at most one part each), :meth:`TopRemeasurement.result`'s
            triple (None without re-measures) and :meth:`Challengers.offer`'s pair (None
            without challengers).
        """
        offspring, remeasure, challengers = self.offspring, self.remeasure, self.challengers
        gradient = self.policy_gradient
        pg_children = gradient.propose(archive) if gradient is not None else None
        parts: list[Candidates] = []
        if children is not None and offspring is not None and self.config.iso_line.confirm:
            parts.append(offspring.evaluate(children, iteration=iteration, archive=archive))
            children = None
        jobs: list[MedianJob] = []
        if children is not None and offspring is not None:
            jobs.append(offspring.job(children))
        if pg_children is not None and gradient is not None:
            jobs.append(gradient.job(pg_children))
        cells, measure_job = (remeasure.job(archive) if remeasure is not None
                              else (None, None))
        challenge_job = challengers.job() if challengers is not None else None
        jobs += [job for job in (measure_job, challenge_job) if job is not None]
        runner = next(r for r in (offspring, gradient, remeasure) if r is not None)
        evaluated = (evaluate_median_jobs(runner.actor_template, jobs, runner.domain,
                                          transitions=gradient is not None)
                     if jobs else [])
        if gradient is not None:
            gradient.learn([episode for _, every in evaluated
                            for episode in every.transitions])
        results = iter(evaluated)
        if children is not None and offspring is not None:
            parts.append(offspring.offer(children, *next(results), iteration=iteration))
        if pg_children is not None and gradient is not None:
            parts.append(gradient.offer(pg_children, *next(results), iteration=iteration))
        measured = None
        if remeasure is not None:
            measured = remeasure.result(archive, cells,
                                        next(results) if measure_job is not None else None)
        challenged = None
        if challengers is not None:
            challenged = challengers.offer(next(results) if challenge_job is not None
                                           else None)
        return parts, measured, challenged

    def state_dict(self) -> dict[str, Any]:
        """The agents (with their replay buffers if ``save_replay``) and the generator."""
        state = {"iteration": self.iteration, "generator": self.generator.get_state(),
                 "backend": self.backend.state_dict(include_replay=self.config.save_replay)}
        if self.offspring is not None:
            state["iso_line"] = self.offspring.state_dict()
        if self.policy_gradient is not None:
            state["policy_gradient"] = self.policy_gradient.state_dict()
        if self.remeasure is not None:
            state["remeasure"] = self.remeasure.state_dict()
        if self.challengers is not None:
            state["challengers"] = self.challengers.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: If the state has iso+line children or re-measures and this
                emitter has none, or the other way round.
        """
        if ("iso_line" in state) != (self.offspring is not None):
            raise ValueError(f"checkpoint {'has' if 'iso_line' in state else 'lacks'} "
                             f"iso+line offspring, this run's iso_line.offspring is "
                             f"{self.config.iso_line.offspring}")
        if ("policy_gradient" in state) != (self.policy_gradient is not None):
            raise ValueError(f"checkpoint {'has' if 'policy_gradient' in state else 'lacks'} "
                             f"policy-gradient offspring, this run's "
                             f"policy_gradient.offspring is "
                             f"{self.config.policy_gradient.offspring}")
        if ("remeasure" in state) != (self.remeasure is not None):
            verb = "re-measures" if "remeasure" in state else "does not re-measure"
            raise ValueError(f"checkpoint {verb} its top elites, this run's remeasure.top is "
                             f"{self.config.remeasure.top}")
        if ("challengers" in state) != (self.challengers is not None):
            verb = "holds" if "challengers" in state else "does not hold"
            raise ValueError(f"checkpoint {verb} challengers, this run's "
                             f"remeasure.challengers is {self.config.remeasure.challengers}")
        self.iteration = int(state["iteration"])
        self.generator.set_state(state["generator"])
        self.backend.load_state_dict(state["backend"])
        if self.offspring is not None:
            self.offspring.load_state_dict(state["iso_line"])
        if self.policy_gradient is not None:
            self.policy_gradient.load_state_dict(state["policy_gradient"])
        if self.remeasure is not None:
            self.remeasure.load_state_dict(state["remeasure"])
        if self.challengers is not None:
            self.challengers.load_state_dict(state["challengers"])

    def close(self) -> None:
        """Closes the backend (and the agents' thread)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        self.backend.close()
