"""MAP-Elites' Gaussian variation as an emitter: the paper's map-creation baseline.

Sec. III-D-1 / IV-E-1 (Cully et al. 2015).

The baseline generates policies with the same actor MLP as MMPRL (Walker2D: 40-40-20,
3,306 parameters) and fills the same :class:`~mmprl_rl.archive.GridArchive` through the
same descriptor and evaluation code (:func:`~mmprl_rl.sim.evaluation.evaluate_actors`):

* **random phase**: for the first ``random_init_policies`` policies (the paper: "the
  first 4000 iterations", an iteration being one generated policy) every parameter is
  drawn uniformly from ``[init_low, init_high]`` (the paper: [-5, 5]);
* **mutation phase**: afterwards a policy is an elite drawn uniformly from the map whose
  every parameter is perturbed by ``N(0, mutation_std^2)`` (the paper: "N(0, 0.1)", read as
  a standard deviation of 0.1); parameters are not clipped afterwards (the paper says
  nothing about bounds in this phase);
* **evaluation**: each policy runs ``episodes_per_policy`` episodes (the paper: 10, "because
  the performance can differ even if the same policy is used"), each episode with its own
  initial-state noise, and *each episode* is offered to the map as a candidate, so one
  policy makes 10 map updates, inserted in episode order.

Batching (why this is not one policy at a time): ``policies_per_batch`` policies and their
episodes run in lockstep, ``policies x episodes`` simulations in one
:func:`~mmprl_rl.sim.evaluation.evaluate_actors` call (one vmapped forward pass per control
step). The parents of a batch are drawn from the map as it stood before the batch, as in
the batched MAP-Elites of pyribs and QDax; ``policies_per_batch=1`` is the strictly
sequential algorithm. Candidates enter the map in policy-major, episode order.

Environment steps are counted as every control step of every evaluation episode (MAP-Elites
has no training steps; an episode ends at a fall or after ``EPISODE_STEPS``); MMPRL's
emitter counts its DDPG training steps plus its evaluation episodes. Both are in the
``env_steps`` column of ``metrics.csv``, and both run in the same loop
(:class:`~mmprl_rl.qd.QDLoop`), so the two are compared at equal budgets by construction.

The archive stores an actor AND a critic per elite (Algorithm 1). MAP-Elites has no critic:
every snapshot carries one critic of the domain's architecture, initialised once from the
run's seed and never trained. It carries no information; it is there so that a MAP-Elites
map has the same format as an MMPRL map (M-BOA, rendering and a later MMPRL run continuing
from the map all read it alike).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from domains.common import load_domain
from mmprl_rl.agents.common import init_networks
from mmprl_rl.networks import build_actor, parameter_keys, run_network
from mmprl_rl.qd.config import EmitterConfig, RunConfig
from mmprl_rl.qd.emitter import Candidates, Emitter
from mmprl_rl.sim.envs import BatchedDomainEnv
from mmprl_rl.sim.evaluation import EvaluationResult, evaluate_actors
from mmprl_rl.sim.seeding import generator_seed, simulation_seed

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive

__all__ = [
    "GaussianConfig",
    "GaussianEmitter",
    "Proposal",
    "mutate_parameters",
    "random_parameters",
]


@dataclass(frozen=True)
class GaussianConfig(EmitterConfig):
    """MAP-Elites' variation (the paper's values are the defaults).

    Attributes:
        random_init_policies: Policies sampled uniformly before mutation starts (paper:
            4,000).
        init_low: Lower bound of the uniform sampling (paper: -5).
        init_high: Upper bound of the uniform sampling (paper: 5).
        mutation_std: Standard deviation of the Gaussian perturbation (paper: 0.1).
        episodes_per_policy: Episodes (= map updates) per policy (paper: 10).
        policies_per_batch: Policies evaluated in lockstep per round (see the module
            docstring; 1 = strictly sequential).
        max_steps: Episode length cap (None: the domain's ``EPISODE_STEPS``, the paper's).
    """

    kind: ClassVar[str] = "gaussian"
    random_init_policies: int = 4_000
    init_low: float = -5.0
    init_high: float = 5.0
    mutation_std: float = 0.1
    episodes_per_policy: int = 10
    policies_per_batch: int = 8
    max_steps: int | None = None

    def __post_init__(self) -> None:
        for name in ("episodes_per_policy", "policies_per_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.random_init_policies < 0:
            raise ValueError(f"random_init_policies must be >= 0, got "
                             f"{self.random_init_policies}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or null, got {self.max_steps}")
        if not (np.isfinite(self.init_low) and np.isfinite(self.init_high)
                and self.init_high > self.init_low):
            raise ValueError(f"needs finite init_low < init_high, got "
                             f"[{self.init_low}, {self.init_high}]")
        if not (np.isfinite(self.mutation_std) and self.mutation_std > 0):
            raise ValueError(f"mutation_std must be finite and > 0, got {self.mutation_std}")

    def make(self, run: RunConfig, *, stream: str, **options: Any) -> GaussianEmitter:
        """The emitter."""
        return GaussianEmitter(run, stream=stream)

    def describe(self) -> str:
        """MAP-Elites' two phases."""
        return (f"MAP-Elites: {self.random_init_policies:,} random policies in "
                f"[{self.init_low:g}, {self.init_high:g}], then mutation N(0, "
                f"{self.mutation_std:g}^2), {self.episodes_per_policy} episodes a policy")


# -- variation operators ------------------------------------------------------------------

def random_parameters(template: TensorDictBase, keys: list[tuple[str, ...]], n: int, *,
                      low: float, high: float, generator: torch.Generator) -> TensorDict:
    """``n`` policies whose parameters are i.i.d. ``U(low, high)`` (the random phase).

    Args:
        template: ``TensorDict.from_module(actor)`` of the architecture (unbatched); its
            non-parameter entries (buffers) are copied into every policy.
        keys: The parameter entries to sample (:func:`~mmprl_rl.networks.parameter_keys`).
        n: Number of policies.
        low: Lower bound of the uniform distribution.
        high: Upper bound of the uniform distribution.
        generator: Source of randomness.

    Returns:
        Stacked parameters of batch ``[n]``.
    """
    out = template.detach().expand(n).clone()
    for key in keys:
        value = out.get(key)
        value.uniform_(low, high, generator=generator)
    return out


def mutate_parameters(parents: TensorDictBase, keys: list[tuple[str, ...]], *, std: float,
                      generator: torch.Generator) -> TensorDict:
    """Children: every parameter of every parent plus ``N(0, std^2)`` noise (mutation phase).

    Args:
        parents: Stacked actor parameters, batch ``[n]`` (not modified).
        keys: The parameter entries to perturb
            (:func:`~mmprl_rl.networks.parameter_keys`); other entries (buffers) are
            copied.
        std: Standard deviation of the perturbation.
        generator: Source of randomness.
    """
    out = parents.detach().clone()
    for key in keys:
        value = out.get(key)
        noise = torch.randn(value.shape, generator=generator, dtype=value.dtype)
        value.add_(noise, alpha=std)
    return out


@dataclass(frozen=True)
class Proposal:
    """The policies of one batch (:meth:`GaussianEmitter.propose`).

    Attributes:
        params: Stacked actor parameters, batch ``[n]`` (``TensorDict.from_module`` layout).
        index: 1-based number of each policy in the run (the paper's iteration).
        from_map: Whether each policy is a mutated elite (False: uniformly sampled).
        parent_cells: Grid cell of each mutated policy's parent (rows of -1 for random
            ones), int64 ``(n, ndim)``.
    """

    params: TensorDict
    index: np.ndarray
    from_map: np.ndarray
    parent_cells: np.ndarray

    def __len__(self) -> int:
        return int(self.index.shape[0])


class GaussianEmitter(Emitter):
    """MAP-Elites' random and Gaussian variation as an emitter (module docstring).

    :meth:`propose` / :meth:`evaluate` / :meth:`make_candidates` are one round's three
    steps; :meth:`ask` does all three for the loop.

    Args:
        run: The run's configuration (``run.emitter`` a :class:`GaussianConfig`).
        stream: The name its generators and simulations are seeded by
            (:mod:`mmprl_rl.sim.seeding`).
    """

    name = "MAP-Elites"

    def __init__(self, run: RunConfig, *, stream: str = "gaussian") -> None:
        if not isinstance(run.emitter, GaussianConfig):
            raise TypeError(f"GaussianEmitter needs a GaussianConfig, got "
                            f"{type(run.emitter).__name__}")
        self.run = run
        self.config: GaussianConfig = run.emitter
        self.domain = load_domain(run.domain)
        self.network_config = run_network(run)
        # one rule for every emitter's streams (mmprl_rl.sim.seeding), by the emitter's name
        actor_seed = generator_seed(run.seed, f"{stream}.networks")
        env_seed = simulation_seed(run.seed, stream)
        gen_seed = generator_seed(run.seed, stream)
        # The actor's own initial values are never used (only its layout and buffers); the
        # critic is the fixed, untrained critic every snapshot carries (module docstring).
        actor, critic = init_networks(self.network_config, actor_seed)
        self.actor_template = build_actor(self.network_config)
        self._template_params = TensorDict.from_module(actor).detach().clone()
        self._critic_params = TensorDict.from_module(critic).detach().clone()
        self._keys = parameter_keys(actor)
        self.generator = torch.Generator().manual_seed(gen_seed)
        pool = self.config.policies_per_batch * self.config.episodes_per_policy
        self._envs = BatchedDomainEnv(run.domain, pool, scenario=run.scenario,
                                      seed=env_seed, **run.task_kwargs).envs
        self.policies = 0

    def propose(self, archive: GridArchive, n: int | None = None) -> Proposal:
        """The next ``n`` policies (default ``policies_per_batch``).

        Policy ``i`` (1-based) is sampled uniformly when ``i <= random_init_policies`` or
        the map is still empty, else it is a mutated uniform random elite.
        """
        cfg = self.config
        n = cfg.policies_per_batch if n is None else int(n)
        if not 1 <= n <= cfg.policies_per_batch:
            raise ValueError(f"propose: n must be in [1, policies_per_batch="
                             f"{cfg.policies_per_batch}], got {n}")
        index = self.policies + 1 + np.arange(n, dtype=np.int64)
        from_map = (index > cfg.random_init_policies) & (not archive.empty)
        params = self._template_params.expand(n).clone()
        parent_cells = np.full((n, len(archive.grid_shape)), -1, dtype=np.int64)
        if not from_map.all():
            rows = torch.as_tensor(np.flatnonzero(~from_map))
            params[rows] = random_parameters(self._template_params, self._keys, len(rows),
                                             low=cfg.init_low, high=cfg.init_high,
                                             generator=self.generator)
        if from_map.any():
            rows = torch.as_tensor(np.flatnonzero(from_map))
            sample = archive.sample(len(rows), generator=self.generator)
            params[rows] = mutate_parameters(sample.snapshots["actor"], self._keys,
                                             std=cfg.mutation_std, generator=self.generator)
            parent_cells[from_map] = sample.cells
        self.policies += n
        return Proposal(params=params, index=index, from_map=from_map,
                        parent_cells=parent_cells)

    def evaluate(self, proposal: Proposal) -> EvaluationResult:
        """Runs every policy of ``proposal`` for ``episodes_per_policy`` episodes.

        Returns:
            One row per episode, policy-major: rows ``i * E .. i * E + E - 1`` are the
            ``E`` episodes of policy ``i``.
        """
        e = self.config.episodes_per_policy
        params = proposal.params.repeat_interleave(e, dim=0)
        return evaluate_actors(self.actor_template, params, self._envs[:len(proposal) * e],
                               self.domain, max_steps=self.config.max_steps)

    def make_candidates(self, proposal: Proposal, result: EvaluationResult) -> Candidates:
        """Every episode of every policy as a candidate, in policy-major order."""
        e = self.config.episodes_per_policy
        k = len(proposal) * e
        if result.performance.shape != (k,):
            raise ValueError(f"expected {k} episodes ({len(proposal)} policies x {e}), "
                             f"got {result.performance.shape[0]}")
        snapshots = TensorDict({
            "actor": proposal.params.repeat_interleave(e, dim=0),
            "critic": self._critic_params.expand(k),
        }, batch_size=[k])
        return Candidates(snapshots=snapshots, performance=result.performance,
                          raw_descriptor=result.raw_descriptor,
                          episode_return=result.episode_return,
                          env_steps=int(result.steps.sum()),
                          agent_id=np.full(k, -1, dtype=np.int64),
                          iteration=np.repeat(proposal.index, e),
                          from_map=int(proposal.from_map.sum()))

    def ask(self, archive: GridArchive, *, max_candidates: int) -> Candidates:
        """One round: as many policies as the budget needs, at most ``policies_per_batch``."""
        cfg = self.config
        n = max(1, min(cfg.policies_per_batch, -(-int(max_candidates) // cfg.episodes_per_policy)))
        proposal = self.propose(archive, n)
        return self.make_candidates(proposal, self.evaluate(proposal))

    def state_dict(self) -> dict[str, Any]:
        """The policy count, the generator and every simulation's RNG."""
        return {"policies": self.policies, "generator": self.generator.get_state(),
                "env_rng": [env.task.random.get_state() for env in self._envs]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.policies = int(state["policies"])
        self.generator.set_state(state["generator"])
        for env, rng in zip(self._envs, state["env_rng"], strict=True):
            env.task.random.set_state(rng)
