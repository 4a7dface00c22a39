"""Standalone DDPG agents as an emitter: the paper's adaptation baseline (Sec. IV-E-2).

The same agents as MMPRL's (``DDPGAgentsConfig``: the same DDPG, collection and
per-iteration evaluation) that never read the map: no agent ever restarts from an elite.
Their candidates still fill a map, which shows what independent DDPG runs cover. What
the baseline is for is each agent's best policy, "the policy which accumulates the most
rewards ... rather than the one found at the end of training": after every iteration the
agent's new actor runs one noise-free episode (the evaluation every emitter does), and a
:class:`~mmprl_rl.emitters.ddpg_policies.BestPolicyTracker` keeps, per agent, the actor with the
strictly highest return of that episode. At the end of a run the kept actors are written
to ``out_dir/policies/`` (:func:`~mmprl_rl.emitters.ddpg_policies.save_baseline_policies`).

Budget: the loop's ``total_map_updates`` is ``num_agents x`` iterations of
``steps_per_iteration`` steps each; an iteration holds at least one training episode
(episodes are cut at the iteration's end and at every fall), so a budget of ``E``
iterations an agent trains each for at least ``E`` episodes (the paper's budget is 30,000
Walker2D / 20,000 hexapod episodes an agent).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from mmprl_rl.emitters.backend import (
    AgentBackend,
    AgentsEmitter,
    BackendFactory,
    DDPGAgentsConfig,
)
from mmprl_rl.emitters.ddpg_policies import BestPolicyTracker, save_baseline_policies
from mmprl_rl.qd.config import RunConfig
from mmprl_rl.qd.emitter import Candidates

if TYPE_CHECKING:
    from mmprl_rl.archive import GridArchive

__all__ = ["StandaloneDDPGConfig", "StandaloneDDPGEmitter"]


@dataclass(frozen=True)
class StandaloneDDPGConfig(DDPGAgentsConfig):
    """Independent DDPG agents, best policy kept (fields: :class:`DDPGAgentsConfig`)."""

    kind: ClassVar[str] = "ddpg"

    def make(self, run: RunConfig, *, stream: str,
             backend: AgentBackend | BackendFactory | None = None) -> StandaloneDDPGEmitter:
        """The emitter; ``backend``: where the agents run (default: this process)."""
        return StandaloneDDPGEmitter(run, backend=backend)

    def describe(self) -> str:
        """The agents; they never read the map."""
        return f"{super().describe()}, never reading the map"


class StandaloneDDPGEmitter(AgentsEmitter):
    """Independent DDPG agents that keep their best policy (module docstring).

    Args:
        run: The run's configuration (``run.emitter`` a :class:`StandaloneDDPGConfig`).
        backend: Where the agents run (as for the MMPRL emitter); the emitter closes it.
    """

    name = "DDPG"
    config_type = StandaloneDDPGConfig
    config: StandaloneDDPGConfig

    def __init__(self, run: RunConfig, *, backend: AgentBackend | BackendFactory | None = None
                 ) -> None:
        super().__init__(run, backend=backend)
        self.tracker = BestPolicyTracker(self.config.num_agents)
        self.iteration = 0
        self.env_steps = 0

    @property
    def seeds(self) -> list[int]:
        """The agents' seeds (agent ``i``: ``run.seed + i``)."""
        return [self.run.seed + i for i in range(self.config.num_agents)]

    def ask(self, archive: GridArchive, *, max_candidates: int = 0) -> Candidates:
        """One iteration of every agent, from its own networks; keeps improved actors."""
        candidates = self.backend.run_iteration({})
        self.iteration += 1
        self.env_steps += int(candidates.env_steps)
        n = len(candidates)
        candidates.iteration = np.full(n, self.iteration, dtype=np.int64)
        self.tracker.update(candidates.episode_return, candidates.snapshots["actor"],
                            eval_performance=candidates.performance,
                            iteration=candidates.iteration,
                            env_steps=np.full(n, self.env_steps // n))
        return candidates

    def save_outputs(self, out_dir: Path) -> None:
        """Writes the kept policies to ``out_dir/policies``."""
        save_baseline_policies(Path(out_dir) / "policies", self.tracker,
                               domain=self.run.domain, network_config=self.network_config,
                               seeds=self.seeds, config=self.run.to_dict())

    def summary(self) -> dict[str, Any]:
        """Each agent's best and last evaluation return, and the best one's distance."""
        return {"policies": "policies/",
                "best_eval_return": [round(float(v), 2) for v in self.tracker.best_score],
                "last_eval_return": [round(float(v), 2) for v in self.tracker.last_score],
                "best_eval_distance_m": [round(float(i.get("eval_performance", np.nan)), 3)
                                         for i in self.tracker.info]}

    def state_dict(self) -> dict[str, Any]:
        """The agents, the tracker and the counters."""
        return {"iteration": self.iteration, "env_steps": self.env_steps,
                "tracker": self.tracker.state_dict(),
                "backend": self.backend.state_dict(include_replay=self.config.save_replay)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`state_dict`."""
        self.iteration = int(state["iteration"])
        self.env_steps = int(state["env_steps"])
        self.tracker.load_state_dict(state["tracker"])
        self.backend.load_state_dict(state["backend"])
