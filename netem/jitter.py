"""Delay (jitter) distributions of the network emulator: netem's tables, done analytically,
one registered object per ``network.jitter_dist`` name."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from statistics import NormalDist
from typing import Protocol

import numpy as np

from emulator.registry import Registry

#: Largest |offset| of netem's distribution tables, in units of the jitter: the tables
#: hold s16 values scaled by NETEM_DIST_SCALE = 8192 (so pareto is clipped at ~4 sigma).
TABLE_MAX = 32767 / 8192

# --- delay distributions --------------------------------------------------------------

_NORMAL = NormalDist()
_U_MIN = 2.0**-53


def _normal(u: float) -> float:
    # netem's normal table holds s16 values too: clipped at +-TABLE_MAX (4.0) sigma
    q = _NORMAL.inv_cdf(min(max(u, _U_MIN), 1.0 - _U_MIN))
    return max(-TABLE_MAX, min(q, TABLE_MAX))


def _clipped_normal_std(c: float) -> float:
    """std of a standard normal clipped at +-c: E = 1 - 2 (c phi(c) + Q(c)) + 2 c^2 Q(c)."""
    tail = 1.0 - _NORMAL.cdf(c)
    return math.sqrt(1.0 - 2.0 * (c * _NORMAL.pdf(c) + tail) + 2.0 * c * c * tail)


def _pareto(u: float) -> float:
    # iproute2 netem/pareto.c: Pareto with shape a = 3 and x_m = 1 (mean 1.5), minus its
    # mean, times 4/3, clipped at the table's maximum.
    return min(((1.0 - u) ** (-1.0 / 3.0) - 1.5) * (4.0 / 3.0), TABLE_MAX)


def _paretonormal(u: float) -> float:
    # iproute2 netem/paretonormal.c: 0.25 * normal + 0.75 * pareto quantiles at the
    # *same* uniform (a comonotonic sum of the two inverse CDFs, not a probability mix).
    return max(-TABLE_MAX, min(0.25 * _normal(u) + 0.75 * _pareto(u), TABLE_MAX))


class DelayDistribution(Protocol):
    """One jitter distribution: delay = delay_s + jitter_s * offset(u), u from the link's
    correlated uniform on [0, 1) (netem's table lookup, done analytically)."""

    def offset(self, u: float) -> float:
        """The standardised offset Q(u)."""
        ...

    def moments(self) -> tuple[float, float]:
        """(mean, std) of Q(U), U uniform, in units of ``jitter_s``."""
        ...


@dataclass(frozen=True)
class UniformDelay:
    """netem's default: uniform on [delay - jitter, delay + jitter)."""

    def offset(self, u: float) -> float:
        return 2.0 * u - 1.0

    def moments(self) -> tuple[float, float]:
        return 0.0, 1.0 / math.sqrt(3.0)


@dataclass(frozen=True)
class NormalDelay:
    """netem ``distribution normal``."""

    def offset(self, u: float) -> float:
        return _normal(u)

    def moments(self) -> tuple[float, float]:
        return 0.0, _clipped_normal_std(TABLE_MAX)  # 0.99994: the clip at 4 sigma


@dataclass(frozen=True)
class ParetoDelay:
    """netem ``distribution pareto``. Moments in closed form: X = Pareto(3, 1) capped at
    c = 1.5 + 0.75 * TABLE_MAX has E[min(X, c)] = 1.5 - 0.5 c^-2, so mean = 4/3
    (E[min(X, c)] - 1.5) and var = (4/3)^2 (3 - 2/c - E[min(X, c)]^2): (-0.0329, 0.8209)."""

    def offset(self, u: float) -> float:
        return _pareto(u)

    def moments(self) -> tuple[float, float]:
        c = 1.5 + 0.75 * TABLE_MAX
        m = 1.5 - 0.5 / c**2
        return (m - 1.5) * 4.0 / 3.0, math.sqrt(3.0 - 2.0 / c - m * m) * 4.0 / 3.0


@dataclass(frozen=True)
class ParetoNormalDelay:
    """netem ``distribution paretonormal``. Moments by quadrature over the normal
    variable: (-0.0247, 0.8349)."""

    def offset(self, u: float) -> float:
        return _paretonormal(u)

    def moments(self) -> tuple[float, float]:
        z = np.linspace(-9.0, 9.0, 180_001)
        tail = np.array([0.5 * math.erfc(v / math.sqrt(2.0)) for v in z])  # 1 - Phi(z)
        with np.errstate(divide="ignore"):
            par = np.minimum((np.power(tail, -1.0 / 3.0) - 1.5) * (4.0 / 3.0), TABLE_MAX)
        y = np.clip(0.25 * z + 0.75 * par, -TABLE_MAX, TABLE_MAX)
        w = np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) * (z[1] - z[0])
        mean = float(np.sum(w * y))
        return mean, math.sqrt(float(np.sum(w * y * y)) - mean * mean)


#: The delay distributions by ``network.jitter_dist`` name (the config's accepted values).
DELAY_DISTRIBUTIONS: Registry[DelayDistribution] = Registry("network.jitter_dist")
DELAY_DISTRIBUTIONS.register("uniform", UniformDelay())
DELAY_DISTRIBUTIONS.register("normal", NormalDelay())
DELAY_DISTRIBUTIONS.register("pareto", ParetoDelay())
DELAY_DISTRIBUTIONS.register("paretonormal", ParetoNormalDelay())


@cache
def jitter_moments(dist: str) -> tuple[float, float]:
    """(mean, std) of the offset ``Q(U)``, U uniform, in units of ``jitter_s``, of the
    registered distribution ``dist``.

    delay has mean ``delay_s + jitter_s * mean`` and std ``jitter_s * std`` (with
    ``jitter_corr = 0`` and before the clamp at 0). uniform: (0, 1/sqrt(3));
    normal: (0, 1); pareto (-0.0329, 0.8209); paretonormal (-0.0247, 0.8349).
    """
    return DELAY_DISTRIBUTIONS.get(dist).moments()
