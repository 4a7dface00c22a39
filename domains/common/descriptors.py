"""Behaviour descriptor spaces: bounds, quantisation, normalisation (paper Sec. IV-A).

A descriptor space maps a raw continuous descriptor (six numbers for both robots) to a
grid cell of the behaviour-performance map. Quantisation follows the paper: "each entry
is quantized uniformly to 5 values between the min and max value of the entry", i.e. an
entry becomes the nearest of ``bins`` evenly spaced values ``linspace(low, high, bins)``
(values outside the bounds go to the end values). For the hexapod's stance fractions with
bounds [0, 1] and 5 bins that is exactly the paper's {0, 0.25, 0.5, 0.75, 1}.

The bounds are part of an archive's identity: they carry a ``version`` and are stored with
every saved map, and loading a map checks them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["DescriptorSpace"]


@dataclass(frozen=True)
class DescriptorSpace:
    """Bounds and resolution of a behaviour descriptor.

    Attributes:
        name: Identifier, e.g. ``"walker2d_joint_sums"``.
        version: Bumped whenever the bounds change; stored with archives.
        low: Lower bound of each entry.
        high: Upper bound of each entry.
        bins: Number of quantisation values per entry (the paper uses 5).
        labels: Optional human name of each entry.
    """

    name: str
    version: int
    low: tuple[float, ...]
    high: tuple[float, ...]
    bins: tuple[int, ...]
    labels: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.low)
        if n == 0 or len(self.high) != n or len(self.bins) != n:
            raise ValueError(
                f"DescriptorSpace {self.name!r}: low/high/bins must have the same non-zero "
                f"length, got {len(self.low)}/{len(self.high)}/{len(self.bins)}"
            )
        for i, (lo, hi, b) in enumerate(zip(self.low, self.high, self.bins, strict=True)):
            if not hi > lo:
                raise ValueError(f"DescriptorSpace {self.name!r}: entry {i} needs high > low, "
                                 f"got low={lo}, high={hi}")
            if int(b) < 2:
                raise ValueError(f"DescriptorSpace {self.name!r}: entry {i} needs bins >= 2, "
                                 f"got {b}")
        if self.labels and len(self.labels) != n:
            raise ValueError(f"DescriptorSpace {self.name!r}: {len(self.labels)} labels for "
                             f"{n} entries")

    @classmethod
    def uniform(cls, name: str, version: int, *, low: Sequence[float], high: Sequence[float],
                bins: int = 5, labels: Sequence[str] = ()) -> DescriptorSpace:
        """Builds a space with the same number of bins on every entry."""
        return cls(name=name, version=version, low=tuple(float(x) for x in low),
                   high=tuple(float(x) for x in high), bins=(int(bins),) * len(low),
                   labels=tuple(labels))

    @property
    def ndim(self) -> int:
        """Number of descriptor entries."""
        return len(self.low)

    @property
    def grid_shape(self) -> tuple[int, ...]:
        """Shape of the map's grid."""
        return tuple(int(b) for b in self.bins)

    def _check(self, raw: np.ndarray) -> np.ndarray:
        raw = np.asarray(raw, dtype=np.float64)
        if raw.shape[-1:] != (self.ndim,):
            raise ValueError(f"{self.name}: descriptor must end in size {self.ndim}, got shape "
                             f"{raw.shape}")
        if not np.all(np.isfinite(raw)):
            raise ValueError(f"{self.name}: descriptor has non-finite values: {raw}")
        return raw

    def index(self, raw: np.ndarray | Sequence[float]) -> np.ndarray:
        """Grid index of each raw descriptor (nearest quantisation value, clipped).

        Args:
            raw: Array of shape ``(..., ndim)``.

        Returns:
            Integer array of the same shape with entries in ``[0, bins)``.
        """
        raw = self._check(raw)
        low = np.asarray(self.low)
        high = np.asarray(self.high)
        steps = np.asarray(self.bins) - 1
        scaled = (raw - low) / (high - low) * steps
        # floor(x + 0.5): ties go up, deterministically (np.rint would round half to even).
        return np.clip(np.floor(scaled + 0.5), 0, steps).astype(np.int64)

    def value(self, index: np.ndarray | Sequence[int]) -> np.ndarray:
        """Quantised descriptor value of grid indices (inverse of :meth:`index`)."""
        index = np.asarray(index)
        low = np.asarray(self.low)
        high = np.asarray(self.high)
        steps = np.asarray(self.bins) - 1
        return low + index / steps * (high - low)

    def normalise_index(self, index: np.ndarray | Sequence[int]) -> np.ndarray:
        """Grid indices scaled to [0, 1] per entry (M-BOA's kernel input, Sec. II-B-2)."""
        return np.asarray(index, dtype=np.float64) / (np.asarray(self.bins) - 1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form, stored with archives."""
        return {"name": self.name, "version": self.version, "low": list(self.low),
                "high": list(self.high), "bins": list(self.bins), "labels": list(self.labels)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DescriptorSpace:
        """Inverse of :meth:`to_dict`."""
        return cls(name=str(data["name"]), version=int(data["version"]),
                   low=tuple(float(x) for x in data["low"]),
                   high=tuple(float(x) for x in data["high"]),
                   bins=tuple(int(x) for x in data["bins"]),
                   labels=tuple(data.get("labels", ())))
