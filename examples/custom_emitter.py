"""A new mutation operator for the map, in one file: the Iso+LineDD emitter.

MMPRL (paper Sec. III-C) is MAP-Elites whose random mutation is replaced by DDPG; the
project's loop (:class:`~mmprl_rl.QDLoop`) takes any emitter. This file adds one, the
Iso+LineDD variation of Vassiliades & Mouret (2018), the default operator of pyribs'
``IsoLineEmitter`` and QDax's ``isoline_variation``: for two elites ``x`` and ``y`` drawn
uniformly from the map, the child is

    x + sigma_iso * N(0, I) + sigma_line * N(0, 1) * (y - x)

(an isotropic step plus a step along the line between the parents; the two draws are with
replacement, as in pyribs). While the map is empty, children are uniform random policies,
as in MAP-Elites' random phase.

What a new emitter needs (nothing else in the library changes):

1. a frozen dataclass config that subclasses :class:`~mmprl_rl.EmitterConfig`, sets a
   ``kind`` and builds the emitter (this registers it: ``--set emitter.kind=isoline``);
2. an :class:`~mmprl_rl.Emitter` with ``ask(archive, max_candidates=...)`` returning
   evaluated :class:`~mmprl_rl.Candidates`, and ``state_dict``/``load_state_dict`` so that
   runs resume exactly.

Run it on its own, or through any map recipe with ``--plugin``::

    python examples/custom_emitter.py --smoke
    python recipes/map_elites_walker2d.py --plugin examples/custom_emitter.py \\
        --set emitter.kind=isoline --out runs/isoline_walker2d
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from mmprl_rl import (
    Candidates,
    Emitter,
    EmitterConfig,
    GridArchive,
    LoopConfig,
    QDLoop,
    RunConfig,
    build_actor,
    domain_network,
    evaluate_actors,
    load_domain,
)
from mmprl_rl.agents.common import init_networks
from mmprl_rl.emitters.gaussian import parameter_keys, random_parameters
from mmprl_rl.envs import BatchedDomainEnv


def isoline_children(x: TensorDictBase, y: TensorDictBase, keys: list[tuple[str, ...]], *,
                     sigma_iso: float, sigma_line: float, generator: torch.Generator
                     ) -> TensorDict:
    """Iso+LineDD children of parent pairs ``(x[i], y[i])`` (stacked actor parameters).

    One ``N(0, 1)`` line coefficient per child, shared by all its parameters.
    """
    out = x.detach().clone()
    line = torch.randn(x.batch_size[0], generator=generator)
    for key in keys:
        value, other = out.get(key), y.get(key)
        shape = (-1,) + (1,) * (value.dim() - 1)
        noise = torch.randn(value.shape, generator=generator, dtype=value.dtype)
        value.add_(sigma_iso * noise + sigma_line * line.reshape(shape) * (other - value))
    return out


@dataclass(frozen=True)
class IsoLineConfig(EmitterConfig):
    """The Iso+LineDD emitter (Vassiliades & Mouret 2018's defaults).

    Attributes:
        sigma_iso: Standard deviation of the isotropic step.
        sigma_line: Standard deviation of the step along the line between the parents.
        batch_size: Children evaluated per round (one episode each, in lockstep).
        init_low, init_high: Range of the uniform random policies of the first rounds
            (MAP-Elites' random phase in the paper: [-5, 5]).
    """

    kind: ClassVar[str] = "isoline"
    sigma_iso: float = 0.01
    sigma_line: float = 0.2
    batch_size: int = 16
    init_low: float = -5.0
    init_high: float = 5.0

    def build(self, run: RunConfig, **options: Any) -> IsoLineEmitter:
        """The emitter (it takes no options)."""
        return IsoLineEmitter(run)


class IsoLineEmitter(Emitter):
    """Iso+LineDD variation of the map's elites, one evaluation episode per child."""

    name = "Iso+LineDD"

    def __init__(self, run: RunConfig) -> None:
        self.config: IsoLineConfig = run.emitter
        self.domain = load_domain(run.domain)
        self.network_config = domain_network(run.domain)
        actor, critic = init_networks(self.network_config, run.seed)
        self.actor_template = build_actor(self.network_config)
        self.template = TensorDict.from_module(actor).detach().clone()
        self.critic = TensorDict.from_module(critic).detach().clone()  # untrained, stored
        self.keys = parameter_keys(actor)
        self.generator = torch.Generator().manual_seed(run.seed + 1)
        self.envs = BatchedDomainEnv(run.domain, self.config.batch_size, scenario=run.scenario,
                                     seed=run.seed + 2, **run.task_kwargs).envs
        self.rounds = 0

    def ask(self, archive: GridArchive, *, max_candidates: int) -> Candidates:
        """Children of uniformly drawn elite pairs (random policies while the map is empty)."""
        cfg = self.config
        n = max(1, min(cfg.batch_size, int(max_candidates)))
        from_map = len(archive) > 0
        if from_map:
            x = archive.sample(n, generator=self.generator).snapshots["actor"]
            y = archive.sample(n, generator=self.generator).snapshots["actor"]
            actors = isoline_children(x, y, self.keys, sigma_iso=cfg.sigma_iso,
                                      sigma_line=cfg.sigma_line, generator=self.generator)
        else:
            actors = random_parameters(self.template, self.keys, n, low=cfg.init_low,
                                       high=cfg.init_high, generator=self.generator)
        result = evaluate_actors(self.actor_template, actors, self.envs[:n], self.domain)
        self.rounds += 1
        return Candidates(
            snapshots=TensorDict({"actor": actors, "critic": self.critic.expand(n)},
                                 batch_size=[n]),
            performance=result.performance, raw_descriptor=result.raw_descriptor,
            episode_return=result.episode_return, env_steps=int(result.steps.sum()),
            agent_id=np.full(n, -1), iteration=np.full(n, self.rounds),
            from_map=n if from_map else 0)

    def state_dict(self) -> dict[str, Any]:
        """The round count, the generator and the simulations' RNGs."""
        return {"rounds": self.rounds, "generator": self.generator.get_state(),
                "env_rng": [env.task.random.get_state() for env in self.envs]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.rounds = state["rounds"]
        self.generator.set_state(state["generator"])
        for env, rng in zip(self.envs, state["env_rng"], strict=True):
            env.task.random.set_state(rng)


def main(*, smoke: bool = False, out: str | Path = "runs/isoline_walker2d", seed: int = 0
         ) -> QDLoop:
    torch.set_num_threads(1)
    emitter = IsoLineConfig(batch_size=4) if smoke else IsoLineConfig()
    budget = 24 if smoke else 20_000
    config = RunConfig("walker2d", emitter, seed=seed,
                       loop=LoopConfig(total_map_updates=budget, log_every=1,
                                       checkpoint_every=0 if smoke else 100))
    loop = QDLoop(config, out_dir=out, tensorboard=False)
    archive = loop.run(progress=not smoke)
    print(f"{len(archive)} elites after {loop.map_updates} map updates, best "
          f"{archive.stats.obj_max:.2f} m; map in {Path(out) / 'map'}")
    return loop


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="a few seconds (the tests)")
    parser.add_argument("--out", type=Path, default=Path("runs/isoline_walker2d"))
    parser.add_argument("--seed", type=int, default=0)
    ns = parser.parse_args()
    main(smoke=ns.smoke, out=ns.out, seed=ns.seed)
