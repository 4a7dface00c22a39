"""The configuration of one quality-diversity run: the robot, the loop and an emitter.

``RunConfig`` is what ``config.json`` of a run holds and what a recipe's ``--preset``,
``--config FILE`` and ``--set key=value`` produce; every field can be overridden from the
command line (:mod:`mmprl_rl.config`). Its ``emitter`` field holds the configuration of
whichever emitter the run uses, stored with its ``kind``::

    {"domain": "walker2d", "seed": 0, "scenario": "N", "task_kwargs": {},
     "loop": {"total_map_updates": 4000, ...},
     "emitter": {"kind": "mmprl", "num_agents": 8, ..., "ddpg": {"batch_size": 256, ...}}}
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from mmprl_rl.config import Config, Registered
from mmprl_rl.networks import NetworkSizes

if TYPE_CHECKING:
    from mmprl_rl.qd.emitter import Emitter

__all__ = ["EmitterConfig", "LoopConfig", "RunConfig"]


@dataclass(frozen=True)
class LoopConfig(Config):
    """Budget and bookkeeping of the loop.

    Attributes:
        total_map_updates: Stop once this many candidates were offered to the map (one
            map update = one evaluated candidate; the paper: 321,000 Walker2D / 61,000
            hexapod). Rounds are whole, so a run may pass it by less than one round.
        total_env_steps: Also stop once this many environment steps were taken (None: no
            step budget); checked between rounds.
        log_every: Rounds between ``metrics.csv`` rows (0: only the last round).
        checkpoint_every: Rounds between checkpoints (0: only at the end).
        reevaluate_top: Best elites re-run on fresh episodes for ``reevaluation.csv``
            (:func:`mmprl_rl.reevaluation.reevaluate`; 0: never). A map's stored best is
            one lucky episode; the re-evaluated best is the number to trust.
        reevaluate_episodes: Fresh episodes per re-run elite.
        reevaluate_every: Rounds between re-evaluations (0: only at the end of the run).
    """

    total_map_updates: int = 321_000
    total_env_steps: int | None = None
    log_every: int = 5
    checkpoint_every: int = 50
    reevaluate_top: int = 20
    reevaluate_episodes: int = 5
    reevaluate_every: int = 0

    def __post_init__(self) -> None:
        if self.total_map_updates < 1:
            raise ValueError(f"total_map_updates must be >= 1, got {self.total_map_updates}")
        if self.total_env_steps is not None and self.total_env_steps < 1:
            raise ValueError(f"total_env_steps must be >= 1 or null, got "
                             f"{self.total_env_steps}")
        for name in ("log_every", "checkpoint_every", "reevaluate_top", "reevaluate_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.reevaluate_episodes < 1:
            raise ValueError(f"reevaluate_episodes must be >= 1, got "
                             f"{self.reevaluate_episodes}")


@dataclass(frozen=True)
class EmitterConfig(Registered):
    """Base of every emitter's configuration; a subclass sets ``kind`` and :meth:`build`.

    A subclass defined anywhere (a user's module imported with ``--plugin``) is
    registered under its ``kind`` and can be chosen in a config file
    (``emitter: {kind: ...}``).
    """

    kind: ClassVar[str] = ""
    _registry: ClassVar[dict[str, type]] = {}

    @classmethod
    def registered(cls) -> dict[str, type]:
        """The emitter kinds: the library's (``mmprl``, ``gaussian``, ``ddpg``) and users'."""
        import mmprl_rl.emitters  # noqa: F401 - registers the library's kinds

        return super().registered()

    def build(self, run: RunConfig, **options: Any) -> Emitter:
        """The emitter for ``run`` (``options``: how to execute it, e.g. a Ray backend)."""
        raise NotImplementedError(f"{type(self).__name__} must define build()")


@dataclass(frozen=True)
class RunConfig(Config):
    """Everything a quality-diversity run depends on; saved as ``config.json``.

    Attributes:
        domain: Domain name (``"walker2d"``, ``"hexapod"`` or a registered one).
        emitter: The emitter's configuration (its ``kind`` says which emitter).
        loop: Budget, logging and checkpoints.
        scenario: Scenario of the training simulations (the paper: the intact robot).
        task_kwargs: Extra arguments of the domain's ``load`` (hexapod: the stairs).
        network: Changes to the domain's network sizes (default: none, the paper's).
        seed: Seed of everything (same seed, same map).
    """

    domain: str
    emitter: EmitterConfig
    loop: LoopConfig = field(default_factory=LoopConfig)
    scenario: str = "N"
    task_kwargs: dict[str, Any] = field(default_factory=dict)
    network: NetworkSizes = field(default_factory=NetworkSizes)
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.emitter, EmitterConfig):
            raise TypeError(f"RunConfig.emitter must be an EmitterConfig, got "
                            f"{type(self.emitter).__name__}")
