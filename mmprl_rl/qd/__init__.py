"""The quality-diversity loop (:class:`QDLoop`), its :class:`Emitter` interface, the
:class:`EmitterGroup` that runs several emitters together, and the run's configs."""

from mmprl_rl.qd.config import EmitterConfig, LoopConfig, RunConfig
from mmprl_rl.qd.emitter import Candidates, Emitter, Offspring, OffspringEmitter
from mmprl_rl.qd.group import EmitterGroup, OffspringEvaluator
from mmprl_rl.qd.loop import METRIC_FIELDS, QDLoop, RoundReport

__all__ = [
    "METRIC_FIELDS",
    "Candidates",
    "Emitter",
    "EmitterConfig",
    "EmitterGroup",
    "LoopConfig",
    "Offspring",
    "OffspringEmitter",
    "OffspringEvaluator",
    "QDLoop",
    "RoundReport",
    "RunConfig",
]
