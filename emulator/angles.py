"""Angle helpers shared by the flocking law, the vehicle model and the world (one home)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

TWO_PI = 2.0 * math.pi


def wrap(angle: ArrayLike) -> NDArray[np.float64] | float:
    """Wrap to [-pi, pi) (rad): a float for a scalar, an array otherwise."""
    a = np.asarray(angle, dtype=float)
    out = (a + math.pi) % TWO_PI - math.pi
    return float(out) if out.ndim == 0 else out


def wrap_float(angle: float) -> float:
    """:func:`wrap` of a Python float, without numpy's per-call cost; the same bits
    (numpy's float remainder and Python's ``%`` are both fmod corrected toward the
    divisor's sign)."""
    return (angle + math.pi) % TWO_PI - math.pi
