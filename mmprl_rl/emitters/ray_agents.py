"""The Ray backend: groups of an emitter's DDPG agents as Ray actors on a cluster.

The paper ran its 8 agents on one workstation; this backend spreads them over the CPUs
of one machine or of many (docs/map_creation.md, "Beyond one machine"). It is a way to
execute the MMPRL emitter's agents, not a second loop: the loop holds the map,
checkpoints and logs, the emitter its selection RNG and the switching rule, and the
emitter calls :meth:`RayBackend.run_iteration` once a round, as with the local backend.

* The run's agents are split into contiguous groups, one
  :class:`~mmprl_rl.emitters.local_agents.LocalBackend` per group, each inside a Ray actor
  (a worker process with its own simulations and batched DDPG learner). Agent ``i`` is
  seeded as in the one-process run, so for the same seed and budget the map is the same
  as the local backend's (tested).
* A round is synchronous: the emitter sends each worker the elites its agents start from,
  every worker runs its iteration in parallel, and the round ends when all have answered
  (the barrier). The candidates are joined in agent order and inserted into the map in
  one batched, deterministically ordered add, as with the local backend.
* Checkpoints and resume go through :meth:`state_dict` / :meth:`load_state_dict` like the
  local backend's. The state of every group at the last checkpoint is also kept in Ray's
  object store: when a worker process dies, its group is restarted from that state (or
  from its initial state before the first checkpoint), re-runs the round and the run
  goes on. The map, held by the loop, loses nothing; the restarted agents lose what
  they learnt since the checkpoint, so such a run is no longer bit-identical to an
  uninterrupted one.

Why Ray and not torch.distributed or TorchRL's distributed collectors: an MMPRL "agent"
is a whole learner (collection, updates and evaluation, about a second of work per
round) that exchanges only a few network snapshots a round, not a stream of
transitions or gradients; Ray's actors, object store, placement on a cluster and
detection of dead processes fit that directly (docs/design.md).

Install with ``pip install .[ray]``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from mmprl_rl.qd.config import RunConfig
from mmprl_rl.qd.emitter import Candidates

__all__ = ["RayBackend", "agent_groups"]


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("the Ray backend needs Ray: pip install 'mmprl-rl[ray]' "
                          "(or pip install 'ray>=2.40')") from err
    return ray


def agent_groups(num_agents: int, num_workers: int) -> list[list[int]]:
    """Splits agents ``0..num_agents-1`` into ``num_workers`` contiguous groups.

    The first ``num_agents % num_workers`` groups get one agent more than the others.

    Raises:
        ValueError: If ``num_workers`` is not in ``[1, num_agents]``.
    """
    if not 1 <= int(num_workers) <= int(num_agents):
        raise ValueError(f"num_workers must be between 1 and the number of agents "
                         f"({num_agents}), got {num_workers}")
    return [[int(a) for a in part]
            for part in np.array_split(np.arange(num_agents), int(num_workers))]


class _AgentGroup:
    """What runs inside one Ray actor: a :class:`LocalBackend` over a group of agents."""

    def __init__(self, config: dict[str, Any], agents: list[int], torch_threads: int,
                 plugins: Sequence[str]) -> None:
        torch.set_num_threads(int(torch_threads))
        from mmprl_rl.plugins import import_plugin

        for plugin in plugins:
            import_plugin(plugin)
        from mmprl_rl.emitters.local_agents import LocalBackend

        self.backend = LocalBackend(RunConfig.from_dict(config), agents=agents)

    def run_iteration(self, starts: dict[int, TensorDictBase]) -> Candidates:
        return self.backend.run_iteration(starts)

    def state_dict(self, include_replay: bool) -> dict[str, Any]:
        return self.backend.state_dict(include_replay=include_replay)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.backend.load_state_dict(state)

    def pid(self) -> int:
        return os.getpid()

    def close(self) -> None:
        self.backend.close()


class RayBackend:
    """Runs an emitter's DDPG agents as groups in Ray actors (module docstring).

    Args:
        config: The run's configuration (``config.emitter`` a DDPG agents' config).
        address: Ray cluster to join: ``"auto"`` (the cluster this machine belongs to),
            ``"HOST:PORT"``, or ``None`` to use the Ray already initialised in this
            process or else start Ray in-process on the local CPUs.
        num_workers: Number of Ray actors (groups of agents); default: as many as the
            cluster's CPUs allow (``cpus_per_worker`` each), at most one per agent.
        cpus_per_worker: CPUs Ray reserves for each worker.
        torch_threads: Torch intra-op threads in each worker.
        plugins: Modules or ``.py`` files every worker imports first (user domains and
            scenarios registered with :func:`~mmprl_rl.envs.register_domain`).
        max_restarts: How many dead workers the run replaces before it gives up.
        ray_init_kwargs: Extra arguments of ``ray.init`` when this backend starts Ray.

    Raises:
        ValueError: For a ``num_workers`` outside ``[1, num_agents]``.
    """

    def __init__(self, config: RunConfig, *, address: str | None = None,
                 num_workers: int | None = None, cpus_per_worker: float = 1,
                 torch_threads: int = 1, plugins: Sequence[str] = (), max_restarts: int = 3,
                 ray_init_kwargs: Mapping[str, Any] | None = None) -> None:
        ray = self._ray = _import_ray()
        self.config = config
        self.num_agents = config.emitter.num_agents
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            kwargs = {"include_dashboard": False, **(ray_init_kwargs or {})}
            try:
                ray.init(address=address, **kwargs)
            except ConnectionError as err:
                raise ConnectionError(
                    f"no Ray cluster to join at address={address!r}: start one (`ray start "
                    f"--head` on the head node) or leave the address out to run Ray on this "
                    f"machine") from err
        if num_workers is None:
            cpus = float(ray.cluster_resources().get("CPU", 1))
            num_workers = max(1, min(self.num_agents, int(cpus // cpus_per_worker)))
        self.groups = agent_groups(self.num_agents, num_workers)
        self.restarts = 0
        self.max_restarts = int(max_restarts)
        # workers may start in another directory (or on another node): absolute paths
        plugins = [str(Path(p).resolve()) if p.endswith(".py") else p for p in plugins]
        self._worker_args = (config.to_dict(), int(torch_threads), plugins)
        self._actor_class = ray.remote(num_cpus=cpus_per_worker, max_restarts=0,
                                       max_task_retries=0)(_AgentGroup)
        self._workers = [self._spawn(g) for g in range(len(self.groups))]
        self._saved: list[Any] = [None] * len(self.groups)  # object refs, last checkpoint

    def _spawn(self, g: int) -> Any:
        config, threads, plugins = self._worker_args
        return self._actor_class.remote(config, self.groups[g], threads, plugins)

    def _respawn(self, g: int, error: BaseException) -> None:
        if self.restarts >= self.max_restarts:
            raise RuntimeError(f"worker {g} (agents {self.groups[g]}) died and the run has "
                               f"already replaced {self.restarts} workers (max_restarts="
                               f"{self.max_restarts})") from error
        self.restarts += 1
        warnings.warn(f"Ray worker {g} (agents {self.groups[g]}) died ({type(error).__name__})"
                      f"; restarting it from its last checkpoint", RuntimeWarning,
                      stacklevel=3)
        try:
            self._ray.kill(self._workers[g])
        except Exception:  # noqa: BLE001 - it is already gone
            pass
        worker = self._spawn(g)
        if self._saved[g] is not None:
            self._ray.get(worker.load_state_dict.remote(self._saved[g]))
        self._workers[g] = worker

    def _call_all(self, method: str, args: Sequence[tuple[Any, ...]]
                  ) -> tuple[list[Any], list[Any]]:
        """Calls ``method`` on every worker in parallel; replaces dead ones and re-calls.

        Returns:
            The results in group order, and the object refs that hold them.
        """
        refs = [getattr(w, method).remote(*a) for w, a in zip(self._workers, args, strict=True)]
        results = []
        for g in range(len(refs)):
            while True:
                try:
                    results.append(self._ray.get(refs[g]))
                    break
                except self._ray.exceptions.RayActorError as error:
                    self._respawn(g, error)
                    refs[g] = getattr(self._workers[g], method).remote(*args[g])
        return results, refs

    # -- AgentBackend -------------------------------------------------------------------
    def run_iteration(self, starts: Mapping[int, TensorDictBase]) -> Candidates:
        """One iteration of every agent, groups in parallel; candidates in agent order.

        Args:
            starts: Elite snapshot per agent (the run's agent indices) to load first.
        """
        unknown = sorted(set(map(int, starts)) - set(range(self.num_agents)))
        if unknown:
            raise ValueError(f"starts given for agents {unknown}; the run has agents "
                             f"0..{self.num_agents - 1}")
        per_group = [({a: starts[a] for a in group if a in starts},) for group in self.groups]
        return Candidates.concatenate(self._call_all("run_iteration", per_group)[0])

    def state_dict(self, *, include_replay: bool = False) -> dict[str, Any]:
        """Every group's state (see :meth:`LocalBackend.state_dict`), kept for restarts."""
        states, refs = self._call_all("state_dict", [(include_replay,)] * len(self._workers))
        self._saved = refs  # the states stay in the object store, not copied again
        return {"backend": "ray", "groups": [list(g) for g in self.groups], "states": states}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: If ``state`` was written by another backend or another split.
        """
        kind = state.get("backend", "local")
        if kind != "ray":
            raise ValueError(f"this checkpoint was written by the {kind!r} backend; resume it "
                             f"with that backend")
        if [list(g) for g in state["groups"]] != self.groups:
            raise ValueError(f"checkpoint splits the agents as {state['groups']}, this backend "
                             f"as {self.groups}: resume with num_workers="
                             f"{len(state['groups'])}")
        # each state goes into the object store once: the workers read it from there and
        # it stays there for restarts
        refs = [self._ray.put(s) for s in state["states"]]
        self._call_all("load_state_dict", [(ref,) for ref in refs])
        self._saved = refs

    def worker_pids(self) -> list[int]:
        """Process id of each worker (on its own node), in group order."""
        return self._call_all("pid", [()] * len(self._workers))[0]

    def close(self) -> None:
        """Stops the workers, and Ray itself when this backend started it."""
        for worker in self._workers:
            try:
                self._ray.get(worker.close.remote(), timeout=30)
            except Exception:  # noqa: BLE001 - a dead worker has nothing left to close
                pass
            self._ray.kill(worker)
        self._workers = []
        if self._owns_ray and self._ray.is_initialized():
            self._ray.shutdown()

    def __enter__(self) -> RayBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
