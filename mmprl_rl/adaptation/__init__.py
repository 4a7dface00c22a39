"""M-BOA adaptation: recall a working elite from the map after damage (paper Sec. II-B-2).

* :class:`MBOA` - ask/tell optimiser over a map's elites (``suggest`` / ``observe``), whose
  trials are :class:`Trial` records.
* :func:`run_adaptation` - the simulated loop driving it with an ``evaluate(index)`` function.
* :class:`MBOAConfig`, :data:`PRESETS` - validated options, presets ``"paper"`` and ``"ite"``.
* :class:`MapGP`, :class:`MapPriorMean` - the GPyTorch model (prior mean = the map).
* :class:`IncrementalPosterior` - the O(N t) per-trial exact posterior update M-BOA uses.

M-BOA over a :class:`~mmprl_rl.archive.GridArchive` in a damaged or changed scenario (the
paper's adaptation experiments) is :mod:`mmprl_rl.adaptation.experiments`.
"""

from mmprl_rl.adaptation.config import PRESETS, MBOAConfig
from mmprl_rl.adaptation.gp import MapGP, MapPriorMean, gp_inputs
from mmprl_rl.adaptation.mboa import MBOA, AdaptationResult, MBOAStateError, Trial, run_adaptation
from mmprl_rl.adaptation.posterior import IncrementalPosterior

__all__ = [
    "MBOA",
    "MBOAConfig",
    "PRESETS",
    "MBOAStateError",
    "Trial",
    "AdaptationResult",
    "run_adaptation",
    "MapGP",
    "MapPriorMean",
    "gp_inputs",
    "IncrementalPosterior",
]
