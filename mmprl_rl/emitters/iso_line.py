"""Iso+line children of the map's elites: a cheap emitter beside the DDPG agents.

MMPRL (paper Sec. III-C) makes every candidate with DDPG: 1000 training steps, a block of
updates and an evaluation episode. PGA-ME (Nilsson & Cully 2021) pairs such
policy-gradient offspring with genetic ones in every batch, made by the iso+line operator
of Vassiliades & Mouret (2018): a child of two elites ``x`` and ``y`` drawn uniformly
from the map is

    child = x + iso_sigma * N(0, I) + line_sigma * N(0, 1) * (y - x)

with one ``N(0, I)`` draw per parameter and one ``N(0, 1)`` line draw per child, shared by
all its parameters (QDax's ``isoline_variation``, whose PGA-ME defaults 0.005 / 0.05 are
the defaults here). A child costs one evaluation episode and no training. It carries the
critic of its first parent ``x``: the map stores an actor and a critic per elite
(Algorithm 1), and an agent that later starts from the child's cell resumes with it.

:class:`IsoLineEmitter` (``kind: iso_line``) is an
:class:`~mmprl_rl.qd.OffspringEmitter`: the run evaluates its children beside the
agents' iteration (``RunConfig.side_emitters``, :mod:`mmprl_rl.qd.group`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from mmprl_rl.networks import build_actor, parameter_keys, run_network
from mmprl_rl.qd.config import EmitterConfig
from mmprl_rl.qd.emitter import Offspring, OffspringEmitter
from mmprl_rl.sim.seeding import generator_seed

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive
    from mmprl_rl.qd.config import RunConfig

__all__ = ["IsoLineConfig", "IsoLineEmitter", "iso_line_parameters"]


@dataclass(frozen=True)
class IsoLineConfig(EmitterConfig):
    """How many iso+line children a round adds, and the operator's two scales.

    Attributes:
        offspring: Children per round, each one evaluation episode and one map update.
        iso_sigma: Standard deviation of the per-parameter Gaussian (QDax's PGA-ME: 0.005).
        line_sigma: Standard deviation of the step along ``y - x`` (QDax's PGA-ME: 0.05).
    """

    kind: ClassVar[str] = "iso_line"
    offspring: int = 16
    iso_sigma: float = 0.005
    line_sigma: float = 0.05

    def __post_init__(self) -> None:
        if self.offspring < 1:
            raise ValueError(f"iso_line.offspring must be >= 1, got {self.offspring}")
        for name in ("iso_sigma", "line_sigma"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"iso_line.{name} must be finite and >= 0, got {value}")

    def make(self, run: RunConfig, *, stream: str, **options: Any) -> IsoLineEmitter:
        """The emitter."""
        return IsoLineEmitter(run, stream=stream)

    def describe(self) -> str:
        """What the children are."""
        return (f"{self.offspring} iso+line children a round (iso {self.iso_sigma:g}, "
                f"line {self.line_sigma:g})")


def iso_line_parameters(first: TensorDictBase, second: TensorDictBase,
                        keys: list[tuple[str, ...]], *, iso_sigma: float, line_sigma: float,
                        generator: torch.Generator) -> TensorDict:
    """Iso+line children of stacked parents (module docstring), parents unchanged.

    Args:
        first: Stacked parameters ``x`` of batch ``[n]`` (``TensorDict.from_module``
            layout); entries not in ``keys`` (buffers) are copied from it.
        second: The second parents ``y``, same layout and batch.
        keys: The parameter entries to vary (:func:`~mmprl_rl.networks.parameter_keys`).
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


class IsoLineEmitter(OffspringEmitter):
    """Iso+line children of the map's elites, a round at a time (module docstring).

    Both parents of a child are drawn uniformly from the map as it stood before the
    round (two independent draws per child) by this emitter's own generator, seeded by
    its name (:func:`~mmprl_rl.sim.seeding.generator_seed`): the children depend on the seed
    and the map only.

    Args:
        run: The run (``run.emitter`` an :class:`IsoLineConfig`).
        stream: The name its generator is seeded by (default ``"iso_line"``).
    """

    name = "iso+line"

    def __init__(self, run: RunConfig, *, stream: str = "iso_line") -> None:
        if not isinstance(run.emitter, IsoLineConfig):
            raise TypeError(f"IsoLineEmitter needs an IsoLineConfig, got "
                            f"{type(run.emitter).__name__}")
        self.config: IsoLineConfig = run.emitter
        self.network_config = run_network(run)
        self.simulations = self.config.offspring
        self._keys = parameter_keys(build_actor(self.network_config))
        self.generator = torch.Generator().manual_seed(generator_seed(run.seed, stream))
        self.round = 0

    def propose(self, archive: GridArchive) -> Offspring | None:
        """The round's children (batch ``[offspring]``, ``actor`` and ``critic``), or None
        while the map is empty."""
        self.round += 1
        if archive.empty:
            return None
        cfg = self.config
        first = archive.sample(cfg.offspring, generator=self.generator).snapshots
        second = archive.sample(cfg.offspring, generator=self.generator).snapshots
        actors = iso_line_parameters(first["actor"], second["actor"], self._keys,
                                     iso_sigma=cfg.iso_sigma, line_sigma=cfg.line_sigma,
                                     generator=self.generator)
        children = TensorDict({"actor": actors, "critic": first["critic"].detach().clone()},
                              batch_size=[cfg.offspring])
        return Offspring(children, iteration=self.round)

    def state_dict(self) -> dict[str, Any]:
        """The round and the generator."""
        return {"round": self.round, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.round = int(state["round"])
        self.generator.set_state(state["generator"])
