"""Side emitters' offspring evaluated on Ray workers, beside the agents' groups.

With the Ray backend the agents run on the cluster, and the offspring of side emitters
(the demo's iso+line children) would otherwise all run in the loop's process, on one
machine. :class:`RayOffspringEvaluator` splits each emitter's simulations into contiguous
blocks, one per worker (as :func:`~mmprl_rl.emitters.ray_backend.agent_groups` splits
agents): worker ``w`` holds simulations ``lo..hi-1`` of each emitter, seeded as child
``lo + i`` of the emitter's ``SeedSequence`` as in the one-process run, and runs the
episodes of the rows that fall in its block. Each episode depends only on its policy and
its simulation, so the results, and the map, are those of the loop's own evaluator on any
number of workers (tested), and a checkpoint's simulation RNGs have the same layout
either way (a run resumes across backends).

The workers reserve no CPU of their own (``num_cpus=0``): they share the cluster's CPUs
with the agents' groups, as the loop's process did on one machine. A worker's whole
state is its simulations' RNGs, which every call returns; a worker that dies (or its
node) is replaced by one loaded with the RNGs it last returned, and the call is made
again, so the round's episodes, and the map, are those of a run without the loss. After
``max_restarts`` replacements the run stops with one line; ``--resume`` continues it from
its last checkpoint.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from mmprl_rl.emitters.ray_backend import gather_replacing
from mmprl_rl.qd.config import RunConfig
from mmprl_rl.qd.group import OffspringEvaluator, evaluate_parts
from mmprl_rl.sim.batch import SIM_THREADS_ENV
from mmprl_rl.sim.evaluation import EvaluationResult, concatenate_results, result_rows

__all__ = ["RayOffspringEvaluator", "simulation_blocks"]


def simulation_blocks(n: int, workers: int) -> list[tuple[int, int]]:
    """Splits simulations ``0..n-1`` into ``workers`` contiguous ``(lo, hi)`` blocks, the
    first ``n % workers`` one longer (empty blocks when ``n < workers``)."""
    bounds = np.cumsum([0] + [len(p) for p in np.array_split(np.arange(n), workers)])
    return [(int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]


class _OffspringWorker:
    """What runs inside one Ray actor: the worker's blocks of every emitter's simulations."""

    def __init__(self, config: dict[str, Any], blocks: dict[str, tuple[int, int]],
                 plugins: Sequence[str]) -> None:
        torch.set_num_threads(1)
        os.environ.setdefault(SIM_THREADS_ENV, "1")
        from mmprl_rl.plugins import import_plugin

        for plugin in plugins:
            import_plugin(plugin)
        from domains.common import load_domain
        from mmprl_rl.networks import build_actor, run_network
        from mmprl_rl.sim.envs import BatchedDomainEnv
        from mmprl_rl.sim.seeding import simulation_seed

        run = RunConfig.from_dict(config)
        self.domain = load_domain(run.domain)
        self.actor_template = build_actor(run_network(run))
        self.blocks = blocks
        self.envs = {name: BatchedDomainEnv(run.domain, hi - lo, scenario=run.scenario,
                                            seed=simulation_seed(run.seed, name),
                                            seed_index=lo, **run.task_kwargs).envs
                     for name, (lo, hi) in blocks.items() if hi > lo}

    def run_episodes(self, parts: list[tuple[str, TensorDictBase]], transitions: bool
                     ) -> tuple[EvaluationResult | None, dict[str, list[Any]]]:
        """The rows' episodes, and the simulations' RNGs after them (for a replacement)."""
        parts = [(name, rows) for name, rows in parts if len(rows)]
        result = (evaluate_parts(self.actor_template, self.domain, self.envs, parts,
                                 transitions=transitions) if parts else None)
        return result, self.rngs()

    def pid(self) -> int:
        return os.getpid()

    def rngs(self) -> dict[str, list[Any]]:
        from mmprl_rl.sim.envs import simulation_rngs

        return {name: simulation_rngs(envs) for name, envs in self.envs.items()}

    def load_rngs(self, state: dict[str, list[Any]]) -> None:
        for name, envs in self.envs.items():
            for env, rng in zip(envs, state[name], strict=True):
                env.task.random.set_state(rng)


class RayOffspringEvaluator(OffspringEvaluator):
    """The :class:`~mmprl_rl.qd.group.OffspringEvaluator` of a run on Ray (module
    docstring): the same candidates, episodes on ``num_workers`` Ray actors.

    Args:
        run: The run.
        simulations: Per emitter name, the most simulations one round of it needs.
        ray: The ``ray`` module, initialised.
        num_workers: How many actors share the simulations.
        plugins: Modules or ``.py`` files every worker imports first.
        max_restarts: How many dead workers the run replaces before it gives up.
    """

    def __init__(self, run: RunConfig, simulations: Mapping[str, int], *, ray: Any,
                 num_workers: int, plugins: Sequence[str] = (), max_restarts: int = 3
                 ) -> None:
        self._ray, self._num_workers, self._plugins = ray, int(num_workers), list(plugins)
        self.restarts, self.max_restarts = 0, int(max_restarts)
        super().__init__(run, simulations)

    def _make_simulations(self, run: RunConfig) -> dict[str, list[Any]]:
        """The workers, each with its block of every emitter's simulations; none here."""
        self.blocks = {name: simulation_blocks(n, self._num_workers)
                       for name, n in self.simulations.items()}
        self._actor = self._ray.remote(num_cpus=0, max_restarts=0,
                                       max_task_retries=0)(_OffspringWorker)
        self._config = run.to_dict()
        self.workers = [self._spawn(w) for w in range(self._num_workers)]
        self._rngs = self._ray.get([worker.rngs.remote() for worker in self.workers])
        return {}

    def _spawn(self, w: int) -> Any:
        return self._actor.remote(self._config,
                                  {name: blocks[w] for name, blocks in self.blocks.items()},
                                  self._plugins)

    def _replace(self, w: int, error: BaseException) -> None:
        """A new worker ``w`` with the RNGs the dead one last returned."""
        if self.restarts >= self.max_restarts:
            raise RuntimeError(f"offspring worker {w} died and the run has already replaced "
                               f"{self.restarts} of them (max_restarts={self.max_restarts}); "
                               f"resume the run from its last checkpoint (--resume)"
                               ) from error
        self.restarts += 1
        warnings.warn(f"Ray offspring worker {w} died ({type(error).__name__}); replacing "
                      f"it with its simulations' state of the round before", RuntimeWarning,
                      stacklevel=4)
        try:
            self._ray.kill(self.workers[w])
        except Exception:  # noqa: BLE001 - it is already gone
            pass
        self.workers[w] = self._spawn(w)
        self.workers[w].load_rngs.remote(self._rngs[w])  # runs before the next call

    def _call_all(self, submit: Callable[[int], Any]) -> list[Any]:
        """``submit(w)`` on every worker in parallel; a dead worker is replaced and its
        call made again."""
        return gather_replacing(self._ray, submit, len(self.workers), self._replace)[0]

    def worker_pids(self) -> list[int]:
        """Process id of each worker, in block order."""
        return self._call_all(lambda w: self.workers[w].pid.remote())

    def run_episodes(self, parts: Sequence[tuple[str, TensorDictBase]], *,
                     transitions: bool) -> list[EvaluationResult]:
        """Each part's rows on the workers holding their simulations, in row order."""
        per_worker = []
        for w in range(len(self.workers)):
            mine = []
            for name, rows in parts:
                lo, hi = self.blocks[name][w]
                mine.append((name, rows[lo:min(hi, len(rows))] if lo < len(rows)
                             else rows[:0]))
            per_worker.append(mine)
        replies = self._call_all(
            lambda w: self.workers[w].run_episodes.remote(per_worker[w], transitions))
        results = [result for result, _ in replies]
        self._rngs = [rngs for _, rngs in replies]
        # worker w's result holds its rows of every part, part after part: put each part's
        # rows back together in simulation order
        out = []
        for p, (_, rows) in enumerate(parts):
            pieces = []
            for w, result in enumerate(results):
                if result is None:
                    continue
                start = sum(len(per_worker[w][q][1]) for q in range(p))
                n = len(per_worker[w][p][1])
                if n:
                    pieces.append(result_rows(result, slice(start, start + n)))
            out.append(concatenate_results(pieces))
            assert len(out[-1].performance) == len(rows)
        return out

    def state_dict(self) -> dict[str, Any]:
        """Every simulation's RNG per emitter, in simulation order (as in one process)."""
        return {name: [rng for state in self._rngs for rng in state.get(name, [])]
                for name in self.simulations}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores :meth:`state_dict` (or a one-process evaluator's).

        Raises:
            ValueError: If the checkpoint's emitters ran in other simulations.
        """
        self._check_emitters(state)
        for name, n in self.simulations.items():
            if len(state[name]) != n:
                raise ValueError(f"checkpoint evaluates {name!r}'s offspring in "
                                 f"{len(state[name])} simulations, this run in {n} "
                                 f"(side_emitters.{name})")
        self._rngs = [{name: list(state[name][lo:hi]) for name, blocks in self.blocks.items()
                       for lo, hi in [blocks[w]] if hi > lo}
                      for w in range(len(self.workers))]
        self._call_all(lambda w: self.workers[w].load_rngs.remote(self._rngs[w]))

    def close(self) -> None:
        """Stops the workers."""
        for worker in self.workers:
            try:
                self._ray.kill(worker)
            except Exception:  # noqa: BLE001 - already gone with its Ray
                pass
        self.workers = []

