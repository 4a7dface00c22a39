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

__all__ = ["COUNT_STATS", "Candidates", "Emitter", "Offspring", "OffspringEmitter"]

COUNT_STATS = frozenset({"physics_errors", "agents_restored"})
"""Training statistics that are counts: summed, not averaged, across producers."""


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
            (an offspring of the map's elites: an iso+line child, a Gaussian mutant).
        iteration: The producer's iteration (or the policy's number) per candidate.
        from_map: How many of the candidates descend from an elite drawn from the map
            this round (MMPRL: agents that switched; MAP-Elites: mutated policies).
        train_stats: Mean losses etc. of the round's training, per name.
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

    def __len__(self) -> int:
        return int(len(self.performance))

    @classmethod
    def concatenate(cls, parts: Sequence[Candidates]) -> Candidates:
        """Joins the candidates of several producers, in the order given.

        ``env_steps``, ``from_map`` and the counts in :data:`COUNT_STATS` add up; every
        other training statistic is the mean over the parts that report it, weighted by
        their number of candidates.

        Raises:
            ValueError: If ``parts`` is empty.
        """
        if not parts:
            raise ValueError("Candidates.concatenate needs at least one part")
        sizes = [len(p) for p in parts]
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
                   from_map=sum(int(p.from_map) for p in parts), train_stats=stats)


@dataclass
class Offspring:
    """Policies an emitter asks the run to evaluate (:class:`OffspringEmitter`).

    Attributes:
        snapshots: TensorDict of batch ``[n]`` with ``"actor"`` and ``"critic"`` params
            (the critic is stored with the elite, for an agent that later starts there).
        iteration: The emitter's round (or each policy's number), a scalar or ``(n,)``.
        episodes: Noise-free episodes per policy; each is offered as its median one
            (:func:`~mmprl_rl.sim.evaluation.median_episode`).
        from_map: How many descend from an elite drawn from the map (default: all).
    """

    snapshots: TensorDictBase
    iteration: int | np.ndarray
    episodes: int = 1
    from_map: int | None = None

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"Offspring.episodes must be >= 1, got {self.episodes}")

    def __len__(self) -> int:
        return int(self.snapshots.batch_size[0])


class Emitter(abc.ABC):
    """Produces evaluated candidates from the map; owns its parent selection.

    Subclasses implement :meth:`ask` and, to be resumable, :meth:`state_dict` /
    :meth:`load_state_dict`; the other hooks have defaults that do nothing. An emitter
    that only varies elites and leaves the episodes to the run is an
    :class:`OffspringEmitter`. ``examples/custom_emitter.py`` writes one in a single file.

    Attributes:
        network_config: The architecture of the snapshots it produces (stored with the
            map).
        name: Shown in the progress bar.
        observes_episodes: Whether :meth:`observe_episodes` wants the transitions of the
            offspring episodes the run evaluates (what a shared critic learns from).
    """

    network_config: NetworkConfig
    name: str = "QD"
    observes_episodes: bool = False

    @abc.abstractmethod
    def ask(self, archive: GridArchive, *, max_candidates: int) -> Candidates:
        """One round: select parents from ``archive``, vary, evaluate.

        Args:
            archive: The map as it stands (read it; the loop inserts the result).
            max_candidates: What is left of the run's map-update budget; an emitter
                whose rounds have a fixed size (one candidate per agent) may ignore it.
        """

    def tell(self, candidates: Candidates, result: AddResult) -> None:
        """Hears what the map did with its own candidates (default: nothing)."""
        return None

    def observe_episodes(self, episodes: list[TensorDictBase]) -> None:
        """The round's offspring episodes, one TensorDict of transitions each, when
        :attr:`observes_episodes` is set (default: nothing)."""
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


class OffspringEmitter(Emitter):
    """An emitter that varies the map's elites and leaves their episodes to the run.

    It implements :meth:`propose`; the run's :class:`~mmprl_rl.qd.EmitterGroup`
    evaluates the offspring of every such emitter of a round in one lockstep run, in
    simulations seeded by the emitter's name, beside emitters that evaluate their own
    candidates (MMPRL's agents). This is QDax's ``emit`` / scoring split and pyribs'
    ``ask`` / ``tell``.

    Attributes:
        simulations: The most simulations one :meth:`propose` needs (policies x episodes).
    """

    simulations: int = 0

    @abc.abstractmethod
    def propose(self, archive: GridArchive) -> Offspring | None:
        """This round's policies, from the map as it stood before the round (None: none
        this round, e.g. while the map is empty)."""

    def ask(self, archive: GridArchive, *, max_candidates: int) -> Candidates:
        """Not used: the run's :class:`~mmprl_rl.qd.EmitterGroup` evaluates
        :meth:`propose`'s offspring (:class:`~mmprl_rl.qd.QDLoop` builds one)."""
        raise TypeError(f"{type(self).__name__} proposes offspring for an EmitterGroup to "
                        f"evaluate; run it through QDLoop or EmitterGroup, not alone")
