"""The Ray backend: groups of an emitter's DDPG agents as Ray actors on a cluster.

The paper ran its 8 agents on one workstation; this backend spreads them over the CPUs
of one machine or of many (docs/map_creation.md, "Beyond one machine"). It is a way to
execute the MMPRL emitter's agents, not a second loop: the loop holds the map,
checkpoints and logs, the emitter its selection RNG and the switching rule, and the
emitter calls :meth:`RayBackend.run_iteration` once a round, as with the local backend.

* The run's agents are split into contiguous groups, one
  :class:`~mmprl_rl.emitters.local_backend.LocalBackend` per group, each inside a Ray actor
  (a worker process with its own simulations and batched DDPG learner). Agent ``i`` is
  seeded as in the one-process run, so for the same seed and budget the map is the same
  as the local backend's (tested).
* A round is synchronous: the emitter sends each worker the elites its agents start from,
  every worker runs its iteration in parallel, and the round ends when all have answered
  (the barrier). The candidates are joined in agent order and inserted into the map in
  one batched, deterministically ordered add, as with the local backend.
* A checkpoint holds one state per agent, as the local backend's does, and agent ``i``'s
  state does not depend on its group: a Ray checkpoint resumes on any number of workers
  or on the local backend, and a local one on Ray, each like the uninterrupted run. The
  state of every group at the last checkpoint is also kept in Ray's object store: when
  a worker process dies (or its node), its group is restarted from that state (or from
  its initial state before the first checkpoint), re-runs the round and the run goes
  on. The map, held by the loop, loses nothing; the restarted agents lose what they
  learnt since the checkpoint, so such a run is no longer bit-identical to an
  uninterrupted one.
* When the backend starts Ray on this machine, its workers run at this process's
  priority: Ray's default would start them at nice 15 (``worker_niceness``, meant to keep
  a cluster node's services responsive), where any other busy program on a laptop, even
  a niced one, takes their cores. ``RAY_worker_niceness`` set in the environment wins.
* When the backend starts Ray itself, Ray's processes end with this one: Ray's own
  atexit and SIGTERM handlers shut it down, and a small watchdog process stops what a
  ``SIGKILL`` of this process would leave running (docs/map_creation.md).

Why Ray and not torch.distributed or TorchRL's distributed collectors: an MMPRL "agent"
is a whole learner (collection, updates and evaluation, about a second of work per
round) that exchanges only a few network snapshots a round, not a stream of
transitions or gradients; Ray's actors, object store, placement on a cluster and
detection of dead processes fit that directly (docs/design.md).

Install with ``pip install .[ray]``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from mmprl_rl.emitters.local_backend import agent_states
from mmprl_rl.qd.config import RunConfig
from mmprl_rl.qd.emitter import Candidates
from mmprl_rl.sim.batch import SIM_THREADS_ENV

__all__ = ["WORKER_NICENESS_ENV", "RayBackend", "agent_groups", "gather_replacing"]

WORKER_NICENESS_ENV = "RAY_worker_niceness"
"""The environment variable Ray reads the niceness of its worker processes from."""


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


# The watchdog that a backend which starts Ray runs beside it (Linux: it reads /proc). It
# notes the Ray processes under the driver every second; when the driver goes away (its
# end of the pipe on stdin closes, whatever killed it), it stops those still running.
_WATCHDOG = r"""
import os, signal, sys, threading, time
signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the driver, which shuts down
driver, me, seen = int(sys.argv[1]), os.getpid(), {}
packages = tuple(os.fsencode(p) for p in sys.argv[2:])  # Ray's directory, as written
def table():
    procs = {}
    for name in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{name}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{name}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        procs[int(name)] = (int(rest[1]), rest[19], argv)
    return procs
def is_ray(argv):
    # Ray's workers and agents are named ray::..., its other processes run its files
    return argv[0].startswith(b"ray::") or any(a.startswith(packages) for a in argv[:3])
gone = threading.Event()
threading.Thread(target=lambda: (sys.stdin.buffer.read(), gone.set()), daemon=True).start()
while True:
    procs, frontier = table(), [driver]
    while frontier:
        parent = frontier.pop()
        for pid, (ppid, start, argv) in procs.items():
            if ppid == parent and pid != me:
                frontier.append(pid)
                if is_ray(argv):
                    seen[pid] = start
    if gone.wait(1.0):
        break
def alive():
    procs = table()
    return [pid for pid, start in seen.items() if pid in procs and procs[pid][1] == start]
for sig, wait in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 0.0)):
    for pid in alive():
        try:
            os.kill(pid, sig)
        except OSError:
            pass
    deadline = time.monotonic() + wait
    while alive() and time.monotonic() < deadline:
        time.sleep(0.1)
"""


def _start_watchdog(ray: Any) -> subprocess.Popen | None:
    """Starts :data:`_WATCHDOG` for this process (None where there is no /proc)."""
    if not Path("/proc/self/stat").exists():
        return None
    where = Path(os.path.abspath(ray.__file__)).parent
    packages = sorted({str(where) + os.sep, str(where.resolve()) + os.sep})
    return subprocess.Popen([sys.executable, "-c", _WATCHDOG, str(os.getpid()), *packages],
                            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def gather_replacing(ray: Any, submit: Callable[[int], Any], n: int,
                     replace: Callable[[int, BaseException], None]
                     ) -> tuple[list[Any], list[Any]]:
    """``submit(i)`` for actors ``0..n-1`` in parallel, their results in order; an actor
    that died is replaced (``replace(i, error)``, which may raise to give up) and its call
    submitted again.

    Returns:
        The results, and the object refs that hold them.
    """
    refs = [submit(i) for i in range(n)]
    results = []
    for i in range(n):
        while True:
            try:
                results.append(ray.get(refs[i]))
                break
            except ray.exceptions.RayActorError as error:
                replace(i, error)
                refs[i] = submit(i)
    return results, refs


class _AgentGroup:
    """What runs inside one Ray actor: a :class:`LocalBackend` over a group of agents."""

    def __init__(self, config: dict[str, Any], agents: list[int], torch_threads: int,
                 plugins: Sequence[str]) -> None:
        torch.set_num_threads(int(torch_threads))
        # the batched simulator steps on this actor's CPUs, not on every CPU of the node
        import ray

        cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1.0)
        os.environ.setdefault(SIM_THREADS_ENV, str(max(1, int(cpus))))
        from mmprl_rl.plugins import import_plugin

        for plugin in plugins:
            import_plugin(plugin)
        from mmprl_rl.emitters.local_backend import LocalBackend

        self.backend = LocalBackend(RunConfig.from_dict(config), agents=agents)

    def run_iteration(self, starts: dict[int, TensorDictBase]) -> Candidates:
        return self.backend.run_iteration(starts)

    def state_dict(self, include_replay: bool) -> dict[str, Any]:
        # the replay buffers' never-written positions are not shipped (RingRows.trimmed)
        from mmprl_rl.checkpoint_rows import trim_rings

        return trim_rings(self.backend.state_dict(include_replay=include_replay))

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.backend.load_state_dict(state)

    def pid(self) -> int:
        return os.getpid()

    def node_id(self) -> str:
        import ray

        return ray.get_runtime_context().get_node_id()

    def close(self) -> None:
        self.backend.close()


class RayBackend:
    """Runs an emitter's DDPG agents as groups in Ray actors (module docstring).

    Args:
        config: The run's configuration (``config.emitter`` a DDPG agents' config).
        address: Ray cluster to join: ``"auto"`` (the cluster this machine belongs to),
            ``"HOST:PORT"``, or ``None`` to use the Ray already initialised in this
            process or else start a Ray of this run's own on the local CPUs (never one
            another program started).
        num_workers: Number of Ray actors (groups of agents); default: as many as the
            cluster's CPUs allow (``cpus_per_worker`` each), at most one per agent.
        cpus_per_worker: CPUs Ray reserves for each worker.
        torch_threads: Torch intra-op threads in each worker.
        plugins: Modules or ``.py`` files every worker imports first (user domains and
            scenarios registered with :func:`~domains.common.registry.register_domain`).
        max_restarts: How many dead workers the run replaces before it gives up (the
            agents' workers, and apart from them the offspring's workers).
        ray_init_kwargs: Extra arguments of ``ray.init`` when this backend starts Ray.

    Raises:
        ValueError: For a ``num_workers`` outside ``[1, num_agents]``, or more workers
            than the cluster's CPUs hold.
    """

    def __init__(self, config: RunConfig, *, address: str | None = None,
                 num_workers: int | None = None, cpus_per_worker: float = 1,
                 torch_threads: int = 1, plugins: Sequence[str] = (), max_restarts: int = 3,
                 ray_init_kwargs: Mapping[str, Any] | None = None) -> None:
        ray = self._ray = _import_ray()
        self.config = config
        self.num_agents = config.emitter.num_agents
        self._owns_ray = not ray.is_initialized()
        self._watchdog = None
        if self._owns_ray:
            kwargs = {"include_dashboard": False, **(ray_init_kwargs or {})}
            if address is None:
                # Ray reads its settings from RAY_<name>: its workers add this niceness
                # to the one they inherit (default 15), unless the user chose one
                os.environ.setdefault(WORKER_NICENESS_ENV, "0")
            # Ray's own atexit and SIGTERM handlers shut it down when this process ends;
            # the watchdog stops what a kill without them (SIGKILL) would leave behind
            self._watchdog = _start_watchdog(ray)
            try:
                # "local": a Ray of this run's own; None would join the last cluster
                # started on this machine (Ray's ray_current_cluster file), however stale
                ray.init(address="local" if address is None else address, **kwargs)
            except BaseException as err:
                self._stop_watchdog()
                if not isinstance(err, ConnectionError):
                    raise
                raise ConnectionError(
                    f"no Ray cluster to join at address={address!r}: start one (`ray start "
                    f"--head` on the head node) or leave the address out to run Ray on this "
                    f"machine") from err
        cpus = float(ray.cluster_resources().get("CPU", 1))
        if num_workers is None:
            num_workers = max(1, min(self.num_agents, int(cpus // cpus_per_worker)))
        elif num_workers * cpus_per_worker > cpus:
            self._workers = []
            self.close()  # Ray itself, when this backend started it
            raise ValueError(f"num_workers={num_workers} needs {num_workers * cpus_per_worker:g} "
                             f"CPUs ({cpus_per_worker:g} each), the Ray cluster has {cpus:g}: "
                             f"ask for at most {int(cpus // cpus_per_worker)} workers (a worker "
                             f"beyond them would wait for a CPU forever)")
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
        self._evaluators: list[Any] = []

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
            try:
                self._ray.get(worker.load_state_dict.remote(self._saved[g]))
            except self._ray.exceptions.ObjectLostError as lost:
                # the copies of the state in the object store went with their nodes
                raise RuntimeError(f"worker {g} (agents {self.groups[g]}) died and its state "
                                   f"of the last checkpoint is no longer in Ray's object "
                                   f"store; resume the run from that checkpoint (on any "
                                   f"number of workers)") from lost
        self._workers[g] = worker

    def _call_all(self, method: str, args: Sequence[tuple[Any, ...]]
                  ) -> tuple[list[Any], list[Any]]:
        """Calls ``method`` on every worker in parallel; replaces dead ones and re-calls.

        Returns:
            The results in group order, and the object refs that hold them.
        """
        return gather_replacing(
            self._ray, lambda g: getattr(self._workers[g], method).remote(*args[g]),
            len(self._workers), self._respawn)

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
        """One state per agent, as :meth:`LocalBackend.state_dict`; kept for restarts.

        Any backend and any number of workers can load it.
        """
        states, refs = self._call_all("state_dict", [(include_replay,)] * len(self._workers))
        self._saved = refs  # the states stay in the object store, not copied again
        return {"written_by": "ray", "network_config": states[0]["network_config"],
                "groups": [list(g) for g in self.groups],
                "agent_states": [a for s in states for a in s["agent_states"]]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores a state of any backend and grouping (:meth:`LocalBackend.load_state_dict`).

        Raises:
            ValueError: If ``state`` does not hold every agent of the run.
        """
        by_agent = agent_states(state)
        if sorted(by_agent) != list(range(self.num_agents)):
            raise ValueError(f"checkpoint holds agents {sorted(by_agent)}, the run has agents "
                             f"0..{self.num_agents - 1}")
        # each group's state goes into the object store once: its worker reads it from
        # there and it stays there for restarts
        refs = [self._ray.put({"network_config": state.get("network_config"),
                               "agent_states": [by_agent[a] for a in group]})
                for group in self.groups]
        self._call_all("load_state_dict", [(ref,) for ref in refs])
        self._saved = refs

    def offspring_evaluator(self, run: RunConfig, simulations: Mapping[str, int]) -> Any:
        """Side emitters' offspring evaluated on as many Ray actors as agent groups
        (:class:`~mmprl_rl.emitters.ray_offspring.RayOffspringEvaluator`); closed with
        this backend."""
        from mmprl_rl.emitters.ray_offspring import RayOffspringEvaluator

        evaluator = RayOffspringEvaluator(run, simulations, ray=self._ray,
                                          num_workers=len(self._workers),
                                          plugins=self._worker_args[2],
                                          max_restarts=self.max_restarts)
        self._evaluators.append(evaluator)
        return evaluator

    def worker_pids(self) -> list[int]:
        """Process id of each worker (on its own node), in group order."""
        return self._call_all("pid", [()] * len(self._workers))[0]

    def worker_nodes(self) -> list[str]:
        """Ray node id (hex) each worker runs on, in group order."""
        return self._call_all("node_id", [()] * len(self._workers))[0]

    def close(self) -> None:
        """Stops the workers, and Ray itself when this backend started it."""
        for worker in self._workers:
            try:
                self._ray.get(worker.close.remote(), timeout=30)
            except Exception:  # noqa: BLE001 - a dead worker has nothing left to close
                pass
            self._ray.kill(worker)
        self._workers = []
        for evaluator in getattr(self, "_evaluators", []):
            evaluator.close()
        self._evaluators = []
        if self._owns_ray and self._ray.is_initialized():
            self._ray.shutdown()
        self._stop_watchdog()

    def _stop_watchdog(self) -> None:
        if self._watchdog is not None:
            self._watchdog.stdin.close()  # it stops whatever Ray left running, then exits
            try:
                self._watchdog.wait(timeout=30)
            except subprocess.TimeoutExpired:  # pragma: no cover - it has seconds of work
                self._watchdog.kill()
            self._watchdog = None

    def __enter__(self) -> RayBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
