"""The quality-diversity loop (:class:`QDLoop`), its :class:`Emitter` interface and configs."""

from mmprl_rl.qd.config import EmitterConfig, LoopConfig, RunConfig
from mmprl_rl.qd.emitter import Candidates, Emitter, Remeasured
from mmprl_rl.qd.loop import METRIC_FIELDS, QDLoop, RoundReport

__all__ = [
    "METRIC_FIELDS",
    "Candidates",
    "Emitter",
    "EmitterConfig",
    "LoopConfig",
    "QDLoop",
    "Remeasured",
    "RoundReport",
    "RunConfig",
]
