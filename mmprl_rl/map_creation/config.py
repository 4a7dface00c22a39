"""Configuration and presets of MMPRL map creation (paper Algorithm 1, Sec. IV-D)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

__all__ = ["MapCreationConfig", "PRESETS", "map_creation_preset"]


@dataclass(frozen=True)
class MapCreationConfig:
    """Everything a map-creation run depends on; saved beside the map.

    Attributes:
        domain: Domain name (``"walker2d"`` or ``"hexapod"``).
        num_agents: DDPG agents sharing the map (paper: 8).
        i_init: Per-agent I_init: before this iteration an agent never starts from the
            map (paper: 4 x 10,000 and 4 x 20,000). Length ``num_agents``.
        freq: FREQ of Algorithm 1: after I_init, an agent starts from a random elite on
            iterations with ``iteration % freq == 0``. The paper does not state its
            value (docs/design.md).
        total_map_updates: Stop after this many map updates (one update = one evaluated
            candidate offered to the map; paper: 321,000 Walker2D / 61,000 hexapod).
        steps_per_iteration: Environment steps each agent collects per iteration before
            its block of updates (paper: 1000).
        scenario: Training scenario (paper: the intact robot, ``"N"``).
        task_kwargs: Extra arguments of the domain's ``load`` (hexapod: the stairs).
        ddpg_preset: Name of the DDPG preset (``"paper"`` or ``"fast"``).
        ddpg_overrides: Field overrides of that preset.
        seed: Seed of everything (same seed, same map).
        checkpoint_every: Rounds between checkpoints (0: only at the end).
        log_every: Rounds between metric rows.
        save_replay: Whether checkpoints include the replay buffers. With them a resumed
            run is bit-identical to an uninterrupted one; without them (the ``paper``
            preset: 8 buffers of 2,000,000 transitions) the agents resume with empty
            buffers and the run continues, but not identically.
    """

    domain: str = "walker2d"
    num_agents: int = 8
    i_init: tuple[int, ...] = (10_000,) * 4 + (20_000,) * 4
    freq: int = 5
    total_map_updates: int = 321_000
    steps_per_iteration: int = 1000
    scenario: str = "N"
    task_kwargs: dict[str, Any] = field(default_factory=dict)
    ddpg_preset: str = "paper"
    ddpg_overrides: dict[str, Any] = field(default_factory=dict)
    seed: int = 0
    checkpoint_every: int = 50
    log_every: int = 5
    save_replay: bool = True

    def __post_init__(self) -> None:
        if self.num_agents < 1:
            raise ValueError(f"num_agents must be >= 1, got {self.num_agents}")
        if len(self.i_init) != self.num_agents:
            raise ValueError(f"i_init needs one value per agent ({self.num_agents}), got "
                             f"{len(self.i_init)}: {self.i_init}")
        if self.freq < 1:
            raise ValueError(f"freq must be >= 1, got {self.freq}")
        if self.total_map_updates < 1:
            raise ValueError(f"total_map_updates must be >= 1, got {self.total_map_updates}")
        if self.steps_per_iteration < 1:
            raise ValueError(f"steps_per_iteration must be >= 1, got "
                             f"{self.steps_per_iteration}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        data = asdict(self)
        data["i_init"] = list(self.i_init)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MapCreationConfig:
        """Inverse of :meth:`to_dict`."""
        data = dict(data)
        data["i_init"] = tuple(data["i_init"])
        return cls(**data)


def _split(n: int, a: int, b: int) -> tuple[int, ...]:
    return (a,) * (n - n // 2) + (b,) * (n // 2)


PRESETS: dict[str, dict[str, MapCreationConfig]] = {
    "walker2d": {
        "smoke": MapCreationConfig(
            domain="walker2d", num_agents=2, i_init=(2, 3), freq=2, total_map_updates=12,
            steps_per_iteration=100, ddpg_preset="fast",
            ddpg_overrides={"updates_per_block": 5, "batch_size": 32, "warmup_steps": 100,
                            "buffer_size": 10_000}, checkpoint_every=2,
            log_every=1),
        "demo": MapCreationConfig(
            domain="walker2d", num_agents=8, i_init=_split(8, 60, 120), freq=5,
            total_map_updates=4_000, steps_per_iteration=1000, ddpg_preset="fast",
            ddpg_overrides={"buffer_size": 300_000}, checkpoint_every=25, log_every=5),
        "paper": MapCreationConfig(domain="walker2d", total_map_updates=321_000,
                                   save_replay=False),
    },
    "hexapod": {
        "smoke": MapCreationConfig(
            domain="hexapod", num_agents=2, i_init=(2, 3), freq=2, total_map_updates=8,
            steps_per_iteration=50, task_kwargs={"terrain": "stairs"}, ddpg_preset="fast",
            ddpg_overrides={"updates_per_block": 3, "batch_size": 16, "warmup_steps": 50,
                            "buffer_size": 10_000}, checkpoint_every=2,
            log_every=1),
        # The hexapod's networks are 150x the Walker2D's (0.5 M parameters an agent):
        # one update of 8 agents at batch 256 took about 0.2 s here, so the demo uses
        # batches of 64 and 100 updates per 1000 steps (docs/map_creation.md).
        "demo": MapCreationConfig(
            domain="hexapod", num_agents=8, i_init=_split(8, 15, 30), freq=5,
            total_map_updates=800, steps_per_iteration=1000,
            task_kwargs={"terrain": "stairs"}, ddpg_preset="fast",
            ddpg_overrides={"buffer_size": 200_000, "batch_size": 64,
                            "updates_per_block": 100},
            checkpoint_every=10, log_every=2),
        "paper": MapCreationConfig(domain="hexapod", total_map_updates=61_000,
                                   task_kwargs={"terrain": "stairs"}, save_replay=False),
    },
}
"""Per domain: ``smoke`` (seconds, for tests), ``demo`` (the default: a useful map in
about 30 minutes on 2 cores) and ``paper`` (the paper's values and stopping point)."""


def map_creation_preset(domain: str, name: str, **overrides: Any) -> MapCreationConfig:
    """Returns a preset, optionally with fields replaced.

    Raises:
        ValueError: For an unknown domain or preset name.
    """
    if domain not in PRESETS:
        raise ValueError(f"no map-creation presets for domain {domain!r}; known: "
                         f"{sorted(PRESETS)}")
    if name not in PRESETS[domain]:
        raise ValueError(f"unknown preset {name!r} for {domain}; known: "
                         f"{sorted(PRESETS[domain])}")
    return replace(PRESETS[domain][name], **overrides)
