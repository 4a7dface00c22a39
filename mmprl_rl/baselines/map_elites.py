"""MAP-Elites, the paper's map-creation baseline (Sec. III-D-1 / IV-E-1, Cully et al. 2015).

The baseline generates policies with the same actor MLP as MMPRL (Walker2D: 40-40-20,
3,306 parameters) and fills the same :class:`~mmprl_rl.archive.GridArchive` through the
same descriptor and evaluation code (:func:`~mmprl_rl.evaluation.evaluate_actors`):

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
:func:`~mmprl_rl.evaluation.evaluate_actors` call (one vmapped forward pass per control
step). The parents of a batch are drawn from the map as it stood before the batch, as in
the batched MAP-Elites of pyribs and QDax; ``policies_per_batch=1`` is the strictly
sequential algorithm. Candidates enter the map in policy-major, episode order.

Environment steps are counted as every control step of every evaluation episode (MAP-Elites
has no training steps; an episode ends at a fall or after ``EPISODE_STEPS``); MMPRL's
driver counts its DDPG training steps plus its evaluation episodes. Both are in the
``env_steps`` column of ``metrics.csv``.

The archive stores an actor AND a critic per elite (Algorithm 1). MAP-Elites has no critic:
every snapshot carries one critic of the domain's architecture, initialised once from the
run's seed and never trained. It carries no information; it is there so that a MAP-Elites
map has the same format as an MMPRL map (M-BOA, rendering and a later MMPRL run continuing
from the map all read it alike).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from mmprl_rl.agents.ddpg import init_networks
from mmprl_rl.archive import AddResult, GridArchive
from mmprl_rl.checkpoint import (
    append_metrics_row,
    atomic_torch_save,
    atomic_write_json,
    latest_checkpoint,
    truncate_metrics,
    write_checkpoint_dir,
)
from mmprl_rl.envs import BatchedDomainEnv, load_domain
from mmprl_rl.evaluation import EvaluationResult, evaluate_actors
from mmprl_rl.map_creation.driver import METRIC_FIELDS
from mmprl_rl.networks import NETWORK_PRESETS, NetworkConfig, build_actor

__all__ = [
    "MAP_ELITES_PRESETS",
    "MapElites",
    "MapElitesConfig",
    "Proposal",
    "map_elites_preset",
    "mutate_parameters",
    "parameter_keys",
    "random_parameters",
]


@dataclass(frozen=True)
class MapElitesConfig:
    """Everything a MAP-Elites run depends on; saved beside the map.

    Attributes:
        domain: Domain name (the paper compares on ``"walker2d"``).
        total_map_updates: Stop once this many candidates (episodes) were offered. Map
            updates come in whole policies (``episodes_per_policy`` each), so the run ends
            at the first multiple of ``episodes_per_policy`` at or above it.
        total_env_steps: Also stop once this many environment steps were taken (None: no
            step budget). Checked between batches, so a run may exceed it by one batch.
        random_init_policies: Policies sampled uniformly before mutation starts (paper:
            4,000).
        init_low: Lower bound of the uniform sampling (paper: -5).
        init_high: Upper bound of the uniform sampling (paper: 5).
        mutation_std: Standard deviation of the Gaussian perturbation (paper: 0.1).
        episodes_per_policy: Episodes (= map updates) per policy (paper: 10).
        policies_per_batch: Policies evaluated in lockstep per batch (see the module
            docstring; 1 = strictly sequential).
        max_steps: Episode length cap (None: the domain's ``EPISODE_STEPS``, the paper's).
        scenario: Scenario of the simulations (the paper: the intact robot, ``"N"``).
        task_kwargs: Extra arguments of the domain's ``load``.
        seed: Seed of everything (same seed, same map).
        log_every: Batches between ``metrics.csv`` rows.
        checkpoint_every: Batches between checkpoints (0: only at the end).
    """

    domain: str = "walker2d"
    total_map_updates: int = 321_000
    total_env_steps: int | None = None
    random_init_policies: int = 4_000
    init_low: float = -5.0
    init_high: float = 5.0
    mutation_std: float = 0.1
    episodes_per_policy: int = 10
    policies_per_batch: int = 8
    max_steps: int | None = None
    scenario: str = "N"
    task_kwargs: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    log_every: int = 1
    checkpoint_every: int = 100

    def __post_init__(self) -> None:
        for name in ("total_map_updates", "episodes_per_policy", "policies_per_batch"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"MapElitesConfig.{name} must be >= 1, got "
                                 f"{getattr(self, name)}")
        for name in ("random_init_policies", "log_every", "checkpoint_every"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"MapElitesConfig.{name} must be >= 0, got "
                                 f"{getattr(self, name)}")
        if self.total_env_steps is not None and self.total_env_steps < 1:
            raise ValueError(f"MapElitesConfig.total_env_steps must be >= 1 or None, got "
                             f"{self.total_env_steps}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"MapElitesConfig.max_steps must be >= 1 or None, got "
                             f"{self.max_steps}")
        if not (math.isfinite(self.init_low) and math.isfinite(self.init_high)
                and self.init_high > self.init_low):
            raise ValueError(f"MapElitesConfig needs finite init_low < init_high, got "
                             f"[{self.init_low}, {self.init_high}]")
        if not (math.isfinite(self.mutation_std) and self.mutation_std > 0):
            raise ValueError(f"MapElitesConfig.mutation_std must be finite and > 0, got "
                             f"{self.mutation_std}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MapElitesConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"MapElitesConfig.from_dict: unknown keys {sorted(unknown)}; "
                             f"allowed: {sorted(cls.__dataclass_fields__)}")
        return cls(**dict(data))


MAP_ELITES_PRESETS: dict[str, MapElitesConfig] = {
    # Seconds: 4 policies (2 random, 2 mutated), 40 map updates, episodes cut at 100 steps.
    "smoke": MapElitesConfig(total_map_updates=40, random_init_policies=2,
                             policies_per_batch=2, max_steps=100, checkpoint_every=1),
    # 6,000 policies = 60,000 map updates; the random phase keeps the paper's share of the
    # budget (4,000 of 32,100 policies = 12.5%): 750 policies. About 10-15 min on 2 cores.
    "demo": MapElitesConfig(total_map_updates=60_000, random_init_policies=750,
                            checkpoint_every=50),
    # The paper: 321,000 map updates (MMPRL's stopping point), 4,000 random policies.
    "paper": MapElitesConfig(total_map_updates=321_000, random_init_policies=4_000),
}
"""``smoke`` (seconds, for tests), ``demo`` (the default) and ``paper``."""


def map_elites_preset(name: str, **overrides: Any) -> MapElitesConfig:
    """Returns a preset, optionally with fields replaced.

    Raises:
        ValueError: For an unknown preset name.
    """
    if name not in MAP_ELITES_PRESETS:
        raise ValueError(f"unknown MAP-Elites preset {name!r}; known: "
                         f"{sorted(MAP_ELITES_PRESETS)}")
    return replace(MAP_ELITES_PRESETS[name], **overrides)


# -- variation operators ------------------------------------------------------------------

def parameter_keys(actor: torch.nn.Module) -> list[tuple[str, ...]]:
    """Nested keys (``TensorDict.from_module`` layout) of the actor's trainable parameters.

    Buffers (the action scale and bias) are not policy parameters: MAP-Elites neither
    samples nor perturbs them.
    """
    return [tuple(name.split(".")) for name, _ in actor.named_parameters()]


def random_parameters(template: TensorDictBase, keys: list[tuple[str, ...]], n: int, *,
                      low: float, high: float, generator: torch.Generator) -> TensorDict:
    """``n`` policies whose parameters are i.i.d. ``U(low, high)`` (the random phase).

    Args:
        template: ``TensorDict.from_module(actor)`` of the architecture (unbatched); its
            non-parameter entries (buffers) are copied into every policy.
        keys: The parameter entries to sample (:func:`parameter_keys`).
        n: Number of policies.
        low, high: Bounds of the uniform distribution.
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
        keys: The parameter entries to perturb (:func:`parameter_keys`); other entries
            (buffers) are copied.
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
    """The policies of one batch (:meth:`MapElites.ask`).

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


class MapElites:
    """Runs MAP-Elites on a domain (see the module docstring).

    ``ask`` / ``evaluate`` / ``tell`` expose one batch's three steps (pyribs' ask-tell
    style); :meth:`step` does all three and :meth:`run` loops to the budget with logging
    and checkpoints into ``out_dir`` (``config.json``, ``metrics.csv`` with the same columns
    as MMPRL's, ``map/``, ``checkpoints/``).

    Args:
        config: The run's configuration.
        out_dir: Where the map, metrics and checkpoints go (needed by :meth:`run` and
            :meth:`checkpoint`; None is enough for ask / evaluate / tell).
    """

    def __init__(self, config: MapElitesConfig, *, out_dir: str | Path | None = None) -> None:
        self.config = config
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.domain = load_domain(config.domain)
        if config.domain not in NETWORK_PRESETS:
            raise ValueError(f"no network preset for domain {config.domain!r}; known: "
                             f"{sorted(NETWORK_PRESETS)}")
        self.network_config: NetworkConfig = NETWORK_PRESETS[config.domain]
        self.archive = GridArchive(
            self.domain.DESCRIPTOR_SPACE, network_config=self.network_config,
            domain=config.domain, config={"algorithm": "map_elites", **config.to_dict()})
        seeds = np.random.SeedSequence(config.seed).generate_state(3, dtype=np.uint32)
        actor_seed, env_seed, gen_seed = (int(s) for s in seeds)
        # The actor's own initial values are never used (only its layout and buffers); the
        # critic is the fixed, untrained critic every snapshot carries (module docstring).
        actor, critic = init_networks(self.network_config, actor_seed)
        self.actor_template = build_actor(self.network_config)
        self._template_params = TensorDict.from_module(actor).detach().clone()
        self._critic_params = TensorDict.from_module(critic).detach().clone()
        self._keys = parameter_keys(actor)
        self.generator = torch.Generator().manual_seed(gen_seed)
        pool = config.policies_per_batch * config.episodes_per_policy
        self._envs = BatchedDomainEnv(config.domain, pool, scenario=config.scenario,
                                      seed=env_seed, **config.task_kwargs).envs
        self.batches = 0
        self.policies = 0
        self.map_updates = 0
        self.env_steps = 0
        self.wall_time = 0.0

    # -- one batch --------------------------------------------------------------------
    def ask(self, n: int | None = None) -> Proposal:
        """The next ``n`` policies (default ``policies_per_batch``).

        Policy ``i`` (1-based) is sampled uniformly when ``i <= random_init_policies`` or
        the map is still empty, else it is a mutated uniform random elite.
        """
        cfg = self.config
        n = cfg.policies_per_batch if n is None else int(n)
        if not 1 <= n <= cfg.policies_per_batch:
            raise ValueError(f"ask: n must be in [1, policies_per_batch="
                             f"{cfg.policies_per_batch}], got {n}")
        index = self.policies + 1 + np.arange(n, dtype=np.int64)
        from_map = (index > cfg.random_init_policies) & (not self.archive.empty)
        params = self._template_params.expand(n).clone()
        parent_cells = np.full((n, len(self.archive.grid_shape)), -1, dtype=np.int64)
        if not from_map.all():
            rows = torch.as_tensor(np.flatnonzero(~from_map))
            params[rows] = random_parameters(self._template_params, self._keys, len(rows),
                                             low=cfg.init_low, high=cfg.init_high,
                                             generator=self.generator)
        if from_map.any():
            rows = torch.as_tensor(np.flatnonzero(from_map))
            sample = self.archive.sample(len(rows), generator=self.generator)
            params[rows] = mutate_parameters(sample.snapshots["actor"], self._keys,
                                             std=cfg.mutation_std, generator=self.generator)
            parent_cells[from_map] = sample.cells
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

    def tell(self, proposal: Proposal, result: EvaluationResult) -> AddResult:
        """Offers every episode of every policy to the map, in policy-major order."""
        e = self.config.episodes_per_policy
        k = len(proposal) * e
        if result.performance.shape != (k,):
            raise ValueError(f"tell: expected {k} episodes ({len(proposal)} policies x {e}), "
                             f"got {result.performance.shape[0]}")
        snapshots = TensorDict({
            "actor": proposal.params.repeat_interleave(e, dim=0),
            "critic": self._critic_params.expand(k),
        }, batch_size=[k])
        added = self.archive.add(snapshots, result.performance, result.raw_descriptor,
                                 agent_id=-1, iteration=np.repeat(proposal.index, e),
                                 map_update=self.map_updates + np.arange(1, k + 1))
        self.policies += len(proposal)
        self.map_updates += k
        self.env_steps += int(result.steps.sum())
        return added

    def step(self) -> dict[str, float]:
        """One batch: ask, evaluate, tell. Returns the batch's metric row."""
        start = time.perf_counter()
        cfg = self.config
        remaining = cfg.total_map_updates - self.map_updates
        n = max(1, min(cfg.policies_per_batch, math.ceil(remaining / cfg.episodes_per_policy)))
        proposal = self.ask(n)
        result = self.evaluate(proposal)
        added = self.tell(proposal, result)
        self.batches += 1
        self.wall_time += time.perf_counter() - start
        s = self.archive.stats
        return {"round": self.batches, "iteration": self.policies,
                "map_updates": self.map_updates, "env_steps": self.env_steps,
                "wall_time": round(self.wall_time, 3), "num_elites": s.num_elites,
                "coverage": s.coverage, "qd_score": s.qd_score, "obj_max": s.obj_max,
                "obj_mean": s.obj_mean, "obj_std": s.obj_std, "obj_p25": s.obj_p25,
                "obj_p50": s.obj_p50, "obj_p75": s.obj_p75,
                "round_best": float(np.max(result.performance)),
                "added": int(np.count_nonzero(np.asarray(added.status) > 0)),
                "switched": int(proposal.from_map.sum())}

    def done(self) -> bool:
        """Whether a budget (map updates or environment steps) is spent."""
        cfg = self.config
        return (self.map_updates >= cfg.total_map_updates
                or (cfg.total_env_steps is not None and self.env_steps >= cfg.total_env_steps))

    # -- the long run -----------------------------------------------------------------
    def run(self, *, progress: bool = True,
            callback: Callable[[dict[str, float]], None] | None = None) -> GridArchive:
        """Runs batches until a budget is spent, logging and checkpointing into ``out_dir``.

        ``metrics.csv`` gets MMPRL's columns (:data:`mmprl_rl.map_creation.driver.
        METRIC_FIELDS`): ``round`` is the batch, ``iteration`` the policies generated so
        far, ``switched`` the batch's policies mutated from an elite (MMPRL: agents that
        started from an elite), ``added`` the episodes that entered the map.

        Returns:
            The map (also saved to ``out_dir/map``).
        """
        if self.out_dir is None:
            raise ValueError("MapElites.run needs an out_dir")
        cfg = self.config
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(cfg.to_dict(), self.out_dir / "config.json")
        bar = tqdm(total=cfg.total_map_updates, initial=self.map_updates, disable=not progress,
                   desc=f"MAP-Elites {cfg.domain}", unit="upd")
        row: dict[str, float] | None = None
        try:
            while not self.done():
                row = self.step()
                bar.update(self.map_updates - bar.n)
                bar.set_postfix(elites=row["num_elites"], best=f"{row['obj_max'] or 0:.2f}")
                if cfg.log_every and self.batches % cfg.log_every == 0:
                    self._log(row)
                if cfg.checkpoint_every and self.batches % cfg.checkpoint_every == 0:
                    self.checkpoint()
                if callback is not None:
                    callback(row)
            if row is not None and (not cfg.log_every or self.batches % cfg.log_every):
                self._log(row)  # the last batch, when it was not a logging batch
            self.checkpoint()
            self.archive.save(self.out_dir / "map")
        finally:
            bar.close()
        return self.archive

    def _log(self, row: Mapping[str, float]) -> None:
        assert self.out_dir is not None
        append_metrics_row(self.out_dir / "metrics.csv", row, METRIC_FIELDS)

    # -- checkpoints --------------------------------------------------------------------
    def checkpoint(self) -> Path:
        """Writes ``out_dir/checkpoints/batch_<b>/`` (map, ``state.pt``) atomically.

        ``checkpoints/latest.json`` is replaced only after both are complete, so a crash
        at any point leaves the previous checkpoint in force. A resumed run is
        bit-identical to an uninterrupted one (the generator and every simulation's RNG
        are restored).
        """
        if self.out_dir is None:
            raise ValueError("MapElites.checkpoint needs an out_dir")
        def fill(target: Path) -> None:
            self.archive.save(target / "map")
            state = {"batches": self.batches, "policies": self.policies,
                     "map_updates": self.map_updates, "env_steps": self.env_steps,
                     "wall_time": self.wall_time, "generator": self.generator.get_state(),
                     "env_rng": [env.task.random.get_state() for env in self._envs],
                     "config": self.config.to_dict()}
            atomic_torch_save(state, target / "state.pt")

        return write_checkpoint_dir(self.out_dir / "checkpoints", f"batch_{self.batches:08d}",
                                    fill, {"batch": self.batches})

    @classmethod
    def resume(cls, out_dir: str | Path, **overrides: Any) -> MapElites:
        """Rebuilds a run from the last checkpoint in ``out_dir``.

        Args:
            out_dir: The run's directory.
            **overrides: Config fields to change (only budgets make sense:
                ``total_map_updates``, ``total_env_steps``).

        Raises:
            FileNotFoundError: ``out_dir`` holds no checkpoint.
        """
        out_dir = Path(out_dir)
        latest = latest_checkpoint(out_dir / "checkpoints")
        if latest is None:
            raise FileNotFoundError(f"no checkpoint to resume in {out_dir} (expected "
                                    f"{out_dir / 'checkpoints' / 'latest.json'})")
        state = torch.load(latest / "state.pt", weights_only=False)
        config = replace(MapElitesConfig.from_dict(state["config"]), **overrides)
        run = cls(config, out_dir=out_dir)
        run.archive = GridArchive.load(latest / "map", expected_domain=config.domain)
        for name in ("batches", "policies", "map_updates", "env_steps", "wall_time"):
            setattr(run, name, state[name])
        run.generator.set_state(state["generator"])
        for env, rng in zip(run._envs, state["env_rng"], strict=True):
            env.task.random.set_state(rng)
        truncate_metrics(out_dir / "metrics.csv", last_round=run.batches,
                         fieldnames=METRIC_FIELDS)
        return run
