"""DDPG (paper Sec. IV-D) and TD3 hyper-parameters, and named presets."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from mmprl_rl.agents.noise import NoiseSchedule
from mmprl_rl.config import Config, lookup

__all__ = ["DDPGConfig", "DDPG_PRESETS", "ddpg_preset"]

_TARGET_UPDATES = ("block", "update")
_NEWEST_MODES = ("completed", "current")
_ALGORITHMS = ("ddpg", "td3")


@dataclass(frozen=True)
class DDPGConfig(Config):
    """Everything that sets how one DDPG (or TD3) agent learns.

    The defaults are the paper's values (Sec. IV-D). How many environment steps come
    between two update blocks is the emitter's ``steps_per_iteration`` (the paper: 1000),
    and the agents' seeds come from the run's seed. ``algorithm="td3"`` swaps the paper's
    DDPG for TD3 (Fujimoto et al. 2018; the paper, Sec. III-C: "other methods can also be
    used"); the last three settings are TD3's, with the TD3 paper's defaults, and are
    unused with DDPG (docs/agents.md, "TD3").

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
            ``"update"``: one after every gradient update (the usual DDPG/TD3 practice;
            with TD3, after every actor update, i.e. every ``policy_delay``-th update).
        warmup_steps: Transitions the buffer must hold before the first update block.
        flush_denormal: Flush subnormal floats to zero during update blocks (not a
            hyper-parameter of the paper: a CPU speed setting; see
            :mod:`mmprl_rl.agents.numerics`).
        algorithm: ``"ddpg"`` (the paper's) or ``"td3"``: twin critics and the minimum of
            their targets, target policy smoothing, delayed actor and target updates.
        policy_delay: TD3: the actor and the target networks are updated on every
            ``policy_delay``-th critic update (TD3 paper: 2).
        target_noise: TD3: std of the Gaussian smoothing noise added to the target
            actor's action, as a fraction of the action range's half-width
            ``(action_high - action_low) / 2`` (TD3 paper: 0.2 on [-1, 1]).
        target_noise_clip: TD3: the smoothing noise is clipped to ``+-`` this fraction of
            the half-width (TD3 paper: 0.5 on [-1, 1]).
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
    algorithm: Literal["ddpg", "td3"] = "ddpg"
    policy_delay: int = 2
    target_noise: float = 0.2
    target_noise_clip: float = 0.5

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
        if self.algorithm not in _ALGORITHMS:
            raise ValueError(f"DDPGConfig.algorithm must be one of {_ALGORITHMS}, got "
                             f"{self.algorithm!r}")
        if int(self.policy_delay) < 1:
            raise ValueError(f"DDPGConfig.policy_delay must be >= 1, got {self.policy_delay}")
        for name in ("target_noise", "target_noise_clip"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"DDPGConfig.{name} must be >= 0 (a fraction of the action "
                                 f"range's half-width), got {getattr(self, name)}")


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
