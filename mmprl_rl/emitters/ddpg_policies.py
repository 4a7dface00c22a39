"""Standalone DDPG policies, the paper's adaptation baseline (Sec. IV-E-2): what is kept.

The paper trains eight DDPG agents with different seeds ("the actor, critic, and hyper
parameters are identical to what we use in MMPRL") and "select[s] the policy which
accumulates the most rewards as the single best policy, rather than the one found at the
end of training". The training is the standalone DDPG emitter
(:mod:`mmprl_rl.emitters.standalone_ddpg`) in the quality-diversity loop; this module
holds what it keeps and what ``recipes/adapt_eval.py --baselines`` reads:

* :class:`BestPolicyTracker`: per agent, the policy with the strictly highest score seen;
* the baseline-policy directory (:func:`save_baseline_policies`,
  :func:`load_baseline_policies`, :func:`read_baseline_meta`);
* :func:`evaluate_baseline_policies`: the crosses of the paper's Figs. 5 and 8.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule

from domains.common import load_domain
from mmprl_rl.checkpoint import atomic_torch_save, atomic_write_json, file_record
from mmprl_rl.networks import NetworkConfig, build_actor
from mmprl_rl.sim.evaluation import evaluate_actors

__all__ = [
    "BASELINE_FORMAT",
    "BaselineFormatError",
    "BestPolicyTracker",
    "evaluate_baseline_policies",
    "load_baseline_policies",
    "read_baseline_meta",
    "save_baseline_policies",
]

BASELINE_FORMAT = "mmprl_rl.ddpg_baseline_policies"
"""``format`` entry of a baseline directory's ``meta.json``."""
_FORMAT_VERSION = 2  # 2: a size and CRC-32 per policy file; 1 (no checksums) is still read
_READ_VERSIONS = (1, 2)


class BaselineFormatError(ValueError):
    """A path holds no usable baseline-policy directory: foreign or damaged ``meta.json``,
    another version or domain, a policy file that is truncated, corrupted or does not fit
    the network config. The message names the file."""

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

    def state_dict(self) -> dict[str, Any]:
        """The kept policies, their scores and info (for checkpoints)."""
        return {"best_score": self.best_score.copy(), "last_score": self.last_score.copy(),
                "params": [None if p is None else p.to_dict() for p in self.params],
                "info": [dict(i) for i in self.info], "updates": self.updates}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        if len(state["params"]) != self.num_agents:
            raise ValueError(f"tracker state holds {len(state['params'])} agents, this "
                             f"tracker {self.num_agents}")
        self.best_score = np.asarray(state["best_score"], dtype=np.float64).copy()
        self.last_score = np.asarray(state["last_score"], dtype=np.float64).copy()
        self.params = [None if p is None else TensorDict(p, batch_size=[])
                       for p in state["params"]]
        self.info = [dict(i) for i in state["info"]]
        self.updates = int(state["updates"])


def _scalar(value: Any) -> Any:
    return value.item() if hasattr(value, "item") else value


# -- the policy directory -------------------------------------------------------------------

def save_baseline_policies(path: str | Path, tracker: BestPolicyTracker, *, domain: str,
                           network_config: NetworkConfig, seeds: Sequence[int],
                           config: Mapping[str, Any] | None = None) -> Path:
    """Writes the kept policies of ``tracker`` as a baseline directory.

    Format (version 2)::

        <path>/meta.json      {"format": BASELINE_FORMAT, "version": 2, "domain": ...,
                               "network_config": NetworkConfig.to_dict(),
                               "selection": "...", "config": {...},
                               "policies": [{"name": "ddpg_seed0", "seed": 0,
                                             "file": "seed_0.pt", "bytes": ...,
                                             "crc32": ..., "eval_return": ...,
                                             "last_eval_return": ..., ...}, ...]}
        <path>/seed_<s>.pt    torch.save of TensorDict.from_module(actor).to_dict()
                              (a nested dict of tensors: loads with weights_only=True)

    Each file is written atomically, policy files before ``meta.json``; ``bytes`` and
    ``crc32`` are read back from the written file, and
    :func:`load_baseline_policies` checks them.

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
                        **file_record(path / name),
                        "eval_return": float(tracker.best_score[i]),
                        "last_eval_return": float(tracker.last_score[i]),
                        **tracker.info[i]})
    meta = {"format": BASELINE_FORMAT, "version": _FORMAT_VERSION, "domain": domain,
            "network_config": network_config.to_dict(),
            "selection": "max of the return (sum of rewards) of the noise-free evaluation "
                         "episode after every iteration; strictly higher replaces",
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
        BaselineFormatError: The file is not a baseline directory of version 1 or 2.
    """
    meta_path = _meta_path(Path(path))
    try:
        meta = json.loads(meta_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise BaselineFormatError(f"{str(meta_path)!r} is not valid JSON (truncated or "
                                  f"corrupted): {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != BASELINE_FORMAT:
        raise BaselineFormatError(
            f"{str(meta_path)!r} is not a baseline-policy directory (format "
            f"{meta.get('format') if isinstance(meta, dict) else None!r}, expected "
            f"{BASELINE_FORMAT!r})")
    if meta.get("version") not in _READ_VERSIONS:
        raise BaselineFormatError(f"{str(meta_path)!r} has format version "
                                  f"{meta.get('version')!r}; this library reads versions "
                                  f"{list(_READ_VERSIONS)}")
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

    Every policy file is checked against the size and CRC-32 that ``meta.json`` records
    for it before it is read (version 2; a version-1 directory records none, so only
    its tensors' keys and shapes are checked).

    Raises:
        FileNotFoundError: No baseline directory, or a policy file is missing.
        BaselineFormatError: Another format or version, another domain, a policy file of
            another size or CRC-32 than recorded (truncated or corrupted), or one that
            does not match the network config.
    """
    meta = read_baseline_meta(path)
    if expected_domain is not None and meta["domain"] != expected_domain:
        raise BaselineFormatError(f"baseline policies at {meta['_dir']!r} are for domain "
                                  f"{meta['domain']!r}, expected {expected_domain!r}")
    network_config = NetworkConfig.from_dict(meta["network_config"])
    out = []
    for entry in meta["policies"]:
        file = Path(meta["_dir"]) / entry["file"]
        if not file.is_file():
            raise FileNotFoundError(f"baseline policy file {str(file)!r} listed in meta.json "
                                    f"is missing")
        if meta["version"] >= 2:
            _check_policy_file(file, entry)
        try:
            data = torch.load(file, weights_only=True, map_location="cpu")
        except Exception as err:  # torch raises many types on a damaged file
            raise BaselineFormatError(f"cannot read baseline policy file {str(file)!r}: "
                                      f"{err}") from err
        actor = build_actor(network_config)
        live = TensorDict.from_module(actor)
        params = TensorDict(data, batch_size=[])
        if set(params.keys(True, True)) != set(live.keys(True, True)) or any(
                params[k].shape != live[k].shape for k in live.keys(True, True)):
            raise BaselineFormatError(f"{str(file)!r} does not match the actor of network "
                                      f"config {network_config}")
        params.to_module(actor)
        actor.eval()
        out.append((str(entry["name"]), actor))
    return out


def _check_policy_file(file: Path, entry: Mapping[str, Any]) -> None:
    size = file.stat().st_size
    if size != entry.get("bytes"):
        raise BaselineFormatError(f"baseline policy file {str(file)!r} has {size} bytes, "
                                  f"meta.json records {entry.get('bytes')!r} (truncated or "
                                  f"modified)")
    if file_record(file)["crc32"] != entry.get("crc32"):
        raise BaselineFormatError(f"baseline policy file {str(file)!r} fails its CRC-32 "
                                  f"check (corrupted or modified since it was saved)")


def evaluate_baseline_policies(policies: Sequence[tuple[str, TensorDictModule]], domain: str,
                               scenario: str = "N", *, episodes: int = 1, seed: int = 0,
                               max_steps: int | None = None) -> dict[str, float]:
    """Mean distance of each baseline policy in a scenario (the crosses of Figs. 5 and 8).

    All policies run in lockstep (:func:`~mmprl_rl.sim.evaluation.evaluate_actors`); episode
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
    from mmprl_rl.sim.envs import make_dm_env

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
