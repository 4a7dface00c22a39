"""A new operator beside MMPRL's DDPG agents, in one file: uniform crossover of elites.

MMPRL (paper Sec. III-C) is MAP-Elites whose random mutation is replaced by DDPG; a run
can add other operators beside the agents (``RunConfig.side_emitters``), the way PGA-ME
pairs policy-gradient offspring with genetic ones. This file adds one that the library
does not have: the uniform crossover of two elites ``x`` and ``y`` drawn from the map
(each weight taken from ``x`` or ``y`` with probability 1/2, as in a genetic algorithm's
uniform crossover), plus a small Gaussian step ``sigma * N(0, I)``. A child carries the
critic of ``x``, for an agent that later starts from its cell.

What a new operator needs (no library file changes):

1. a frozen dataclass config that subclasses :class:`~mmprl_rl.EmitterConfig`, sets a
   ``kind`` and ``make``s the emitter (this registers it for ``--set
   side_emitters.NAME.kind=crossover``);
2. an :class:`~mmprl_rl.qd.OffspringEmitter` whose ``propose(archive)`` returns the
   round's :class:`~mmprl_rl.qd.Offspring` (the run evaluates them in one lockstep run
   with the other side emitters' while the agents train, in simulations seeded by the
   emitter's name), and ``state_dict``/``load_state_dict`` so that runs resume exactly.

Run it beside the agents on its own, or through the MMPRL recipe with ``--plugin``::

    python examples/custom_emitter.py --smoke
    python recipes/mmprl_walker2d.py --plugin examples/custom_emitter.py \\
        --set side_emitters.crossover.kind=crossover --out runs/walker2d_crossover
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase

from mmprl_rl import EmitterConfig, GridArchive, QDLoop, RunConfig
from mmprl_rl.networks import build_actor, parameter_keys, run_network
from mmprl_rl.presets import preset
from mmprl_rl.qd import Offspring, OffspringEmitter
from mmprl_rl.sim.seeding import generator_seed


def uniform_crossover(x: TensorDictBase, y: TensorDictBase, keys: list[tuple[str, ...]], *,
                      sigma: float, generator: torch.Generator) -> TensorDict:
    """Children of parent pairs ``(x[i], y[i])`` (stacked actor parameters): each
    parameter from ``x`` or ``y`` with probability 1/2, plus ``sigma * N(0, 1)``."""
    child = x.detach().clone()
    for key in keys:
        a, b = x.get(key).detach(), y.get(key).detach()
        take_y = torch.rand(a.shape, generator=generator) < 0.5
        noise = torch.randn(a.shape, generator=generator, dtype=a.dtype) * sigma
        child.set(key, torch.where(take_y, b, a) + noise)
    return child


@dataclass(frozen=True)
class CrossoverConfig(EmitterConfig):
    """Uniform crossover children of the map's elites.

    Attributes:
        offspring: Children per round (one evaluation episode and one map update each).
        sigma: Standard deviation of the Gaussian step added to every parameter.
    """

    kind: ClassVar[str] = "crossover"
    offspring: int = 8
    sigma: float = 0.005

    def __post_init__(self) -> None:
        if self.offspring < 1:
            raise ValueError(f"crossover.offspring must be >= 1, got {self.offspring}")

    def make(self, run: RunConfig, *, stream: str, **options: Any) -> CrossoverEmitter:
        """The emitter, its generator seeded by its name in the run."""
        return CrossoverEmitter(run, stream=stream)

    def describe(self) -> str:
        """What the children are."""
        return f"{self.offspring} uniform-crossover children a round (sigma {self.sigma:g})"


class CrossoverEmitter(OffspringEmitter):
    """Uniform crossover of two uniformly drawn elites a child (module docstring)."""

    name = "crossover"

    def __init__(self, run: RunConfig, *, stream: str) -> None:
        self.config: CrossoverConfig = run.emitter
        self.network_config = run_network(run)
        self.simulations = self.config.offspring
        self.keys = parameter_keys(build_actor(self.network_config))
        self.generator = torch.Generator().manual_seed(generator_seed(run.seed, stream))
        self.round = 0

    def propose(self, archive: GridArchive) -> Offspring | None:
        """The round's children, or None while the map is empty (the agents fill it)."""
        self.round += 1
        if len(archive) == 0:
            return None
        n = self.config.offspring
        x = archive.sample(n, generator=self.generator).snapshots
        y = archive.sample(n, generator=self.generator).snapshots
        actors = uniform_crossover(x["actor"], y["actor"], self.keys, sigma=self.config.sigma,
                                   generator=self.generator)
        return Offspring(TensorDict({"actor": actors, "critic": x["critic"].clone()},
                                    batch_size=[n]), iteration=self.round)

    def state_dict(self) -> dict[str, Any]:
        """The round and the generator (the run keeps the simulations' RNGs)."""
        return {"round": self.round, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.round = int(state["round"])
        self.generator.set_state(state["generator"])


def main(*, smoke: bool = False, out: str | Path = "runs/walker2d_crossover", seed: int = 0
         ) -> QDLoop:
    """MMPRL's agents (the Walker2D preset ``smoke`` or ``demo``) with crossover children."""
    torch.set_num_threads(1)
    base = preset("mmprl", "walker2d", "smoke" if smoke else "demo")
    config = base.replace(seed=seed, side_emitters={
        "crossover": CrossoverConfig(offspring=3 if smoke else 8)})
    if smoke:  # the smoke agents for 12 map updates: a few seconds
        config = config.replace(loop=config.loop.replace(total_map_updates=12))
    loop = QDLoop(config, out_dir=out, tensorboard=False)
    archive = loop.run(progress=not smoke)
    print(f"{len(archive)} elites after {loop.map_updates} map updates, best "
          f"{archive.stats.obj_max:.2f} m; map in {Path(out) / 'map'}")
    return loop


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="a few seconds (the tests)")
    parser.add_argument("--out", type=Path, default=Path("runs/walker2d_crossover"))
    parser.add_argument("--seed", type=int, default=0)
    ns = parser.parse_args()
    main(smoke=ns.smoke, out=ns.out, seed=ns.seed)
