"""The configuration of one quality-diversity run: the robot, the loop and an emitter.

``RunConfig`` is what ``config.json`` of a run holds and what a recipe's ``--preset``,
``--config FILE`` and ``--set key=value`` produce; every field can be overridden from the
command line (:mod:`mmprl_rl.config`). Its ``emitter`` field holds the configuration of
whichever emitter the run uses, stored with its ``kind``::

    {"domain": "walker2d", "seed": 0, "scenario": "N", "task_kwargs": {},
     "loop": {"total_map_updates": 4000, ...},
     "emitter": {"kind": "mmprl", "num_agents": 8, ..., "ddpg": {"batch_size": 256, ...}},
     "side_emitters": {"iso_line": {"kind": "iso_line", "offspring": 16, ...}}}
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from mmprl_rl.config import Config, ConfigError, Registered, from_dict
from mmprl_rl.networks import NetworkSizes
from mmprl_rl.sim.seeding import RESERVED_STREAMS

if TYPE_CHECKING:
    from mmprl_rl.qd.emitter import Emitter

__all__ = ["ENTRY_POINT_GROUP", "EmitterConfig", "LoopConfig", "RunConfig", "upgrade_run_dict"]

_NAME = re.compile(r"[a-z][a-z0-9_]*")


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
            (:func:`mmprl_rl.sim.reevaluation.reevaluate`; 0: never). A map's stored best is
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


ENTRY_POINT_GROUP = "mmprl_rl.emitters"
"""The entry-point group of emitter kinds: the library's own (``pyproject.toml``) and
those of any installed package; a user's module can also register one by subclassing
(``--plugin``)."""


@dataclass(frozen=True)
class EmitterConfig(Registered):
    """Base of every emitter's configuration; a subclass sets ``kind`` and :meth:`make`.

    A subclass defined anywhere (a user's module imported with ``--plugin``, or a
    package's ``mmprl_rl.emitters`` entry point) is registered under its ``kind`` and
    can be chosen in a config file (``emitter: {kind: ...}`` or ``side_emitters: {name:
    {kind: ...}}``).

    Attributes:
        options: The keyword options :meth:`build` passes on to :meth:`make` (how to
            execute the emitter, e.g. ``("backend",)`` for the DDPG agents).
    """

    kind: ClassVar[str] = ""
    options: ClassVar[tuple[str, ...]] = ()
    _registry: ClassVar[dict[str, type]] = {}

    @classmethod
    def registered(cls) -> dict[str, type]:
        """The emitter kinds: the entry points' (the library's ``mmprl``, ``gaussian``,
        ``ddpg``, ``iso_line``) and those registered by subclassing."""
        from importlib.metadata import entry_points

        known = super().registered()
        for point in entry_points(group=ENTRY_POINT_GROUP):
            if point.name not in known:
                point.load()  # defining the class registers it
        return super().registered()

    def build(self, run: RunConfig, *, stream: str | None = None, **options: Any) -> Emitter:
        """The emitter for ``run``.

        Args:
            run: The run (``run.emitter`` is this config, or a run made for a side emitter).
            stream: The name its generators and simulations are seeded by
                (:mod:`mmprl_rl.sim.seeding`; default: its ``kind``).
            **options: How to execute it (:attr:`options`).

        Raises:
            TypeError: For an option the kind does not take.
        """
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            allowed = ", ".join(self.options) or "none"
            raise TypeError(f"{type(self).__name__}.build: unknown options {unknown} "
                            f"(allowed: {allowed})")
        return self.make(run, stream=stream or self.kind, **options)

    def make(self, run: RunConfig, *, stream: str, **options: Any) -> Emitter:
        """The emitter itself (:meth:`build` checked the options)."""
        raise NotImplementedError(f"{type(self).__name__} must define make()")

    def describe(self) -> str:
        """One phrase of what the emitter runs, for the line a recipe prints first."""
        return f"emitter {self.kind}"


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
        side_emitters: Emitters that run beside ``emitter`` every round, by name (e.g.
            ``{"iso_line": IsoLineConfig(offspring=16)}``: iso+line children beside
            MMPRL's agents; default none, the paper's Algorithm 1). Their candidates
            enter the map after ``emitter``'s, in the order given; a name seeds the
            emitter's streams (:mod:`mmprl_rl.sim.seeding`). ``--set
            side_emitters.NAME=null`` removes one.
    """

    domain: str
    emitter: EmitterConfig
    loop: LoopConfig = field(default_factory=LoopConfig)
    scenario: str = "N"
    task_kwargs: dict[str, Any] = field(default_factory=dict)
    network: NetworkSizes = field(default_factory=NetworkSizes)
    seed: int = 0
    side_emitters: dict[str, EmitterConfig] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.emitter, EmitterConfig):
            raise TypeError(f"RunConfig.emitter must be an EmitterConfig, got "
                            f"{type(self.emitter).__name__}")
        if isinstance(self.seed, bool) or not 0 <= self.seed <= 2**32 - 1:
            raise ValueError(f"seed must be an integer from 0 to {2**32 - 1} (NumPy's and "
                             f"MuJoCo's seeds are unsigned 32-bit), got {self.seed}")
        taken = RESERVED_STREAMS | {type(self.emitter).kind}
        for name, side in self.side_emitters.items():
            if not _NAME.fullmatch(str(name)) or name in taken:
                raise ValueError(f"side emitter name {name!r}: needs lower-case letters, "
                                 f"digits and _, and none of {sorted(taken)}")
            if not isinstance(side, EmitterConfig):
                raise TypeError(f"side_emitters[{name!r}] must be an EmitterConfig, got "
                                f"{type(side).__name__}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunConfig:
        """:func:`~mmprl_rl.config.from_dict`, after reading a ``config.json`` written
        before side emitters (:func:`upgrade_run_dict`)."""
        return from_dict(cls, upgrade_run_dict(data))


# Options of the MMPRL emitter that left the library, and the value that means "off".
_REMOVED_DOC = 'docs/results.md, "Options measured and removed"'
_REMOVED_OPTIONS = {"policy_gradient": ("offspring", 0), "remeasure": ("top", 0)}


def upgrade_run_dict(data: Mapping[str, Any]) -> dict[str, Any]:
    """A run configuration saved when iso+line children were an option of the MMPRL
    emitter (``emitter.iso_line.offspring``), in today's form: the children as the side
    emitter ``iso_line``; the removed options dropped when they were off.

    Raises:
        ConfigError: If the run used an option that left the library (docs/results.md,
            "Options measured and removed").
    """
    data = dict(data)
    emitter = data.get("emitter")
    if not isinstance(emitter, Mapping) or not any(
            key in emitter for key in ("iso_line", *_REMOVED_OPTIONS)):
        return data
    emitter = dict(emitter)
    for option, (key, off) in _REMOVED_OPTIONS.items():
        value = dict(emitter.pop(option, None) or {}).get(key, off)
        if value != off:
            raise ConfigError(f"emitter.{option}.{key} is {value}: that option left the "
                              f"library ({_REMOVED_DOC}); this run cannot be read")
    iso = dict(emitter.pop("iso_line", None) or {})
    if iso.get("offspring", 0) > 0:
        for key, default in (("confirm", False), ("parents", "uniform"), ("episodes", 1)):
            if iso.get(key, default) != default:
                raise ConfigError(f"emitter.iso_line.{key} is {iso[key]!r}: that option left "
                                  f"the library ({_REMOVED_DOC}); this run cannot be read")
        sides = dict(data.get("side_emitters") or {})
        sides.setdefault("iso_line", {"kind": "iso_line", **{
            k: iso[k] for k in ("offspring", "iso_sigma", "line_sigma") if k in iso}})
        data["side_emitters"] = sides
    data["emitter"] = emitter
    return data
