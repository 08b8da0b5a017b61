"""Vehicle tracker model below the flocking controller (docs/reference.md section 2), pure.

Per horizontal axis pair: a velocity/acceleration/jerk-limited tracker driving toward
the latest position reference (the MPC tracker penalises only position error, so
we command a speed proportional to it), linear drag against the air (wind), and a
rate-limited heading. Vectorised over all UAVs; arrays are (n, 2) or (n,).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TrackerLimits:
    """Limits and gains of the tracker; units in the names."""

    max_speed_mps: float
    max_accel_mps2: float
    max_jerk_mps3: float
    heading_rate_radps: float
    position_gain: float = 1.0
    heading_gain: float = 2.0
    drag_per_s: float = 0.1
    velocity_time_constant_s: float = 0.5
    climb_rate_mps: float = 1.0


def _clip_norm(v: Array, limit: float) -> Array:
    norm = np.hypot(v[:, 0], v[:, 1])
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-12), 1.0)
    return v * scale[:, None]


def wrap(a: Array) -> Array:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def tracker_acceleration(pos: Array, vel: Array, acc_prev: Array, ref: Array, wind: Array,
                         lim: TrackerLimits, dt: float) -> Array:
    """Commanded horizontal acceleration (n, 2) in m/s^2 for one step of ``dt`` s.

    v_des = clip(Kp (ref - pos), v_max); a = (v_des - v) / tau + drag feed-forward on
    ground speed, clipped to a_max and rate-limited by j_max * dt. The result, minus
    drag on the air-relative velocity, is what the body feels (see :func:`net_acceleration`).
    """
    v_des = _clip_norm(lim.position_gain * (ref - pos), lim.max_speed_mps)
    a_cmd = (v_des - vel) / lim.velocity_time_constant_s + lim.drag_per_s * vel
    a_cmd = _clip_norm(a_cmd, lim.max_accel_mps2)
    if lim.max_jerk_mps3 > 0:
        a_cmd = acc_prev + _clip_norm(a_cmd - acc_prev, lim.max_jerk_mps3 * dt)
    return a_cmd


def net_acceleration(a_cmd: Array, vel: Array, wind: Array, lim: TrackerLimits) -> Array:
    """Acceleration of the body: command minus linear drag on the airspeed (vel - wind)."""
    return a_cmd - lim.drag_per_s * (vel - wind)


def heading_rate(yaw: Array, yaw_ref: Array, lim: TrackerLimits) -> Array:
    """Heading rate (n,) in rad/s: proportional to the shortest-arc error, rate-limited."""
    return np.clip(lim.heading_gain * wrap(yaw_ref - yaw), -lim.heading_rate_radps,
                   lim.heading_rate_radps)


def climb(z: Array, z_ref: Array, lim: TrackerLimits, dt: float) -> Array:
    """New altitude (n,): move toward z_ref at most climb_rate_mps * dt."""
    step = lim.climb_rate_mps * dt
    return z + np.clip(z_ref - z, -step, step)
