"""TorchRL entry points to the domains (paper Sec. IV-A, IV-B).

``make_env("walker2d", scenario="L3", seed=0)`` gives one simulation as a TorchRL env built
on TorchRL's :class:`~torchrl.envs.DMControlWrapper` around our own dm_control
``control.Environment``. :class:`BatchedDomainEnv` holds many simulations of one scenario
in one TorchRL env with batch size ``[num_envs]``, so that a collector or a batched policy
pays its per-call overhead once per batch instead of once per simulation. Both step the
very same dm_control ``Environment`` objects, so the domain module stays the single source
of truth for physics, observation, reward and termination.

Entries every env of this module writes: ``observation`` (float32, the policy input),
``behavior`` (the per-step data of the behaviour descriptor) and ``x_position`` (forward
position, for the performance = distance), plus TorchRL's ``reward``, ``done``,
``terminated`` and ``truncated``. ``make_env`` casts every float entry to float32;
``BatchedDomainEnv`` keeps ``behavior`` and ``x_position`` in float64.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from dm_control.rl import control
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import DMControlWrapper, DoubleToFloat, EnvBase, TransformedEnv

from domains.common import Scenario, load_domain
from mmprl_rl.sim.batch import BatchSimulator, SerialSimulator, make_simulator
from mmprl_rl.sim.seeding import simulation_seed

__all__ = [
    "BatchedDomainEnv",
    "make_dm_env",
    "make_env",
    "restore_simulation_rngs",
    "simulation_rngs",
    "simulation_seed",
]

def make_dm_env(domain: str, *, scenario: str | Scenario = "N", seed: int | None = None,
                task: str | None = None, **task_kwargs: Any) -> control.Environment:
    """Returns the plain dm_control environment of a domain and scenario.

    Args:
        domain: Domain name.
        scenario: Scenario name or an already parsed ``Scenario`` (used as given).
        seed: Seed of the task's ``RandomState``.
        task: Task name of the domain's ``SUITE`` (default: its first task, the domain
            contract's default).
        **task_kwargs: Passed on to the domain's ``load``.
    """
    module = load_domain(domain)
    if task is None:
        task = next(iter(module.SUITE))
    return module.load(task, scenario=scenario, random=seed, **task_kwargs)


def make_env(domain: str, *, scenario: str | Scenario = "N", seed: int | None = None,
             task: str | None = None, device: str | torch.device = "cpu",
             **task_kwargs: Any) -> TransformedEnv:
    """Returns one simulation of a domain as a TorchRL env.

    Args:
        domain: ``"walker2d"`` or ``"hexapod"`` (or a domain added by
            :func:`register_domain`).
        scenario: Scenario name of the domain (e.g. ``"L3"``, ``"S-5"``, ``"T25"``).
        seed: Seed of the task's random state (initial-state noise, terrain).
        task: Task name of the domain's ``SUITE`` (default: its first task).
        device: Torch device of the output tensors.
        **task_kwargs: Passed on to the domain's ``load`` (e.g. ``terrain="stairs"``).

    Returns:
        A ``DMControlWrapper`` whose float64 entries are cast to float32 by a
        ``DoubleToFloat`` transform (``observation`` is float32).
    """
    dm_env = make_dm_env(domain, scenario=scenario, seed=None, task=task, **task_kwargs)
    base = DMControlWrapper(dm_env, device=device)
    if seed is not None:
        base.set_seed(seed)
    return TransformedEnv(base, DoubleToFloat())


def simulation_rngs(envs: Sequence[control.Environment]) -> list[dict[str, Any]]:
    """The state of each simulation's task RNG, for a checkpoint."""
    return [env.task.random.get_state() for env in envs]


def restore_simulation_rngs(envs: Sequence[control.Environment],
                            states: Sequence[dict[str, Any]], *, what: str,
                            settings: str) -> None:
    """Puts back :func:`simulation_rngs`.

    Args:
        envs: The simulations, in the order they were saved.
        states: Their saved states.
        what: What the simulations do, for the error line ("evaluates its children").
        settings: The settings that fix their number, for the error line.

    Raises:
        ValueError: If the checkpoint ran in another number of simulations (one line
            with both numbers and ``settings``).
    """
    if len(states) != len(envs):
        raise ValueError(f"checkpoint {what} in {len(states)} simulations, this run in "
                         f"{len(envs)} ({settings})")
    for env, rng in zip(envs, states, strict=True):
        env.task.random.set_state(rng)


def _spawn_seeds(seed: int | None, n: int, first: int = 0) -> list[int | None]:
    # Child i of SeedSequence(seed) does not depend on how many children are spawned,
    # so simulations first..first+n-1 get the same seeds in any split of a batch.
    if seed is None:
        return [None] * n
    children = np.random.SeedSequence(seed).spawn(first + n)[first:]
    return [int(c.generate_state(1)[0]) for c in children]


class BatchedDomainEnv(EnvBase):
    """Many simulations of one domain and scenario as one TorchRL env of batch ``[n]``.

    Each simulation is the domain's own dm_control ``Environment`` and is stepped by its
    own ``step``; sub-envs that end are reset by TorchRL's partial-reset protocol
    (``"_reset"`` mask). Simulation ``i`` is seeded with child ``seed_index + i`` of
    ``numpy.random.SeedSequence(seed)``, so a batch split over several processes (the
    Ray backend) seeds every simulation as one batch would.

    A simulation that diverges in a step (dm_control's ``PhysicsError``: MuJoCo found a
    non-finite or huge state, or a non-finite action) ends its episode as a fall: the step
    returns its last finite observation with reward 0 and ``terminated`` set, so the
    collector resets it, and :attr:`physics_errors` counts it. One that diverges in its
    reset raises (the scenario, not the policy, is at fault).

    Attributes:
        physics_errors: Steps that diverged since construction or the last
            :meth:`take_physics_errors` (see above).

    Args:
        domain: Domain name.
        num_envs: Number of simulations.
        scenario: Scenario name or object of every simulation (parsed once, here).
        seed: Base seed.
        seed_index: Index of this batch's first simulation among all the run's (default 0).
        task: Task name of the domain's ``SUITE``.
        env_factory: Optional ``f(i) -> control.Environment`` replacing the domain's
            ``load`` (for users' own variants); each task needs its own ``RandomState``,
            reseeded in place.
        batched: Step the simulations as one native ``mujoco.batch.Batch``
            (:class:`~mmprl_rl.sim.batch.BatchSimulator`, the same episodes bit for bit);
            ``None``: wherever the domain allows it, ``False``: one by one.
        **task_kwargs: Passed on to the domain's ``load``.
    """

    def __init__(self, domain: str, num_envs: int, *, scenario: str | Scenario = "N",
                 seed: int | None = None, seed_index: int = 0, task: str | None = None,
                 env_factory: Callable[[int], control.Environment] | None = None,
                 batched: bool | None = None, **task_kwargs: Any) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if int(seed_index) < 0:
            raise ValueError(f"seed_index must be >= 0, got {seed_index}")
        super().__init__(batch_size=torch.Size([int(num_envs)]), device="cpu")
        self.seed_index = int(seed_index)
        self.domain = domain
        if env_factory is None:
            # Parsed once for the whole batch; every simulation gets the same object.
            scenario = load_domain(domain).SCENARIOS.parse(scenario)

            def env_factory(i: int) -> control.Environment:
                return make_dm_env(domain, scenario=scenario, task=task, **task_kwargs)
        self.scenario = scenario
        self.envs = [env_factory(i) for i in range(int(num_envs))]
        self.physics_errors = 0
        self.batched = batched
        self._simulator: BatchSimulator | SerialSimulator | None = None
        self._obs: np.ndarray | None = None
        if len({id(env.task.random) for env in self.envs}) < len(self.envs):
            raise ValueError("BatchedDomainEnv: the simulations' tasks share a RandomState; "
                             "give each task its own (env_factory)")
        self._make_specs()
        self._set_seed(seed)

    # -- specs ------------------------------------------------------------------------
    def _make_specs(self) -> None:
        env = self.envs[0]
        n = self.batch_size
        obs_spec = env.observation_spec()
        act = env.action_spec()
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*n, *obs_spec["observation"].shape),
                                  dtype=torch.float32),
            behavior=Unbounded(shape=(*n, *obs_spec["behavior"].shape), dtype=torch.float64),
            x_position=Unbounded(shape=(*n, 1), dtype=torch.float64),
            shape=n,
        )
        self.action_spec = Bounded(
            low=torch.tensor(np.array(act.minimum), dtype=torch.float32).expand(*n, *act.shape),
            high=torch.tensor(np.array(act.maximum), dtype=torch.float32).expand(*n, *act.shape),
            shape=(*n, *act.shape), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(*n, 1), dtype=torch.float32)
        flag = Categorical(n=2, shape=(*n, 1), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(),
                                   shape=n)

    def _set_seed(self, seed: int | None) -> None:
        # Reseeds each task's own RandomState in place (dm_control's public task.random):
        # RandomState(s) and rs.seed(s) give the same stream.
        seeds = _spawn_seeds(seed, len(self.envs), self.seed_index)
        for env, s in zip(self.envs, seeds, strict=True):
            if s is not None:
                env.task.random.seed(s)

    def take_physics_errors(self) -> int:
        """Returns :attr:`physics_errors` and sets it back to 0 (a count per round)."""
        count, self.physics_errors = self.physics_errors, 0
        return count

    # -- stepping ---------------------------------------------------------------------
    @property
    def simulator(self) -> BatchSimulator | SerialSimulator:
        """The simulator that steps :attr:`envs` (:func:`~mmprl_rl.sim.batch.make_simulator`:
        one native batch where the domain has a batched task), made on first use."""
        if self._simulator is None:
            self._simulator = make_simulator(self.envs, load_domain(self.domain),
                                             batched=self.batched)
        return self._simulator

    def _pack(self) -> dict[str, torch.Tensor]:
        return {"observation": torch.as_tensor(self._obs, dtype=torch.float32),
                "behavior": torch.as_tensor(self._behavior.copy(), dtype=torch.float64),
                "x_position": torch.as_tensor(self._x.copy(), dtype=torch.float64)}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDict:
        n = len(self.envs)
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n).cpu().numpy()
        if mask is None or self._obs is None:
            mask = np.ones(n, dtype=bool)
        ids = np.flatnonzero(mask)
        first = self.simulator.reset(ids)
        if self._obs is None:
            spec = first[0]
            self._obs = np.zeros((n, len(spec["observation"])))
            self._behavior = np.zeros((n, len(spec["behavior"])))
            self._x = np.zeros((n, 1))
        for i, o in zip(ids.tolist(), first, strict=True):
            self._obs[i] = o["observation"]
            self._behavior[i] = o["behavior"]
            self._x[i, 0] = np.asarray(o["x_position"]).reshape(-1)[0]
        false = torch.zeros((n, 1), dtype=torch.bool)
        return TensorDict({**self._pack(), "done": false, "terminated": false.clone(),
                           "truncated": false.clone()}, batch_size=self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        actions = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        n = len(self.envs)
        result = self.simulator.step(np.arange(n), actions)
        ok, out = ~result.diverged, result.step
        # a diverged simulation: a fall at its last finite state; the collector resets it
        self.physics_errors += int(result.diverged.sum())
        self._obs[ok] = out.observation[ok]
        self._behavior[ok] = out.behavior[ok]
        self._x[ok, 0] = out.x_position[ok]
        reward = np.where(ok, out.reward, 0.0).astype(np.float32)[:, None]
        term = torch.as_tensor((result.terminated | result.diverged)[:, None])
        trunc = torch.as_tensor((result.truncated & ok)[:, None])
        return TensorDict({**self._pack(), "reward": torch.as_tensor(reward),
                           "terminated": term, "truncated": trunc, "done": term | trunc},
                          batch_size=self.batch_size)
