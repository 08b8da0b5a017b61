"""Distributions over seeds: median, quartiles and a seeded bootstrap CI of the median.

Quartiles are numpy's default (linear interpolation between order statistics). The CI is
the percentile bootstrap: ``resamples`` resamples of size n with replacement, the median
of each, and their 2.5 and 97.5 percentiles. The generator is passed in (no global RNG),
so a summary is reproducible.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Distribution:
    n: int
    median: float | None
    q1: float | None
    q3: float | None
    ci_low: float | None
    ci_high: float | None

    def to_dict(self) -> dict[str, float | int | None]:
        return {"n": self.n, "median": self.median, "q1": self.q1, "q3": self.q3,
                "ci95": [self.ci_low, self.ci_high]}


def finite(values: Sequence[float | int | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def bootstrap_median_ci(values: Sequence[float], rng: np.random.Generator, resamples: int = 10000,
                        level: float = 0.95) -> tuple[float, float]:
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        raise ValueError("bootstrap of an empty sample")
    if x.size == 1:
        return float(x[0]), float(x[0])
    idx = rng.integers(0, x.size, size=(resamples, x.size))
    medians = np.median(x[idx], axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(medians, [tail, 100.0 - tail])
    return float(lo), float(hi)


def describe(values: Sequence[float | int | None], rng: np.random.Generator,
             resamples: int = 10000) -> Distribution:
    """Median, IQR and bootstrap 95% CI of the median of the finite values."""
    x = finite(values)
    if not x:
        return Distribution(0, None, None, None, None, None)
    q1, med, q3 = (float(v) for v in np.percentile(x, [25, 50, 75]))
    if len(x) == 1:  # one value gives no interval (a review: [0.593, 0.593] read as certainty)
        return Distribution(1, med, q1, q3, None, None)
    lo, hi = bootstrap_median_ci(x, rng, resamples)
    return Distribution(len(x), med, q1, q3, lo, hi)


def rng_for(seed: int, *labels: str) -> np.random.Generator:
    """A generator for one (cell, metric): independent of which other cells exist."""
    words = [zlib.crc32(label.encode()) for label in labels]
    return np.random.default_rng(np.random.SeedSequence([seed, *words]))
