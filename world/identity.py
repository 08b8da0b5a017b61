"""UVDAR identities: blinking frequencies per UAV and uvdar_core's frequency classifier."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from emulator.errors import ConfigError

#: The real system's default frequency set (uvdar_core's pose calculator) [code];
#: 2 frequencies per target: target k blinks (f[2k], f[2k+1]).
REAL_FREQUENCIES_HZ: tuple[float, ...] = (5.0, 6.0, 8.0, 10.0, 15.0, 30.0)
#: Frequency span of generated tables when more than 3 UAVs need distinct identities.
GENERATED_SPAN_HZ: tuple[float, float] = (5.0, 30.0)
#: Frequency classifier of uvdar_core [code]: bands in period space between neighbouring
#: known periods at this ratio, overall limits 3 .. 36 Hz.
CLASSIFIER_MIN_HZ: float = 3.0
CLASSIFIER_MAX_HZ: float = 36.0
BOUNDARY_RATIO: float = 0.7

FREQUENCIES_PER_TARGET = 2


def default_frequency_table(n: int) -> NDArray[np.float64]:
    """The classifier's known frequencies for ``n`` UAVs (2 per UAV, Hz): the real
    system's set (5, 6, 8, 10, 15, 30 Hz) when it suffices (n <= 3), else ``2 n``
    frequencies evenly spaced in period over 5 .. 30 Hz (an emulator convenience: the
    real system cannot separate that many, see docs/uvdar.md)."""
    if n < 1:
        raise ConfigError(f"uvdar: need at least one UAV for a frequency table, got {n}")
    if FREQUENCIES_PER_TARGET * n <= len(REAL_FREQUENCIES_HZ):
        return np.array(REAL_FREQUENCIES_HZ[: FREQUENCIES_PER_TARGET * n])
    lo, hi = GENERATED_SPAN_HZ
    return 1.0 / np.linspace(1.0 / lo, 1.0 / hi, FREQUENCIES_PER_TARGET * n)


class FrequencyClassifier:
    """uvdar_core's frequency classifier [code]: the known frequencies, sorted by period,
    split period space into contiguous bands (boundary at ``BOUNDARY_RATIO`` between
    neighbouring periods, outer limits 3 and 36 Hz). A blink frequency maps to the index
    (in the given order) of the band it falls in, or -1 outside all bands. Two
    frequencies in one band are indistinguishable: that is the aliasing of the real
    system."""

    def __init__(self, frequencies_hz: ArrayLike) -> None:
        f = np.asarray(frequencies_hz, dtype=float).reshape(-1)
        if len(f) == 0 or not np.all(np.isfinite(f)) or np.any(f <= 0):
            raise ConfigError(f"uvdar: classifier frequencies must be positive, got {f.tolist()}")
        if len(np.unique(f)) != len(f):
            raise ConfigError(f"uvdar: classifier frequencies must be distinct, got {f.tolist()}")
        self.frequencies_hz = f
        order = np.argsort(-1.0 / f, kind="stable")  # longest period first
        period = 1.0 / f[order]
        bottoms = np.empty(len(f))
        bottoms[:-1] = period[:-1] * (1.0 - BOUNDARY_RATIO) + period[1:] * BOUNDARY_RATIO
        bottoms[-1] = 1.0 / CLASSIFIER_MAX_HZ
        # edges, descending in period: band i of the sorted list is (edges[i+1], edges[i])
        self._edges = np.concatenate([[1.0 / CLASSIFIER_MIN_HZ], bottoms])
        self._order = order

    def band(self, frequency_hz: ArrayLike) -> NDArray[np.int64]:
        """Band index (position in the known list) of each frequency, -1 if none."""
        q = -1.0 / np.asarray(frequency_hz, dtype=float)
        neg_edges = -self._edges  # ascending
        pos = np.searchsorted(neg_edges, q, side="right") - 1
        ok = (pos >= 0) & (pos < len(self._order)) & (q > neg_edges[np.clip(pos, 0, None)])
        return np.where(ok, self._order[np.clip(pos, 0, len(self._order) - 1)], -1)

    def target(self, frequency_hz: ArrayLike) -> NDArray[np.int64]:
        """Target index (band // 2, two frequencies per target) or -1."""
        b = self.band(frequency_hz)
        return np.where(b >= 0, b // FREQUENCIES_PER_TARGET, -1)

