"""M-BOA options and named presets (paper Sec. II-B-2 and III-C "Hyperparameters").

Two presets are defined:

* ``"paper"`` (the default): the MMPRL paper's values, kappa = 0.05, alpha = 0.95,
  rho = 0.3, sigma_noise = 0.001. The paper does not state its trial cap; its hexapod T25
  case averaged 27.3 trials, so the cap was above 20, and its Fig. 7 runs 50 trials, so we
  use ``max_trials = 50``.
* ``"ite"``: the original IT&E code (Cully et al. 2015, ``resibots/ITE``,
  ``hexa_bomean.cpp``): length scale 0.4, stop at 0.9 of the best prediction or after 20
  trials, kappa = 0.05. That code adds 0.001 to the diagonal of K, i.e. a noise *variance*
  of 0.001, so its sigma_noise is sqrt(0.001) ~= 0.0316 (not 0.001).

See ``docs/adaptation.md`` for the reasoning behind every default.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

__all__ = ["MBOAConfig", "PRESETS", "MIN_SIGMA_NOISE"]

#: Smallest allowed sigma_noise (in units of the normalised performance, i.e. relative to
#: the unit signal standard deviation): sigma_noise**2 = 1e-12 is where the float64 rank-one
#: Cholesky updates still keep ~4 significant digits when a cell is tested twice.
MIN_SIGMA_NOISE = 1e-6


def _check_real(name: str, value: Any, *, low: float, low_inclusive: bool,
                high: float = math.inf, high_inclusive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"MBOA option {name} must be a real number, got {value!r} "
                        f"({type(value).__name__})")
    value = float(value)
    lo_ok = value >= low if low_inclusive else value > low
    hi_ok = value <= high if high_inclusive else value < high
    if not (math.isfinite(value) and lo_ok and hi_ok):
        lo_b = "[" if low_inclusive else "("
        hi_b = "]" if high_inclusive else ")"
        hi_s = "inf" if math.isinf(high) else f"{high:g}"
        raise ValueError(f"MBOA option {name}={value!r} is out of range: allowed "
                         f"{lo_b}{low:g}, {hi_s}{hi_b}")
    return value


@dataclass(frozen=True)
class MBOAConfig:
    """Validated M-BOA options (paper Sec. II-B-2).

    Attributes:
        kappa: Exploration weight of the UCB acquisition ``mu + kappa * sigma``; >= 0.
        alpha: Stopping ratio: stop once the best observed performance is
            ``>= alpha * max_x mu_t(x)``; in (0, 1]. ``None`` disables this rule so that
            only ``max_trials`` stops the search (the paper's Fig. 7 runs).
        rho: Length scale of the Matern 5/2 kernel on descriptors normalised to [0, 1]^d;
            > 0.
        sigma_noise: Observation-noise standard deviation in units of the normalised
            performance (see ``performance_scale``); K gets ``sigma_noise**2 * I``;
            >= 1e-6.
        max_trials: Maximum number of trials (observations); integer >= 1.
        performance_scale: Performances are divided by this before the GP (whose signal
            variance is 1) and multiplied back in every reported number. ``None`` (default)
            uses the largest absolute performance in the map, so the best elite has prior
            mean 1 (or 1.0 if the map is all zeros). Pass ``1.0`` to run the GP in raw units
            exactly as the IT&E code did. > 0.
        allow_repeats: Whether an already tested elite may be suggested again (the IT&E code
            allows it; with a tiny noise a repeat happens only when no untested elite has a
            higher UCB than the best observation).
    """

    kappa: float = 0.05
    alpha: float | None = 0.95
    rho: float = 0.3
    sigma_noise: float = 0.001
    max_trials: int = 50
    performance_scale: float | None = None
    allow_repeats: bool = True

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "kappa", _check_real("kappa", self.kappa, low=0.0, low_inclusive=True))
        if self.alpha is not None:
            set_(self, "alpha", _check_real("alpha", self.alpha, low=0.0, low_inclusive=False,
                                            high=1.0, high_inclusive=True))
        set_(self, "rho", _check_real("rho", self.rho, low=0.0, low_inclusive=False))
        set_(self, "sigma_noise", _check_real("sigma_noise", self.sigma_noise,
                                              low=MIN_SIGMA_NOISE, low_inclusive=True))
        if isinstance(self.max_trials, bool) or not isinstance(self.max_trials, int):
            raise TypeError(f"MBOA option max_trials must be an int >= 1, got "
                            f"{self.max_trials!r} ({type(self.max_trials).__name__})")
        if self.max_trials < 1:
            raise ValueError(f"MBOA option max_trials={self.max_trials} is out of range: "
                             f"allowed integers >= 1")
        if self.performance_scale is not None:
            set_(self, "performance_scale",
                 _check_real("performance_scale", self.performance_scale, low=0.0,
                             low_inclusive=False))
        if not isinstance(self.allow_repeats, bool):
            raise TypeError(f"MBOA option allow_repeats must be a bool, got "
                            f"{self.allow_repeats!r}")

    @classmethod
    def from_preset(cls, name: str = "paper", **overrides: Any) -> MBOAConfig:
        """Builds a config from a named preset, with some options overridden.

        Args:
            name: ``"paper"`` or ``"ite"`` (see :data:`PRESETS`).
            **overrides: Any :class:`MBOAConfig` field, e.g. ``rho=0.2``.

        Raises:
            ValueError: Unknown preset name or out-of-range option.
            TypeError: Unknown option name or wrong option type.
        """
        if name not in PRESETS:
            raise ValueError(f"unknown M-BOA preset {name!r}; allowed: {sorted(PRESETS)}")
        return PRESETS[name].replace(**overrides)

    def replace(self, **overrides: Any) -> MBOAConfig:
        """A copy with some options changed (validated again)."""
        allowed = [f.name for f in dataclasses.fields(self)]
        unknown = sorted(set(overrides) - set(allowed))
        if unknown:
            raise TypeError(f"unknown M-BOA option(s) {unknown}; allowed: {allowed}")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (for saving resolved configs beside results)."""
        return dataclasses.asdict(self)


#: Named presets: ``"paper"`` (MMPRL Sec. III-C) and ``"ite"`` (the IT&E code's values).
PRESETS: dict[str, MBOAConfig] = {
    "paper": MBOAConfig(),
    "ite": MBOAConfig(kappa=0.05, alpha=0.9, rho=0.4, sigma_noise=math.sqrt(1e-3),
                      max_trials=20),
}
