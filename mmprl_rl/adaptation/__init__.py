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

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # what type checkers and the API docs (griffe) read; not run
    from mmprl_rl.adaptation.config import PRESETS, MBOAConfig
    from mmprl_rl.adaptation.gp import MapGP, MapPriorMean, gp_inputs
    from mmprl_rl.adaptation.mboa import (
        MBOA,
        AdaptationResult,
        MBOAStateError,
        Trial,
        run_adaptation,
    )
    from mmprl_rl.adaptation.posterior import IncrementalPosterior

# Names are imported on first use (as ``mmprl_rl``'s): the options (config, the standard
# library only) load without torch, so ``mmprl-adapt`` checks its arguments and reads a
# session file without importing torch and GPyTorch.
_HOMES = {
    "MBOA": "mmprl_rl.adaptation.mboa",
    "MBOAConfig": "mmprl_rl.adaptation.config",
    "PRESETS": "mmprl_rl.adaptation.config",
    "MBOAStateError": "mmprl_rl.adaptation.mboa",
    "Trial": "mmprl_rl.adaptation.mboa",
    "AdaptationResult": "mmprl_rl.adaptation.mboa",
    "run_adaptation": "mmprl_rl.adaptation.mboa",
    "MapGP": "mmprl_rl.adaptation.gp",
    "MapPriorMean": "mmprl_rl.adaptation.gp",
    "gp_inputs": "mmprl_rl.adaptation.gp",
    "IncrementalPosterior": "mmprl_rl.adaptation.posterior",
}

__all__ = ["MBOA", "PRESETS", "AdaptationResult", "IncrementalPosterior", "MBOAConfig",
           "MBOAStateError", "MapGP", "MapPriorMean", "Trial", "gp_inputs", "run_adaptation"]
assert sorted(__all__) == sorted(_HOMES)


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        value = getattr(importlib.import_module(_HOMES[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_HOMES})
