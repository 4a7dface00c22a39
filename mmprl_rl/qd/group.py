"""Several emitters in one run: asked together, evaluated together, told apart.

A round of a run with side emitters (``RunConfig.side_emitters``, e.g. MMPRL's agents and
iso+line children of the map's elites, PGA-ME's shape) is what pyribs'
``Scheduler(archive, emitters)`` and QDax's ``MultiEmitter`` do:

1. every :class:`~mmprl_rl.qd.OffspringEmitter` proposes its offspring from the map as it
   stood before the round, in the declared order;
2. the emitters that evaluate their own candidates (the DDPG agents, locally or on Ray)
   run in a second thread while this one evaluates every offspring of the round in one
   lockstep run (:class:`OffspringEvaluator`);
3. the candidates enter the map in the declared order (the main emitter first), and each
   emitter is told its own slice of the result.

Everything reads the map as it stood before the round and every emitter has its own
seeded streams (:mod:`mmprl_rl.sim.seeding`), so the map depends on the seed only, not on
the timing or the backend.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDictBase

from domains.common import load_domain
from mmprl_rl.networks import build_actor, run_network
from mmprl_rl.qd.emitter import Candidates, Emitter, Offspring, OffspringEmitter
from mmprl_rl.sim.envs import BatchedDomainEnv, restore_simulation_rngs, simulation_rngs
from mmprl_rl.sim.evaluation import (
    EvaluationResult,
    concatenate_results,
    evaluate_actors,
    median_results,
)
from mmprl_rl.sim.seeding import simulation_seed

if TYPE_CHECKING:
    from mmprl_rl.archive import AddResult, GridArchive
    from mmprl_rl.qd.config import RunConfig

__all__ = ["EmitterGroup", "OffspringEvaluator", "build_side_emitters"]


class OffspringEvaluator:
    """Runs the offspring of several emitters in one lockstep run.

    Each emitter's offspring run in simulations of their own, seeded by the emitter's
    name (:func:`~mmprl_rl.sim.seeding.simulation_seed`), so an emitter's episodes do not
    depend on the others; one lockstep run costs about as much as its longest episode,
    whatever the number of simulations (:func:`~mmprl_rl.sim.evaluation.evaluate_median_jobs`).
    Policy ``i`` of an emitter runs its episodes in that emitter's simulations
    ``i * episodes`` to ``(i + 1) * episodes - 1``; where those simulations live is
    :meth:`run_episodes`' business (here: this process; on the Ray backend's workers:
    :class:`~mmprl_rl.emitters.ray_offspring.RayOffspringEvaluator`).

    Args:
        run: The run (its domain, scenario, task and networks).
        simulations: Per emitter name, the most simulations one round of it needs.
    """

    def __init__(self, run: RunConfig, simulations: Mapping[str, int]) -> None:
        self.actor_template = build_actor(run_network(run))
        self.simulations = {name: int(n) for name, n in simulations.items() if n > 0}
        self.domain = load_domain(run.domain)
        self.envs = self._make_simulations(run)

    def _make_simulations(self, run: RunConfig) -> dict[str, list[Any]]:
        """Every emitter's simulations, in this process."""
        return {name: BatchedDomainEnv(run.domain, n, scenario=run.scenario,
                                       seed=simulation_seed(run.seed, name),
                                       **run.task_kwargs).envs
                for name, n in self.simulations.items()}

    def evaluate(self, offspring: Mapping[str, Offspring], *, transitions: bool = False
                 ) -> tuple[dict[str, Candidates], list[TensorDictBase]]:
        """Every emitter's offspring as candidates (agent id -1), each policy offered as its
        median episode, and, with ``transitions``, every episode's transitions.

        Raises:
            ValueError: If an emitter proposes more policies than its simulations hold.
        """
        parts = []
        for name, batch in offspring.items():
            needed = len(batch) * batch.episodes
            if needed > self.simulations.get(name, 0):
                raise ValueError(f"emitter {name!r} proposed {len(batch)} policies of "
                                 f"{batch.episodes} episodes, but declared "
                                 f"{self.simulations.get(name, 0)} simulations (its "
                                 f"`simulations`)")
            parts.append((name, batch.snapshots["actor"].repeat_interleave(batch.episodes,
                                                                            dim=0)))
        every = self.run_episodes(parts, transitions=transitions) if parts else []
        results = median_results([(len(b), b.episodes) for b in offspring.values()],
                                 concatenate_results(every)) if parts else []
        out, episodes = {}, []
        for (name, batch), (median, own) in zip(offspring.items(), results, strict=True):
            n = len(batch)
            out[name] = Candidates(
                snapshots=batch.snapshots, performance=median.performance,
                raw_descriptor=median.raw_descriptor, episode_return=median.episode_return,
                env_steps=int(own.steps.sum()), agent_id=np.full(n, -1, dtype=np.int64),
                iteration=np.broadcast_to(np.asarray(batch.iteration, np.int64), (n,)).copy(),
                from_map=n if batch.from_map is None else int(batch.from_map),
                train_stats={"physics_errors": float(own.physics_errors)})
            episodes += own.transitions or []
        return out, episodes

    def run_episodes(self, parts: Sequence[tuple[str, TensorDictBase]], *,
                     transitions: bool) -> list[EvaluationResult]:
        """One episode per row of each ``(name, actor params)`` part, row ``j`` in that
        emitter's simulation ``j``: here, all parts in one lockstep run."""
        return [evaluate_parts(self.actor_template, self.domain, self.envs, parts,
                               transitions=transitions)]

    def state_dict(self) -> dict[str, Any]:
        """Every simulation's RNG, per emitter."""
        return {name: simulation_rngs(envs) for name, envs in self.envs.items()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: If the checkpoint's emitters ran in other simulations.
        """
        self._check_emitters(state)
        for name, envs in self.envs.items():
            restore_simulation_rngs(envs, state[name], what=f"evaluates {name!r}'s offspring",
                                    settings=f"side_emitters.{name}")

    def _check_emitters(self, state: Mapping[str, Any]) -> None:
        if set(state) != set(self.simulations):
            raise ValueError(f"checkpoint evaluates offspring of {sorted(state)}, this run "
                             f"of {sorted(self.simulations)}")

    def close(self) -> None:
        """Releases what the evaluator holds (nothing here)."""


def evaluate_parts(actor_template: Any, domain: Any, envs: Mapping[str, Sequence[Any]],
                   parts: Sequence[tuple[str, TensorDictBase]], *, transitions: bool
                   ) -> EvaluationResult:
    """One lockstep run of every ``(name, actor params)`` part, row ``j`` of a part in
    ``envs[name][j]`` (the one-process evaluator's and each Ray offspring worker's)."""
    params = torch.cat([rows for _, rows in parts])
    sims = [env for name, rows in parts for env in envs[name][:len(rows)]]
    return evaluate_actors(actor_template, params, sims, domain, transitions=transitions)


class EmitterGroup(Emitter):
    """Emitters that run together every round (module docstring).

    Args:
        run: The run.
        emitters: By name, in the order their candidates enter the map (the main
            emitter first); the first gives the map's network architecture.
        owned: The names of the emitters the group closes (default: all).
    """

    def __init__(self, run: RunConfig, emitters: Mapping[str, Emitter], *,
                 owned: Collection[str] | None = None) -> None:
        if not emitters:
            raise ValueError("EmitterGroup needs at least one emitter")
        self.emitters = dict(emitters)
        first = next(iter(self.emitters.values()))
        self.network_config = first.network_config
        self.name = first.name
        self._owned = set(self.emitters if owned is None else owned)
        proposers = {n: e for n, e in self.emitters.items() if isinstance(e, OffspringEmitter)}
        self._proposers = proposers
        self._own = [n for n in self.emitters if n not in proposers]
        self.evaluator = (make_offspring_evaluator(run, first, {n: e.simulations
                                                                 for n, e in proposers.items()})
                          if proposers else None)
        self._observers = [e for e in self.emitters.values() if e.observes_episodes]
        self._pool = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="emitters")
                      if proposers and self._own else None)
        self._parts: list[tuple[str, Candidates]] = []

    def ask(self, archive: GridArchive, *, max_candidates: int) -> Candidates:
        """The round's candidates of every emitter, in the declared order (module docstring).

        Raises:
            ValueError: If no emitter made a candidate (an empty map and only emitters
                that vary its elites).
        """
        proposed = {n: e.propose(archive) for n, e in self._proposers.items()}
        live = {n: o for n, o in proposed.items() if o is not None and len(o)}

        def own() -> dict[str, Candidates]:
            return {n: self.emitters[n].ask(archive, max_candidates=max_candidates)
                    for n in self._own}

        evaluated: dict[str, Candidates] = {}
        episodes: list[TensorDictBase] = []
        if live and self._pool is not None:
            running = self._pool.submit(own)
            try:
                evaluated, episodes = self._evaluate(live)
            finally:
                done = running.result()  # the agents finish before an error goes up
        else:
            done = own()
            if live:
                evaluated, episodes = self._evaluate(live)
        self._parts = [(n, done[n] if n in done else evaluated[n])
                       for n in self.emitters if n in done or n in evaluated]
        if not self._parts:
            raise ValueError("no emitter made a candidate: the map is empty and every "
                             "emitter of the run varies its elites; add one that fills an "
                             "empty map (e.g. the DDPG agents) or start from a map")
        for observer in self._observers:
            observer.observe_episodes(episodes)
        return Candidates.concatenate([part for _, part in self._parts])

    def _evaluate(self, live: dict[str, Offspring]
                  ) -> tuple[dict[str, Candidates], list[TensorDictBase]]:
        assert self.evaluator is not None  # there are proposers
        return self.evaluator.evaluate(live, transitions=bool(self._observers))

    def tell(self, candidates: Candidates, result: AddResult) -> None:
        """Tells each emitter its own slice of ``result``."""
        start = 0
        for name, part in self._parts:
            k = len(part)
            piece = replace(result, **{f: getattr(result, f)[start:start + k]
                                       for f in ("status", "value", "cell", "kept")})
            self.emitters[name].tell(part, piece)
            start += k

    def state_dict(self) -> dict[str, Any]:
        """Each emitter's state and the offspring simulations' RNGs."""
        return {"emitters": {n: e.state_dict() for n, e in self.emitters.items()},
                "simulations": self.evaluator.state_dict() if self.evaluator else {}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: If the checkpoint has other emitters than this run.
        """
        saved = state.get("emitters")
        if not isinstance(saved, Mapping) or list(saved) != list(self.emitters):
            names = list(saved) if isinstance(saved, Mapping) else "one emitter"
            raise ValueError(f"checkpoint has emitters {names}, this run "
                             f"{list(self.emitters)} (its emitter and side_emitters)")
        for name, emitter in self.emitters.items():
            emitter.load_state_dict(saved[name])
        if self.evaluator is not None:
            self.evaluator.load_state_dict(state["simulations"])

    def save_outputs(self, out_dir: Path) -> None:
        """Each emitter's outputs."""
        for emitter in self.emitters.values():
            emitter.save_outputs(out_dir)

    def summary(self) -> dict[str, Any]:
        """The emitters' summaries, merged in order."""
        out: dict[str, Any] = {}
        for emitter in self.emitters.values():
            out.update(emitter.summary())
        return out

    def close(self) -> None:
        """Closes the emitters the group owns (and its thread and evaluator)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        if self.evaluator is not None:
            self.evaluator.close()
        for name, emitter in self.emitters.items():
            if name in self._owned:
                emitter.close()


def make_offspring_evaluator(run: RunConfig, main: Emitter, simulations: Mapping[str, int]
                             ) -> OffspringEvaluator:
    """The evaluator of the round's offspring: the main emitter's own where it offers one
    (``main.offspring_evaluator(run, simulations)``: the Ray backend's, on its workers),
    else one in this process."""
    offer = getattr(main, "offspring_evaluator", None)
    evaluator = offer(run, simulations) if callable(offer) else None
    return evaluator if evaluator is not None else OffspringEvaluator(run, simulations)


def build_side_emitters(run: RunConfig) -> dict[str, Emitter]:
    """``run.side_emitters`` built, by name (each seeded by its name)."""
    return {name: config.build(replace(run, emitter=config, side_emitters={}), stream=name)
            for name, config in run.side_emitters.items()}
