"""M-BOA adaptation: recall a working elite from the map after damage (paper Sec. II-B-2).

* :class:`MBOA` - ask/tell optimiser over a map's elites (``suggest`` / ``observe``).
* :func:`run_adaptation` - the simulated loop driving it with an ``evaluate(index)`` function.
* :class:`MBOAConfig`, :data:`PRESETS` - validated options, presets ``"paper"`` and ``"ite"``.
* :class:`MapGP`, :class:`MapPriorMean` - the GPyTorch model (prior mean = the map).
* :class:`IncrementalPosterior` - the O(N t) per-trial exact posterior update M-BOA uses.
"""

from mmprl_rl.adaptation.gp import MapGP, MapPriorMean, gp_inputs
from mmprl_rl.adaptation.mboa import (
    MBOA,
    AdaptationResult,
    BestObservation,
    MBOAStateError,
    Observation,
    Suggestion,
    run_adaptation,
)
from mmprl_rl.adaptation.posterior import IncrementalPosterior
from mmprl_rl.adaptation.presets import PRESETS, MBOAConfig

__all__ = [
    "MBOA",
    "MBOAConfig",
    "PRESETS",
    "MBOAStateError",
    "Suggestion",
    "Observation",
    "BestObservation",
    "AdaptationResult",
    "run_adaptation",
    "MapGP",
    "MapPriorMean",
    "gp_inputs",
    "IncrementalPosterior",
]
