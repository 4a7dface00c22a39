"""MMPRL's emitter: several DDPG agents as the mutation operator of MAP-Elites (Sec. III-C).

Algorithm 1 with ``num_agents`` agents sharing one map, synchronously. Each round every
agent runs one iteration: it continues from its own mu', Q' or, when the switching rule
says so, from a uniformly random elite of the map (actor AND critic); it does its DDPG
step; its new actor is evaluated for one episode. The candidates enter the map in agent
order (:class:`~mmprl_rl.qd.QDLoop`), so the same seed gives the same map.

The emitter owns the switching rule and the elite draw (its own generator); the agents
run on a backend (:mod:`mmprl_rl.emitters.backend`): in this process, or in groups on a
Ray cluster, with the same result. Other operators run beside it as side emitters of the
run (``RunConfig.side_emitters``, e.g. iso+line children: :mod:`mmprl_rl.emitters.iso_line`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch
from tensordict import TensorDictBase

from mmprl_rl.emitters.backend import (
    AgentBackend,
    AgentsEmitter,
    BackendFactory,
    DDPGAgentsConfig,
)
from mmprl_rl.qd.config import RunConfig
from mmprl_rl.qd.emitter import Candidates
from mmprl_rl.sim.seeding import generator_seed

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive

__all__ = ["MMPRLConfig", "MMPRLEmitter", "starts_from_map"]


def starts_from_map(iteration: int, i_init: int, freq: int) -> bool:
    """Algorithm 1's switching rule for one agent.

    An agent continues from its own mu', Q' when ``iteration < I_init`` or
    ``iteration mod FREQ != 0``; otherwise it starts from a random elite of the map.
    """
    return iteration >= i_init and iteration % freq == 0


@dataclass(frozen=True)
class MMPRLConfig(DDPGAgentsConfig):
    """MMPRL's emitter (Algorithm 1; the paper's values are the defaults).

    Attributes:
        i_init: Per-agent I_init: before this iteration an agent never starts from the
            map (paper: 4 x 10,000 and 4 x 20,000). Length ``num_agents``.
        freq: FREQ of Algorithm 1: after I_init, an agent starts from a random elite on
            iterations with ``iteration % freq == 0``. The paper does not state its
            value (docs/design.md).
    """

    kind: ClassVar[str] = "mmprl"
    i_init: tuple[int, ...] = (10_000,) * 4 + (20_000,) * 4
    freq: int = 5

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.i_init) != self.num_agents:
            raise ValueError(f"i_init needs one value per agent ({self.num_agents}), got "
                             f"{len(self.i_init)}: {self.i_init}")
        if self.freq < 1:
            raise ValueError(f"freq must be >= 1, got {self.freq}")

    def make(self, run: RunConfig, *, stream: str,
             backend: AgentBackend | BackendFactory | None = None) -> MMPRLEmitter:
        """The emitter; ``backend``: where the agents run (default: this process)."""
        return MMPRLEmitter(run, backend=backend, stream=stream)

    def describe(self) -> str:
        """The agents and Algorithm 1's switching rule."""
        return (f"{super().describe()}; I_init {sorted(set(self.i_init))}, "
                f"FREQ {self.freq}")


class MMPRLEmitter(AgentsEmitter):
    """MMPRL's DDPG agents as an emitter (module docstring).

    Args:
        run: The run's configuration (``run.emitter`` an :class:`MMPRLConfig`).
        backend: Where the agents run (:class:`~mmprl_rl.emitters.backend.AgentsEmitter`).
        stream: The name the elite draw's generator is seeded by (:mod:`mmprl_rl.sim.seeding`).
    """

    name = "MMPRL"
    config_type = MMPRLConfig
    config: MMPRLConfig

    def __init__(self, run: RunConfig, *, backend: AgentBackend | BackendFactory | None = None,
                 stream: str = "mmprl") -> None:
        super().__init__(run, backend=backend)
        self.generator = torch.Generator().manual_seed(generator_seed(run.seed, stream))
        self.iteration = 0

    def select_starts(self, archive: GridArchive, iteration: int) -> dict[int, TensorDictBase]:
        """The agents that start from the map this iteration, each with its elite."""
        if len(archive) == 0:
            return {}
        cfg = self.config
        agents = [a for a in range(cfg.num_agents)
                  if starts_from_map(iteration, cfg.i_init[a], cfg.freq)]
        if not agents:
            return {}
        sampled = archive.sample(len(agents), generator=self.generator)
        return {a: sampled.snapshots[j] for j, a in enumerate(agents)}

    def ask(self, archive: GridArchive, *, max_candidates: int = 0) -> Candidates:
        """One iteration of every agent (Algorithm 1 counts iterations from 1)."""
        iteration = self.iteration + 1
        candidates = self.backend.run_iteration(self.select_starts(archive, iteration))
        self.iteration = iteration
        candidates.iteration = np.full(len(candidates), iteration, dtype=np.int64)
        return candidates

    def state_dict(self) -> dict[str, Any]:
        """The agents (with their replay buffers if ``save_replay``) and the generator."""
        return {"iteration": self.iteration, "generator": self.generator.get_state(),
                "backend": self.backend.state_dict(include_replay=self.config.save_replay)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.iteration = int(state["iteration"])
        self.generator.set_state(state["generator"])
        self.backend.load_state_dict(state["backend"])
