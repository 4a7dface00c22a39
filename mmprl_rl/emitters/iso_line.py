"""Iso+line variation of elites: cheap offspring beside the DDPG agents.

MMPRL (paper Sec. III-C) makes every candidate with DDPG: 1000 training steps, a block of
updates and an evaluation episode. PGA-ME (Nilsson & Cully 2021) pairs such
policy-gradient offspring with genetic ones in every batch, made by the iso+line operator
of Vassiliades & Mouret (2018): a child of two elites ``x`` and ``y`` of the map is

    child = x + iso_sigma * N(0, I) + line_sigma * N(0, 1) * (y - x)

with one ``N(0, I)`` draw per parameter and one ``N(0, 1)`` line draw per child, shared by
all its parameters (the operator of QDax's ``isoline_variation``, whose PGA-ME defaults
0.005 / 0.05 are the defaults here). A child costs one evaluation episode, no training,
and lands near its parents in the map: on a map of walkers that fills neighbouring cells
(docs/results.md, "Iso+line offspring").

A child's single episode is a noisy measure of it: a child is close to its parent, so one
lucky episode lets it evict a parent that walks further on average, and lucky children
crowd the top of the map (docs/results.md, "Iso+line children": with one episode a child
the demo's re-evaluated best fell from 18.5 to 13.2 m). With ``episodes = K > 1`` each
child runs ``K`` episodes and is offered as its median one (the episode of rank
``ceil(K / 2)`` by distance, with its own distance and descriptor), a noise-aware rule
in the spirit of MAP-Elites with re-sampling (Justesen et al. 2019; Flageat et al. 2023).

Most children do not enter the map (about 85 % on a long Walker2D map), so their ``K``
episodes are mostly spent on children the map rejects. With ``confirm`` each child first
runs one screening episode; only the children whose screening episode would enter the
map as it stood before the round (:meth:`~mmprl_rl.archive.GridArchive.would_add`) run
``K`` *fresh* episodes and are offered as their median one. The screening episode is
left out of that median: it was chosen for being good, and with it the median of three
would be the better of two fresh episodes. A child that fails the screen is offered as
its screening episode, which cannot enter (the round's other candidates only raise the
cells). For a screen pass rate ``p`` a child costs ``1 + p * K`` episodes instead of
``K``. Measured, it does not pay: whether a child enters is mostly the luck of its
episode, so the screen turns away about half of the children whose median would have
entered. In the Walker2D demo's 500 rounds, 16 confirmed children a round entered at
0.11 a child (8 children of 3 episodes: 0.23) and gave 723 elites against 700 for 32 %
more run time (docs/results.md, "Confirmed children"). It stays an option, off by
default.

Both parents are drawn uniformly from the map (``parents = "uniform"``, Algorithm 1's
``random_selection_from_map``). A child lands near its first parent, so late in a run,
when new cells come slowly, ``parents = "frontier"`` draws the first parent ``x`` with a
weight equal to the number of empty cells beside its cell
(:meth:`~mmprl_rl.archive.GridArchive.empty_neighbours`; uniformly when no elite has an
empty neighbour): a selection towards the edge of the map, in the spirit of the
score-weighted selectors of Cully & Demiris (2018). The second
parent ``y``, which only sets the line's direction, stays uniform. On the frozen final
Walker2D `long` map it gave 1.75 times the new cells a child, but in the Walker2D demo
+8 % elites on one seed and -8 % on another, with shorter best walkers on both
(docs/results.md, "Parents at the frontier"): an option, off by default.

The map stores an actor AND a critic per elite (Algorithm 1); a child carries the critic
of its first parent ``x``, the critic an agent that later starts from the child's cell
will resume with.

:class:`IsoLineOffspring` owns the operator's generator and its evaluation simulations;
:class:`~mmprl_rl.emitters.MMPRLEmitter` runs it beside its agents when
``MMPRLConfig.iso_line.offspring > 0`` (0, the paper's Algorithm 1, by default).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from mmprl_rl.config import Config
from mmprl_rl.emitters.gaussian import parameter_keys
from mmprl_rl.envs import (
    BatchedDomainEnv,
    load_domain,
    restore_simulation_rngs,
    simulation_rngs,
    simulation_seed,
)
from mmprl_rl.evaluation import (
    EvaluationResult,
    MedianJob,
    evaluate_median_episodes,
    evaluate_median_jobs,
)
from mmprl_rl.networks import build_actor, run_network
from mmprl_rl.qd.emitter import Candidates

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.qd.config import RunConfig

__all__ = ["IsoLineConfig", "IsoLineOffspring", "iso_line_parameters"]

# How a child's first parent is drawn (IsoLineConfig.parents).
PARENT_RULES = ("uniform", "frontier")

# The fields of the episode a child is offered as (the rest are counted, not offered).
_OFFERED = ("performance", "raw_descriptor", "episode_return")


@dataclass(frozen=True)
class IsoLineConfig(Config):
    """How many iso+line children a round adds, and the operator's two scales.

    Attributes:
        offspring: Children per round, each one evaluation episode and one map update
            (0: none, the paper's Algorithm 1).
        iso_sigma: Standard deviation of the per-parameter Gaussian (QDax's PGA-ME: 0.005).
        line_sigma: Standard deviation of the step along ``y - x`` (QDax's PGA-ME: 0.05).
        episodes: Episodes per child; the child is offered as its median one
            (:func:`~mmprl_rl.evaluation.median_episode`). With ``confirm``, the fresh
            episodes of a child that passed the screen.
        confirm: Screen every child with one episode first and run ``episodes`` fresh
            ones only for the children that would enter the map (module docstring).
        parents: How the first parent is drawn: ``"uniform"`` (Algorithm 1) or
            ``"frontier"``, weighted by its cell's empty neighbours (module docstring).
    """

    offspring: int = 0
    iso_sigma: float = 0.005
    line_sigma: float = 0.05
    episodes: int = 1
    confirm: bool = False
    parents: str = "uniform"

    def __post_init__(self) -> None:
        if self.offspring < 0:
            raise ValueError(f"iso_line.offspring must be >= 0, got {self.offspring}")
        if self.episodes < 1:
            raise ValueError(f"iso_line.episodes must be >= 1, got {self.episodes}")
        if not isinstance(self.confirm, bool):
            raise ValueError(f"iso_line.confirm must be true or false, got {self.confirm!r}")
        if self.parents not in PARENT_RULES:
            raise ValueError(f"iso_line.parents must be one of {', '.join(PARENT_RULES)}, "
                             f"got {self.parents!r}")
        for name in ("iso_sigma", "line_sigma"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"iso_line.{name} must be finite and >= 0, got {value}")


def iso_line_parameters(first: TensorDictBase, second: TensorDictBase,
                        keys: list[tuple[str, ...]], *, iso_sigma: float, line_sigma: float,
                        generator: torch.Generator) -> TensorDict:
    """Iso+line children of stacked parents (module docstring), parents unchanged.

    Args:
        first: Stacked parameters ``x`` of batch ``[n]`` (``TensorDict.from_module``
            layout); entries not in ``keys`` (buffers) are copied from it.
        second: The second parents ``y``, same layout and batch.
        keys: The parameter entries to vary (:func:`~mmprl_rl.emitters.gaussian.parameter_keys`).
        iso_sigma: Standard deviation of the isotropic Gaussian, per parameter.
        line_sigma: Standard deviation of the line step, one draw per child.
        generator: Source of randomness.

    Raises:
        ValueError: If the parents' batch sizes differ.
    """
    if first.batch_size != second.batch_size:
        raise ValueError(f"iso_line_parameters: parents of batch {list(first.batch_size)} "
                         f"and {list(second.batch_size)}")
    n = first.batch_size[0]
    child = first.detach().clone()
    line = torch.randn(n, generator=generator, dtype=torch.float32) * line_sigma
    for key in keys:
        x, y = first.get(key).detach(), second.get(key).detach()
        step = line.to(x.dtype).reshape((n,) + (1,) * (x.dim() - 1))
        iso = torch.randn(x.shape, generator=generator, dtype=x.dtype) * iso_sigma
        child.set(key, x + iso + step * (y - x))
    return child


class IsoLineOffspring:
    """Makes and evaluates a round's iso+line children of the map's elites.

    Parents are drawn from the map as it stood before the round (two independent draws
    per child; the first one weighted with ``parents = "frontier"``), from this object's
    own generator, and each child runs
    ``episodes`` noise-free episodes in simulations of its own, seeded apart from the
    agents' simulations: the children depend on the seed and the map only, not on the
    backend. With ``confirm``, child ``i`` screens in simulation ``i`` and confirms in
    simulations ``offspring + i * episodes ..``, whichever children are confirmed.

    Args:
        run: The run's configuration (its domain, scenario, task and networks).
        config: How many children and the operator's scales.
    """

    def __init__(self, run: RunConfig, config: IsoLineConfig) -> None:
        if config.offspring < 1:
            raise ValueError(f"IsoLineOffspring needs iso_line.offspring >= 1, got "
                             f"{config.offspring}")
        self.config = config
        self.domain = load_domain(run.domain)
        self.actor_template = build_actor(run_network(run))
        self._keys = parameter_keys(self.actor_template)
        screens = config.offspring if config.confirm else 0
        self.envs = BatchedDomainEnv(run.domain, screens + config.offspring * config.episodes,
                                     scenario=run.scenario,
                                     seed=simulation_seed(run.seed, "iso_line"),
                                     **run.task_kwargs).envs
        self.generator = torch.Generator().manual_seed(int(run.seed) + 104_729)

    def propose(self, archive: GridArchive) -> TensorDict | None:
        """The round's children (batch ``[offspring]``, ``actor`` and ``critic``), or None
        while the map is empty."""
        if archive.empty:
            return None
        cfg = self.config
        weights = archive.empty_neighbours() if cfg.parents == "frontier" else None
        if weights is not None and not weights.any():
            weights = None  # no elite has an empty neighbour: uniform
        first = archive.sample(cfg.offspring, generator=self.generator,
                               weights=weights).snapshots
        second = archive.sample(cfg.offspring, generator=self.generator).snapshots
        actors = iso_line_parameters(first["actor"], second["actor"], self._keys,
                                     iso_sigma=cfg.iso_sigma, line_sigma=cfg.line_sigma,
                                     generator=self.generator)
        return TensorDict({"actor": actors, "critic": first["critic"].detach().clone()},
                          batch_size=[cfg.offspring])

    def evaluate(self, children: TensorDict, *, iteration: int,
                 archive: GridArchive | None = None) -> Candidates:
        """``episodes`` episodes per child, each offered as its median one
        (:func:`~mmprl_rl.evaluation.evaluate_median_episodes`); the candidates carry
        ``agent_id`` -1.

        With ``confirm``, only the children whose screening episode would enter
        ``archive`` (the map as it stood before the round) run the ``episodes``; the
        count is the round's ``children_confirmed`` statistic.

        Raises:
            ValueError: If ``confirm`` is set and no ``archive`` is given.
        """
        n, k = children.batch_size[0], self.config.episodes
        if not self.config.confirm:
            median, every = evaluate_median_jobs(self.actor_template, [self.job(children)],
                                                 self.domain)[0]
            return self.offer(children, median, every, iteration=iteration)
        if archive is None:
            raise ValueError("iso_line.confirm needs the map to screen the children against")
        screen, _ = evaluate_median_episodes(self.actor_template, children["actor"],
                                             self.envs[:n], self.domain, episodes=1)
        steps, errors = int(screen.steps.sum()), screen.physics_errors
        confirmed = np.flatnonzero(archive.would_add(screen.performance,
                                                     screen.raw_descriptor))
        result = {name: getattr(screen, name).copy() for name in _OFFERED}
        if confirmed.size:
            first = self.config.offspring  # the confirmation simulations follow the screens
            envs = [self.envs[first + i * k + j] for i in confirmed for j in range(k)]
            median, every = evaluate_median_episodes(
                self.actor_template, children["actor"][torch.as_tensor(confirmed)], envs,
                self.domain, episodes=k)
            for name, values in result.items():
                values[confirmed] = getattr(median, name)
            steps, errors = steps + int(every.steps.sum()), errors + every.physics_errors
        out = self._candidates(children, result, steps=steps, physics_errors=errors,
                               iteration=iteration)
        out.train_stats["children_confirmed"] = float(confirmed.size)
        return out

    def job(self, children: TensorDict) -> MedianJob:
        """The children's episodes as one job of a lockstep run (without ``confirm``:
        :meth:`evaluate` runs it alone, :class:`~mmprl_rl.emitters.MMPRLEmitter` beside
        the re-measured elites' episodes)."""
        if self.config.confirm:
            raise ValueError("confirmed children run in two steps, not as one job")
        n, k = children.batch_size[0], self.config.episodes
        return MedianJob(children["actor"], self.envs[:n * k], k)

    def offer(self, children: TensorDict, median: EvaluationResult, every: EvaluationResult,
              *, iteration: int) -> Candidates:
        """The candidates of :meth:`job`'s result: each child as its median episode."""
        return self._candidates(children, {name: getattr(median, name) for name in _OFFERED},
                                steps=int(every.steps.sum()),
                                physics_errors=every.physics_errors, iteration=iteration)

    @staticmethod
    def _candidates(children: TensorDict, offered: dict[str, np.ndarray], *, steps: int,
                    physics_errors: int, iteration: int) -> Candidates:
        n = children.batch_size[0]
        return Candidates(snapshots=children, **offered, env_steps=steps,
                          agent_id=np.full(n, -1, dtype=np.int64),
                          iteration=np.full(n, iteration, dtype=np.int64), from_map=n,
                          train_stats={"physics_errors": float(physics_errors)})

    def state_dict(self) -> dict[str, Any]:
        """The generator and every simulation's RNG."""
        return {"generator": self.generator.get_state(),
                "env_rng": simulation_rngs(self.envs)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: If the checkpoint's children ran in another number of simulations
                (another ``offspring``, ``episodes`` or ``confirm``).
        """
        cfg = self.config
        restore_simulation_rngs(self.envs, state["env_rng"], what="evaluates its children",
                                settings=f"iso_line.offspring {cfg.offspring}, episodes "
                                         f"{cfg.episodes}, confirm {str(cfg.confirm).lower()}")
        self.generator.set_state(state["generator"])
