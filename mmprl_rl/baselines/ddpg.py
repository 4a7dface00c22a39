"""Standalone DDPG policies, the paper's adaptation baseline (Sec. IV-E-2).

The paper trains eight DDPG agents with different seeds ("the actor, critic, and hyper
parameters are identical to what we use in MMPRL") for 20,000 (hexapod) / 30,000
(Walker2D) episodes each, "however, we now select the policy which accumulates the most
rewards as the single best policy, rather than the one found at the end of training".

Here:

* **Agents**: the same DDPG as MMPRL's agents, run as one
  :class:`~mmprl_rl.agents.DDPGEnsemble` of ``num_seeds`` independent agents (seed ``i``
  = ``seed + i``; per agent the same maths, replay buffer, noise schedule and seeded
  generators as a lone :class:`~mmprl_rl.agents.DDPGAgent`, tested in
  tests/test_agents.py), on a :class:`~mmprl_rl.envs.BatchedDomainEnv` with one training
  simulation per agent, driven by a TorchRL ``Collector``. Every
  ``steps_per_update_block`` steps per agent: one block of updates (as MMPRL's agents).
* **Which return selects the policy**: every ``eval_every`` update blocks (and once at
  the end), each agent's current actor runs ``eval_episodes`` *noise-free* episodes in
  its own evaluation simulations (own initial-state noise); the selection score is the
  mean undiscounted return (sum of the task's rewards) of those episodes. The training
  episodes' returns are not used: they carry exploration noise and belong to a policy
  that changes during the episode. An agent's kept policy is replaced only by a strictly
  higher score (the earliest wins ties). The evaluation's distance is recorded too, but
  does not select.
* **Budget**: all agents step in lockstep, so they train for the same number of
  environment steps. The run stops at the first block boundary where every agent has
  finished at least ``episodes`` training episodes, or after ``frames`` steps per agent,
  whichever comes first (an agent that falls more often finishes more episodes).

Output (``out_dir``): ``config.json``, ``evaluations.csv`` (one row per evaluation and
agent) and ``policies/`` (the baseline-policy format, :func:`save_baseline_policies`),
rewritten after every evaluation that improved a kept policy, so a killed run still leaves
the best policies found so far.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tqdm.auto import tqdm

from mmprl_rl.agents import DDPGEnsemble, ddpg_preset
from mmprl_rl.checkpoint import atomic_torch_save, atomic_write_json
from mmprl_rl.envs import BatchedDomainEnv, load_domain
from mmprl_rl.evaluation import evaluate_actors
from mmprl_rl.networks import NETWORK_PRESETS, NetworkConfig, build_actor

__all__ = [
    "BASELINE_FORMAT",
    "DDPG_BASELINE_PRESETS",
    "BestPolicyTracker",
    "DDPGBaselineConfig",
    "DDPGBaselines",
    "ddpg_baseline_preset",
    "evaluate_baseline_policies",
    "load_baseline_policies",
    "read_baseline_meta",
    "save_baseline_policies",
]

BASELINE_FORMAT = "mmprl_rl.ddpg_baseline_policies"
"""``format`` entry of a baseline directory's ``meta.json`` (version 1)."""
_FORMAT_VERSION = 1

EVAL_FIELDS = ("evaluation", "block", "env_steps", "agent", "seed", "episodes",
               "eval_return", "eval_performance", "best_return", "kept", "train_return",
               "wall_time")


@dataclass(frozen=True)
class DDPGBaselineConfig:
    """Everything a standalone-DDPG baseline run depends on; saved beside the policies.

    Attributes:
        domain: Domain name.
        num_seeds: Independent agents (paper: 8).
        seed: Agent ``i`` uses seed ``seed + i``; the simulations' seeds derive from it.
        episodes: Training episodes per agent (paper: 30,000 Walker2D / 20,000 hexapod);
            None: no episode budget.
        frames: Environment steps per agent; None: no step budget. At least one of
            ``episodes`` and ``frames`` must be given.
        eval_every: Update blocks between two noise-free evaluations.
        eval_episodes: Noise-free episodes per evaluation (their mean return selects).
        eval_max_steps: Cap of the evaluation episodes (None: the domain's
            ``EPISODE_STEPS``).
        scenario: Training scenario (the paper: the intact robot, ``"N"``).
        task_kwargs: Extra arguments of the domain's ``load`` (hexapod: the stairs).
        ddpg_preset: DDPG preset of the agents (``"paper"`` or ``"fast"``).
        ddpg_overrides: Field overrides of that preset.
    """

    domain: str = "walker2d"
    num_seeds: int = 8
    seed: int = 0
    episodes: int | None = 30_000
    frames: int | None = None
    eval_every: int = 10
    eval_episodes: int = 1
    eval_max_steps: int | None = None
    scenario: str = "N"
    task_kwargs: dict[str, Any] = field(default_factory=dict)
    ddpg_preset: str = "paper"
    ddpg_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("num_seeds", "eval_every", "eval_episodes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DDPGBaselineConfig.{name} must be >= 1, got "
                                 f"{getattr(self, name)}")
        if self.episodes is None and self.frames is None:
            raise ValueError("DDPGBaselineConfig needs a budget: episodes or frames (or both)")
        for name in ("episodes", "frames", "eval_max_steps"):
            value = getattr(self, name)
            if value is not None and int(value) < 1:
                raise ValueError(f"DDPGBaselineConfig.{name} must be >= 1 or None, got "
                                 f"{value}")

    @property
    def seeds(self) -> list[int]:
        """The agents' seeds."""
        return [self.seed + i for i in range(self.num_seeds)]

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DDPGBaselineConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"DDPGBaselineConfig.from_dict: unknown keys {sorted(unknown)};"
                             f" allowed: {sorted(cls.__dataclass_fields__)}")
        return cls(**dict(data))


_SMOKE_DDPG = {"updates_per_block": 5, "batch_size": 32, "warmup_steps": 100,
               "buffer_size": 10_000, "steps_per_update_block": 100}

DDPG_BASELINE_PRESETS: dict[str, dict[str, DDPGBaselineConfig]] = {
    "walker2d": {
        "smoke": DDPGBaselineConfig(domain="walker2d", num_seeds=2, episodes=None, frames=400,
                                    eval_every=1, eval_max_steps=200, ddpg_preset="fast",
                                    ddpg_overrides=_SMOKE_DDPG),
        # 8 agents x 150,000 steps with the fast DDPG preset (MMPRL's demo agents).
        "demo": DDPGBaselineConfig(domain="walker2d", episodes=None, frames=150_000,
                                   eval_every=5, ddpg_preset="fast",
                                   ddpg_overrides={"buffer_size": 300_000}),
        "paper": DDPGBaselineConfig(domain="walker2d", episodes=30_000, eval_every=10),
    },
    "hexapod": {
        "smoke": DDPGBaselineConfig(domain="hexapod", num_seeds=2, episodes=None, frames=150,
                                    eval_every=1, eval_max_steps=100,
                                    task_kwargs={"terrain": "stairs"}, ddpg_preset="fast",
                                    ddpg_overrides={**_SMOKE_DDPG, "batch_size": 16,
                                                    "steps_per_update_block": 50,
                                                    "warmup_steps": 50}),
        "demo": DDPGBaselineConfig(domain="hexapod", episodes=None, frames=60_000,
                                   eval_every=5, task_kwargs={"terrain": "stairs"},
                                   ddpg_preset="fast", ddpg_overrides={"buffer_size": 300_000}),
        "paper": DDPGBaselineConfig(domain="hexapod", episodes=20_000, eval_every=10,
                                    task_kwargs={"terrain": "stairs"}),
    },
}
"""Per domain: ``smoke`` (seconds, for tests), ``demo`` (the default) and ``paper``."""


def ddpg_baseline_preset(domain: str, name: str, **overrides: Any) -> DDPGBaselineConfig:
    """Returns a preset, optionally with fields replaced.

    Raises:
        ValueError: For an unknown domain or preset name.
    """
    if domain not in DDPG_BASELINE_PRESETS:
        raise ValueError(f"no DDPG-baseline presets for domain {domain!r}; known: "
                         f"{sorted(DDPG_BASELINE_PRESETS)}")
    if name not in DDPG_BASELINE_PRESETS[domain]:
        raise ValueError(f"unknown preset {name!r} for {domain}; known: "
                         f"{sorted(DDPG_BASELINE_PRESETS[domain])}")
    return replace(DDPG_BASELINE_PRESETS[domain][name], **overrides)


# -- best-not-last selection ----------------------------------------------------------------

class BestPolicyTracker:
    """Keeps, per agent, the policy with the highest evaluation score seen so far.

    A policy replaces the kept one only when its score is strictly higher (the earliest
    of equal scores is kept). The kept parameters are cloned, so training on does not
    change them.

    Args:
        num_agents: Number of agents.
    """

    def __init__(self, num_agents: int) -> None:
        if int(num_agents) < 1:
            raise ValueError(f"BestPolicyTracker needs num_agents >= 1, got {num_agents}")
        self.num_agents = int(num_agents)
        self.best_score = np.full(self.num_agents, -np.inf)
        self.params: list[TensorDict | None] = [None] * self.num_agents
        self.info: list[dict[str, Any]] = [{} for _ in range(self.num_agents)]
        self.last_score = np.full(self.num_agents, np.nan)
        self.updates = 0

    def update(self, scores: Sequence[float] | np.ndarray, params: TensorDictBase,
               **info: Sequence[Any] | np.ndarray) -> np.ndarray:
        """Offers every agent's current policy.

        Args:
            scores: Evaluation score of each agent's policy, ``(num_agents,)``.
            params: Stacked actor parameters, batch ``[num_agents]``.
            **info: Per-agent values stored with a kept policy (e.g. ``block=...``).

        Returns:
            Boolean mask of the agents whose kept policy changed.
        """
        scores = np.asarray(scores, dtype=np.float64)
        if scores.shape != (self.num_agents,):
            raise ValueError(f"scores must have shape ({self.num_agents},), got {scores.shape}")
        if params.batch_size[:1] != torch.Size([self.num_agents]):
            raise ValueError(f"params must have batch size [{self.num_agents}], got "
                             f"{list(params.batch_size)}")
        if not np.all(np.isfinite(scores)):
            raise ValueError(f"scores must be finite, got {scores}")
        improved = scores > self.best_score
        for i in np.flatnonzero(improved):
            self.best_score[i] = scores[i]
            self.params[i] = params[int(i)].detach().apply(
                lambda t: t.clone(memory_format=torch.contiguous_format))
            self.info[i] = {k: _scalar(np.asarray(v)[i]) for k, v in info.items()}
        self.last_score = scores.copy()
        self.updates += 1
        return improved


def _scalar(value: Any) -> Any:
    return value.item() if hasattr(value, "item") else value


# -- the policy directory -------------------------------------------------------------------

def save_baseline_policies(path: str | Path, tracker: BestPolicyTracker, *, domain: str,
                           network_config: NetworkConfig, seeds: Sequence[int],
                           config: Mapping[str, Any] | None = None) -> Path:
    """Writes the kept policies of ``tracker`` as a baseline directory.

    Format (version 1)::

        <path>/meta.json      {"format": BASELINE_FORMAT, "version": 1, "domain": ...,
                               "network_config": NetworkConfig.to_dict(),
                               "selection": "...", "config": {...},
                               "policies": [{"name": "ddpg_seed0", "seed": 0,
                                             "file": "seed_0.pt", "eval_return": ...,
                                             "last_eval_return": ..., ...}, ...]}
        <path>/seed_<s>.pt    torch.save of TensorDict.from_module(actor).to_dict()
                              (a nested dict of tensors: loads with weights_only=True)

    Each file is written atomically, policy files before ``meta.json``.

    Raises:
        ValueError: An agent has no kept policy yet.
    """
    path = Path(path)
    if len(seeds) != tracker.num_agents:
        raise ValueError(f"{tracker.num_agents} agents need {tracker.num_agents} seeds, got "
                         f"{len(seeds)}")
    entries = []
    for i, seed in enumerate(seeds):
        params = tracker.params[i]
        if params is None:
            raise ValueError(f"agent {i} (seed {seed}) has no kept policy yet: evaluate first")
        name = f"seed_{int(seed)}.pt"
        atomic_torch_save(params.to_dict(), path / name)
        entries.append({"name": f"ddpg_seed{int(seed)}", "seed": int(seed), "file": name,
                        "eval_return": float(tracker.best_score[i]),
                        "last_eval_return": float(tracker.last_score[i]),
                        **tracker.info[i]})
    meta = {"format": BASELINE_FORMAT, "version": _FORMAT_VERSION, "domain": domain,
            "network_config": network_config.to_dict(),
            "selection": "max over periodic noise-free evaluations of the mean episode "
                         "return (sum of rewards); strictly higher replaces",
            "config": dict(config or {}), "policies": entries}
    atomic_write_json(meta, path / "meta.json")
    return path


def _meta_path(path: Path) -> Path:
    for candidate in (path / "meta.json", path / "policies" / "meta.json"):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"no baseline policies at {str(path)!r}: expected "
                            f"{str(path / 'meta.json')!r} (or a run directory with "
                            f"policies/meta.json, as recipes/ddpg_baselines.py writes)")


def read_baseline_meta(path: str | Path) -> dict[str, Any]:
    """The ``meta.json`` of a baseline directory (or of a run directory's ``policies/``).

    Raises:
        FileNotFoundError: No baseline directory at ``path``.
        ValueError: The file is not a version-1 baseline directory.
    """
    meta_path = _meta_path(Path(path))
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{str(meta_path)!r} is not valid JSON: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != BASELINE_FORMAT:
        raise ValueError(f"{str(meta_path)!r} is not a baseline-policy directory (format "
                         f"{meta.get('format') if isinstance(meta, dict) else None!r}, "
                         f"expected {BASELINE_FORMAT!r})")
    if meta.get("version") != _FORMAT_VERSION:
        raise ValueError(f"{str(meta_path)!r} has format version {meta.get('version')!r}; "
                         f"this library reads version {_FORMAT_VERSION}")
    meta["_dir"] = str(meta_path.parent)
    return meta


def load_baseline_policies(path: str | Path, *, expected_domain: str | None = None
                           ) -> list[tuple[str, TensorDictModule]]:
    """Loads the standalone DDPG policies of a baseline directory (for ``adapt_eval``).

    Args:
        path: The ``policies/`` directory, or the run directory holding it.
        expected_domain: If given, the directory must be for this domain.

    Returns:
        ``[(name, actor), ...]`` in seed order; each actor a TorchRL TensorDictModule
        (``"observation" -> "action"``) in eval mode, as :func:`~mmprl_rl.networks.
        build_actor` builds it.

    Raises:
        FileNotFoundError: No baseline directory, or a policy file is missing.
        ValueError: Another format or version, another domain, or a policy file that does
            not match the network config.
    """
    meta = read_baseline_meta(path)
    if expected_domain is not None and meta["domain"] != expected_domain:
        raise ValueError(f"baseline policies at {meta['_dir']!r} are for domain "
                         f"{meta['domain']!r}, expected {expected_domain!r}")
    network_config = NetworkConfig.from_dict(meta["network_config"])
    out = []
    for entry in meta["policies"]:
        file = Path(meta["_dir"]) / entry["file"]
        if not file.is_file():
            raise FileNotFoundError(f"baseline policy file {str(file)!r} listed in meta.json "
                                    f"is missing")
        data = torch.load(file, weights_only=True, map_location="cpu")
        actor = build_actor(network_config)
        live = TensorDict.from_module(actor)
        params = TensorDict(data, batch_size=[])
        if set(params.keys(True, True)) != set(live.keys(True, True)) or any(
                params[k].shape != live[k].shape for k in live.keys(True, True)):
            raise ValueError(f"{str(file)!r} does not match the actor of network config "
                             f"{network_config}")
        params.to_module(actor)
        actor.eval()
        out.append((str(entry["name"]), actor))
    return out


def evaluate_baseline_policies(policies: Sequence[tuple[str, TensorDictModule]], domain: str,
                               scenario: str = "N", *, episodes: int = 1, seed: int = 0,
                               max_steps: int | None = None) -> dict[str, float]:
    """Mean distance of each baseline policy in a scenario (the crosses of Figs. 5 and 8).

    All policies run in lockstep (:func:`~mmprl_rl.evaluation.evaluate_actors`); episode
    ``j`` of every policy starts from the initial state of task seed ``seed + j``, so the
    policies are compared on the same initial states.

    Args:
        policies: ``[(name, actor)]`` as :func:`load_baseline_policies` returns.
        domain: Domain name.
        scenario: Scenario name (e.g. ``"L3"``).
        episodes: Episodes per policy (their distances are averaged).
        seed: Seed of the first episode's initial state.
        max_steps: Episode cap (None: the domain's episode length).

    Returns:
        ``{name: mean distance (m)}`` in the order of ``policies``.
    """
    from mmprl_rl.envs import make_dm_env

    if not policies:
        raise ValueError("evaluate_baseline_policies needs at least one policy")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    module = load_domain(domain)
    params = torch.stack([TensorDict.from_module(actor).detach() for _, actor in policies])
    params = params.repeat_interleave(episodes, dim=0)
    envs = [make_dm_env(domain, scenario=scenario, seed=seed + j)
            for _ in policies for j in range(episodes)]
    result = evaluate_actors(policies[0][1], params, envs, module, max_steps=max_steps)
    means = result.performance.reshape(len(policies), episodes).mean(axis=1)
    return {name: float(m) for (name, _), m in zip(policies, means, strict=True)}


# -- the run ----------------------------------------------------------------------------------

class DDPGBaselines:
    """Trains the standalone DDPG agents and keeps each one's best policy.

    Args:
        config: The run's configuration.
        out_dir: Where ``config.json``, ``evaluations.csv`` and ``policies/`` go.
    """

    def __init__(self, config: DDPGBaselineConfig, *, out_dir: str | Path) -> None:
        from torchrl.collectors import Collector

        self.config = config
        self.out_dir = Path(out_dir)
        self.domain = load_domain(config.domain)
        if config.domain not in NETWORK_PRESETS:
            raise ValueError(f"no network preset for domain {config.domain!r}; known: "
                             f"{sorted(NETWORK_PRESETS)}")
        self.network_config = NETWORK_PRESETS[config.domain]
        self.ddpg = ddpg_preset(config.ddpg_preset, **config.ddpg_overrides)
        n = config.num_seeds
        self.ensemble = DDPGEnsemble(self.ddpg, self.network_config, n, seeds=config.seeds)
        spawned = np.random.SeedSequence(config.seed).spawn(2)
        train_seed, eval_seed = (int(s.generate_state(1)[0]) for s in spawned)
        self.train_env = BatchedDomainEnv(config.domain, n, scenario=config.scenario,
                                          seed=train_seed, **config.task_kwargs)
        self.eval_envs = BatchedDomainEnv(config.domain, n * config.eval_episodes,
                                          scenario=config.scenario, seed=eval_seed,
                                          **config.task_kwargs).envs
        self.block = self.ddpg.steps_per_update_block
        self.collector = Collector(self.train_env, self.ensemble.exploration_policy,
                                   frames_per_batch=n * self.block, total_frames=-1,
                                   auto_register_policy_transforms=False)
        self.actor_template = build_actor(self.network_config)
        self.tracker = BestPolicyTracker(n)
        self.blocks = 0
        self.evaluations = 0
        self.frames = 0  # per agent
        self.wall_time = 0.0
        self._running = np.zeros(n)
        self._finished: list[list[float]] = [[] for _ in range(n)]

    def done(self) -> bool:
        """Whether the budget (episodes and/or frames per agent) is spent."""
        cfg = self.config
        if cfg.frames is not None and self.frames >= cfg.frames:
            return True
        return cfg.episodes is not None and int(self.ensemble.episodes.min()) >= cfg.episodes

    def _track_returns(self, batch: TensorDictBase) -> None:
        rewards = batch.get(("next", "reward")).reshape(self.config.num_seeds, -1).numpy()
        dones = batch.get(("next", "done")).reshape(self.config.num_seeds, -1).numpy()
        for i in range(self.config.num_seeds):
            for r, d in zip(rewards[i], dones[i], strict=True):
                self._running[i] += float(r)
                if d:
                    self._finished[i].append(self._running[i])
                    self._running[i] = 0.0

    def evaluate(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free evaluation of every agent's current actor.

        Returns:
            Mean episode return and mean distance per agent over ``eval_episodes``.
        """
        e = self.config.eval_episodes
        params = self.ensemble.actor_params.detach().repeat_interleave(e, dim=0)
        result = evaluate_actors(self.actor_template, params, self.eval_envs, self.domain,
                                 max_steps=self.config.eval_max_steps)
        n = self.config.num_seeds
        return (result.episode_return.reshape(n, e).mean(axis=1),
                result.performance.reshape(n, e).mean(axis=1))

    def _evaluate_and_keep(self) -> None:
        scores, performance = self.evaluate()
        n = self.config.num_seeds
        episodes = self.ensemble.episodes.numpy().copy()
        improved = self.tracker.update(
            scores, self.ensemble.actor_params, eval_performance=performance,
            block=np.full(n, self.blocks), env_steps=np.full(n, self.frames),
            episodes=episodes, evaluation=np.full(n, self.evaluations + 1))
        self.evaluations += 1
        rows = []
        for i, seed in enumerate(self.config.seeds):
            train = self._finished[i]
            rows.append({"evaluation": self.evaluations, "block": self.blocks,
                         "env_steps": self.frames, "agent": i, "seed": seed,
                         "episodes": int(episodes[i]), "eval_return": float(scores[i]),
                         "eval_performance": float(performance[i]),
                         "best_return": float(self.tracker.best_score[i]),
                         "kept": bool(improved[i]),
                         "train_return": float(np.mean(train)) if train else "",
                         "wall_time": round(self.wall_time, 3)})
            self._finished[i] = []
        path = self.out_dir / "evaluations.csv"
        new = not path.exists()
        with open(path, "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=EVAL_FIELDS)
            if new:
                writer.writeheader()
            writer.writerows(rows)
        if improved.any():
            self.save_policies()

    def save_policies(self) -> Path:
        """Writes the kept policies to ``out_dir/policies`` (:func:`save_baseline_policies`)."""
        return save_baseline_policies(self.out_dir / "policies", self.tracker,
                                      domain=self.config.domain,
                                      network_config=self.network_config,
                                      seeds=self.config.seeds, config=self.config.to_dict())

    def run(self, *, progress: bool = True,
            callback: Callable[[DDPGBaselines], None] | None = None) -> BestPolicyTracker:
        """Trains until the budget is spent, evaluating every ``eval_every`` blocks.

        Returns:
            The tracker with every agent's kept policy (also in ``out_dir/policies``).
        """
        cfg = self.config
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json({**cfg.to_dict(), "ddpg": self.ddpg.to_dict()},
                          self.out_dir / "config.json")
        bar = tqdm(total=cfg.frames, disable=not progress, unit="step",
                   desc=f"DDPG baselines {cfg.domain} x{cfg.num_seeds}")
        batches = iter(self.collector)
        evaluated_at = -1
        start = time.perf_counter() - self.wall_time
        try:
            while not self.done():
                batch = next(batches)
                self._track_returns(batch)
                self.ensemble.observe(batch)
                if self.ensemble.ready():
                    self.ensemble.train_block()
                self.blocks += 1
                self.frames += self.block
                self.wall_time = time.perf_counter() - start
                if self.blocks % cfg.eval_every == 0:
                    self._evaluate_and_keep()
                    evaluated_at = self.blocks
                self.wall_time = time.perf_counter() - start
                bar.update(self.block)
                bar.set_postfix(episodes=int(self.ensemble.episodes.min()),
                                best=f"{np.max(self.tracker.best_score):.1f}")
                if callback is not None:
                    callback(self)
            if evaluated_at != self.blocks:
                self._evaluate_and_keep()  # the final policies are candidates too
        finally:
            bar.close()
            self.collector.shutdown()
        self.save_policies()
        return self.tracker
