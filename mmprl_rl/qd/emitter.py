"""What an emitter is: the part of a quality-diversity run that makes new candidates.

MAP-Elites (paper Sec. II-B-1) repeats: pick parents from the map, vary them, evaluate
the offspring, offer them to the map. MMPRL (Sec. III-C, Algorithm 1) keeps that loop
and replaces the random variation by DDPG. Here the loop (:class:`~mmprl_rl.qd.QDLoop`)
owns the map, the budget, metrics and checkpoints; an :class:`Emitter` owns everything
between "the map as it stands" and "evaluated candidates": its parent selection, its
variation operator (DDPG agents, Gaussian mutation, ...), its simulations and its RNGs.
This is the split of QDax's ``MAPElites(scoring_fn, emitter, metrics_fn)`` and of pyribs'
archive / emitter / scheduler.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDictBase

if TYPE_CHECKING:
    from mmprl_rl.archive import AddResult, GridArchive
    from mmprl_rl.networks import NetworkConfig

__all__ = ["COUNT_STATS", "Candidates", "Emitter", "Remeasured"]

COUNT_STATS = frozenset({"physics_errors", "agents_restored", "children_confirmed",
                         "elites_remeasured", "challengers_held", "challengers_measured",
                         "challengers_dropped"})
"""Training statistics that are counts: summed, not averaged, across producers."""


@dataclass(frozen=True)
class Remeasured:
    """Elites of the map as it stood before the round, measured again by fresh episodes;
    the loop stores the measures before it offers the round's candidates
    (:meth:`~mmprl_rl.archive.GridArchive.remeasure`).

    Attributes:
        cells: ``(m, ndim)`` grid coordinates of the elites.
        performance: ``(m,)`` the median distance of each elite's fresh episodes.
        episodes: How many fresh episodes each median is of.
    """

    cells: np.ndarray
    performance: np.ndarray
    episodes: int

    def __len__(self) -> int:
        return int(len(self.performance))


@dataclass
class Candidates:
    """Evaluated candidates an emitter offers to the map, in the order they enter it.

    Attributes:
        snapshots: TensorDict of batch ``[n]`` with ``"actor"`` and ``"critic"`` params.
        performance: Forward distance of each candidate (m), ``(n,)``.
        raw_descriptor: Raw behaviour descriptor of each, ``(n, d)``.
        episode_return: Return of each evaluation episode, ``(n,)``.
        env_steps: Environment steps the candidates cost (training + evaluation).
        agent_id: Producer of each candidate, ``(n,)``: an agent index, or -1 for none
            (an iso+line child, a Gaussian mutant), -2 a policy-gradient child and -3 the
            greedy actor (:mod:`mmprl_rl.emitters.policy_gradient`).
        iteration: The producer's iteration (or the policy's number) per candidate.
        from_map: How many of the candidates descend from an elite drawn from the map
            this round (MMPRL: agents that switched; MAP-Elites: mutated policies).
        train_stats: Mean losses etc. of the round's training, per name.
        remeasured: Elites of the map measured again this round, if any.
        measured_episodes: Per candidate, how many fresh episodes its performance is the
            median of, stored with it as the elite's ``remeasured_episodes`` (None: every
            candidate is its one entry episode, 0; :mod:`mmprl_rl.emitters.challengers`).
    """

    snapshots: TensorDictBase
    performance: np.ndarray
    raw_descriptor: np.ndarray
    episode_return: np.ndarray
    env_steps: int
    agent_id: np.ndarray
    iteration: np.ndarray
    from_map: int = 0
    train_stats: dict[str, float] = field(default_factory=dict)
    remeasured: Remeasured | None = None
    measured_episodes: np.ndarray | None = None

    def __len__(self) -> int:
        return int(len(self.performance))

    @classmethod
    def concatenate(cls, parts: Sequence[Candidates]) -> Candidates:
        """Joins the candidates of several producers, in the order given.

        ``env_steps``, ``from_map`` and the counts in :data:`COUNT_STATS` add up; every
        other training statistic is the mean over the parts that report it, weighted by
        their number of candidates. At most one part may carry ``remeasured`` elites.

        Raises:
            ValueError: If ``parts`` is empty, or several carry remeasured elites.
        """
        if not parts:
            raise ValueError("Candidates.concatenate needs at least one part")
        remeasured = [p.remeasured for p in parts if p.remeasured is not None]
        if len(remeasured) > 1:
            raise ValueError("Candidates.concatenate: only one part may remeasure elites")
        sizes = [len(p) for p in parts]
        measured = None
        if any(p.measured_episodes is not None for p in parts):
            measured = np.concatenate([np.zeros(n, np.int64) if p.measured_episodes is None
                                       else np.asarray(p.measured_episodes, np.int64)
                                       for p, n in zip(parts, sizes, strict=True)])
        stats: dict[str, float] = {}
        for key in sorted({k for p in parts for k in p.train_stats}):
            weighted = [(p.train_stats[key], n) for p, n in zip(parts, sizes, strict=True)
                        if key in p.train_stats]
            if key in COUNT_STATS:
                stats[key] = float(sum(v for v, _ in weighted))
            else:
                stats[key] = sum(v * n for v, n in weighted) / sum(n for _, n in weighted)
        return cls(snapshots=torch.cat([p.snapshots for p in parts]),
                   performance=np.concatenate([p.performance for p in parts]),
                   raw_descriptor=np.concatenate([p.raw_descriptor for p in parts]),
                   episode_return=np.concatenate([p.episode_return for p in parts]),
                   env_steps=sum(int(p.env_steps) for p in parts),
                   agent_id=np.concatenate([p.agent_id for p in parts]),
                   iteration=np.concatenate([p.iteration for p in parts]),
                   from_map=sum(int(p.from_map) for p in parts), train_stats=stats,
                   remeasured=remeasured[0] if remeasured else None,
                   measured_episodes=measured)


class Emitter(abc.ABC):
    """Produces evaluated candidates from the map; owns its parent selection.

    Subclasses implement :meth:`ask` and, to be resumable, :meth:`state_dict` /
    :meth:`load_state_dict`; the other hooks have defaults that do nothing.
    ``examples/custom_emitter.py`` writes one in a single file.

    Attributes:
        network_config: The architecture of the snapshots it produces (stored with the
            map).
        name: Shown in the progress bar.
    """

    network_config: NetworkConfig
    name: str = "QD"

    @abc.abstractmethod
    def ask(self, archive: GridArchive, *, max_candidates: int) -> Candidates:
        """One round: select parents from ``archive``, vary, evaluate.

        Args:
            archive: The map as it stands (read it; the loop inserts the result).
            max_candidates: What is left of the run's map-update budget; an emitter
                whose rounds have a fixed size (one candidate per agent) may ignore it.
        """

    def tell(self, candidates: Candidates, result: AddResult) -> None:
        """Hears what the map did with the candidates (default: nothing)."""
        return None

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-exactly (networks, optimisers, RNGs)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        return None

    def save_outputs(self, out_dir: Path) -> None:
        """Writes products of its own beside the map at the end of a run (default: none)."""
        return None

    def summary(self) -> dict[str, Any]:
        """Numbers for the run's closing summary (default: none)."""
        return {}

    def close(self) -> None:
        """Releases processes and simulations."""
        return None
