"""DDPG hyper-parameters (paper Sec. IV-D) and named presets."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from mmprl_rl.agents.noise import NoiseSchedule
from mmprl_rl.config import Config, lookup

__all__ = ["DDPGConfig", "DDPG_PRESETS", "ddpg_preset"]

_TARGET_UPDATES = ("block", "update")
_NEWEST_MODES = ("completed", "current")


@dataclass(frozen=True)
class DDPGConfig(Config):
    """Everything that sets how one DDPG agent learns.

    The defaults are the paper's values (Sec. IV-D). How many environment steps come
    between two update blocks is the emitter's ``steps_per_iteration`` (the paper: 1000),
    and the agents' seeds come from the run's seed.

    Attributes:
        lr_actor: Adam learning rate of the actor (paper: 1e-4).
        lr_critic: Adam learning rate of the critic (paper: 1e-4).
        gamma: Discount factor (paper: 0.99).
        tau: Soft target update rate, ``target <- (1 - tau) target + tau online``
            (paper: 0.01).
        buffer_size: Replay capacity in transitions (paper: 2,000,000).
        updates_per_block: Gradient updates per block (paper: 1000).
        batch_size: Transitions per update (paper: 1).
        newest_fraction: Guaranteed share of newest-episode transitions (paper: 0.05);
            see :mod:`mmprl_rl.agents.replay` for the exact rule.
        newest: Which episode is the newest: ``"completed"`` or ``"current"``.
        noise: Exploration noise schedule (paper: 15% / 10% / 5% of the control range
            for 50 / 50 / remaining episodes).
        target_update: ``"block"``: one soft target update after each block (the paper:
            "after which the soft target policy and critic is also updated");
            ``"update"``: one after every gradient update (the usual DDPG/TD3 practice).
        warmup_steps: Transitions the buffer must hold before the first update block.
        flush_denormal: Flush subnormal floats to zero during update blocks (not a
            hyper-parameter of the paper: a CPU speed setting; see
            :mod:`mmprl_rl.agents.numerics`).
    """

    lr_actor: float = 1e-4
    lr_critic: float = 1e-4
    gamma: float = 0.99
    tau: float = 0.01
    buffer_size: int = 2_000_000
    updates_per_block: int = 1000
    batch_size: int = 1
    newest_fraction: float = 0.05
    newest: Literal["completed", "current"] = "completed"
    noise: NoiseSchedule = field(default_factory=NoiseSchedule)
    target_update: Literal["block", "update"] = "block"
    warmup_steps: int = 0
    flush_denormal: bool = True

    def __post_init__(self) -> None:
        for name in ("lr_actor", "lr_critic"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DDPGConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"DDPGConfig.gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"DDPGConfig.tau must be in (0, 1], got {self.tau}")
        for name in ("buffer_size", "updates_per_block", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DDPGConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.warmup_steps < 0:
            raise ValueError(f"DDPGConfig.warmup_steps must be >= 0, got {self.warmup_steps}")
        if not 0.0 <= self.newest_fraction <= 1.0:
            raise ValueError(f"DDPGConfig.newest_fraction must be in [0, 1], got "
                             f"{self.newest_fraction}")
        if self.newest not in _NEWEST_MODES:
            raise ValueError(f"DDPGConfig.newest must be one of {_NEWEST_MODES}, got "
                             f"{self.newest!r}")
        if self.target_update not in _TARGET_UPDATES:
            raise ValueError(f"DDPGConfig.target_update must be one of {_TARGET_UPDATES}, "
                             f"got {self.target_update!r}")


DDPG_PRESETS: dict[str, DDPGConfig] = {
    # Paper Sec. IV-D, verbatim.
    "paper": DDPGConfig(),
    # A modern setting for a 2-core laptop: minibatches of 256 (one update of 256 costs far
    # less than 256 updates of 1), a quarter of an update per env step, 1e-3 / 1e-3
    # learning rates, Polyak averaging after every update. Chosen by measured return per
    # wall-clock second (docs/agents.md, "Presets").
    "fast": DDPGConfig(lr_actor=1e-3, lr_critic=1e-3, tau=0.005, batch_size=256,
                       updates_per_block=250, target_update="update", warmup_steps=1000),
}
"""Named DDPG settings: ``"paper"`` and ``"fast"``."""


def ddpg_preset(name: str, **overrides: Any) -> DDPGConfig:
    """Returns the named preset, optionally with some fields changed.

    Raises:
        ConfigError: ``name`` is not a preset (the message lists them).
    """
    return lookup(DDPG_PRESETS, name, what="DDPG preset").replace(**overrides)
