"""Delay distributions of the network emulator (netem's jitter tables, done analytically)."""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache
from statistics import NormalDist

import numpy as np

from emulator.errors import ConfigError

#: Largest |offset| of netem's distribution tables, in units of the jitter: the tables
#: hold s16 values scaled by NETEM_DIST_SCALE = 8192 (so pareto is clipped at ~4 sigma).
TABLE_MAX = 32767 / 8192

# --- delay distributions --------------------------------------------------------------

_NORMAL = NormalDist()
_U_MIN = 2.0**-53


def _normal(u: float) -> float:
    return _NORMAL.inv_cdf(min(max(u, _U_MIN), 1.0 - _U_MIN))


def _pareto(u: float) -> float:
    # iproute2 netem/pareto.c: Pareto with shape a = 3 and x_m = 1 (mean 1.5), minus its
    # mean, times 4/3, clipped at the table's maximum.
    return min(((1.0 - u) ** (-1.0 / 3.0) - 1.5) * (4.0 / 3.0), TABLE_MAX)


def _paretonormal(u: float) -> float:
    # iproute2 netem/paretonormal.c: 0.25 * normal + 0.75 * pareto quantiles at the
    # *same* uniform (a comonotonic sum of the two inverse CDFs, not a probability mix).
    return max(-TABLE_MAX, min(0.25 * _normal(u) + 0.75 * _pareto(u), TABLE_MAX))


#: Standardised delay offset Q(u) per distribution: delay = delay_s + jitter_s * Q(u),
#: u from the link's correlated uniform (netem's table lookup, done analytically).
JITTER_DISTRIBUTIONS: dict[str, Callable[[float], float]] = {
    "uniform": lambda u: 2.0 * u - 1.0,  # netem's default: [delay - jitter, delay + jitter)
    "normal": _normal,
    "pareto": _pareto,
    "paretonormal": _paretonormal,
}


@cache
def jitter_moments(dist: str) -> tuple[float, float]:
    """(mean, std) of the offset ``Q(U)``, U uniform, in units of ``jitter_s``.

    delay has mean ``delay_s + jitter_s * mean`` and std ``jitter_s * std`` (with
    ``jitter_corr = 0`` and before the clamp at 0). uniform: (0, 1/sqrt(3));
    normal: (0, 1); pareto (closed form, X = Pareto(3, 1) capped at
    c = 1.5 + 0.75 * TABLE_MAX): mean = 4/3 (E[min(X, c)] - 1.5) with
    E[min(X, c)] = 1.5 - 0.5 c^-2, var = (4/3)^2 (3 - 2/c - E[min(X, c)]^2), i.e.
    (-0.0329, 0.8209); paretonormal by quadrature over the normal variable, (-0.0247, 0.8349).
    """
    if dist == "uniform":
        return 0.0, 1.0 / math.sqrt(3.0)
    if dist == "normal":
        return 0.0, 1.0
    if dist == "pareto":
        c = 1.5 + 0.75 * TABLE_MAX
        m = 1.5 - 0.5 / c**2
        return (m - 1.5) * 4.0 / 3.0, math.sqrt(3.0 - 2.0 / c - m * m) * 4.0 / 3.0
    if dist == "paretonormal":
        z = np.linspace(-9.0, 9.0, 180_001)
        tail = np.array([0.5 * math.erfc(v / math.sqrt(2.0)) for v in z])  # 1 - Phi(z)
        with np.errstate(divide="ignore"):
            par = np.minimum((np.power(tail, -1.0 / 3.0) - 1.5) * (4.0 / 3.0), TABLE_MAX)
        y = np.clip(0.25 * z + 0.75 * par, -TABLE_MAX, TABLE_MAX)
        w = np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) * (z[1] - z[0])
        mean = float(np.sum(w * y))
        return mean, math.sqrt(float(np.sum(w * y * y)) - mean * mean)
    raise ConfigError(f"network.jitter_dist: {dist!r} is not accepted; expected one of "
                      + ", ".join(repr(d) for d in JITTER_DISTRIBUTIONS))

