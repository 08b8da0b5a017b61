"""Vehicle models below the flocking controller, pure, and their registry (``vehicle.model``).

A vehicle model advances the airborne state of every live UAV by one physics step
toward its reference (:class:`VehicleModel`); the world model (world/model.py) owns
the bodies, pymunk resolves contacts. The built-in ``tracker`` (docs/reference.md
section 2): per horizontal axis pair, a velocity/acceleration/jerk-limited tracker driving
toward the latest position reference (the MPC tracker penalises only position error,
so we command a speed proportional to it), linear drag against the air (wind), and a
rate-limited heading. Vectorised over all UAVs; arrays are (n, 2) or (n,). A small swarm
(up to SCALAR_MAX_N UAVs) is stepped with Python floats instead: numpy's per-call cost
on arrays of a few rows was most of a step. Both paths do the same IEEE operations in
the same order (a norm is sqrt(x*x + y*y), correctly rounded in both), so they give the
same bits, and a UAV's arithmetic does not depend on the size of its swarm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from emulator.angles import wrap, wrap_float
from emulator.registry import Registry

if TYPE_CHECKING:
    from emulator.config import VehicleConfig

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


#: swarms up to this size are stepped with Python floats (:func:`_step_scalar`)
SCALAR_MAX_N = 16


def _clip_norm(v: Array, limit: float) -> Array:
    sq = v * v
    norm = np.sqrt(sq[:, 0] + sq[:, 1])  # not np.hypot: the scalar path has no libm hypot
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-12), 1.0)
    return v * scale[:, None]


def _clip_norm2(x: float, y: float, limit: float) -> tuple[float, float]:
    """:func:`_clip_norm` of one vector, the same operations on floats."""
    norm = math.sqrt(x * x + y * y)
    if norm > limit:
        scale = limit / (norm if norm > 1e-12 else 1e-12)
        return x * scale, y * scale
    return x * 1.0, y * 1.0


def _clip(x: float, lo: float, hi: float) -> float:
    """``np.minimum(np.maximum(x, lo), hi)`` on floats (NaN kept, as numpy's)."""
    x = lo if x < lo else x
    return hi if x > hi else x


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
    # np.minimum(np.maximum(.)) is np.clip's own definition (NaN kept), without its wrapper
    return np.minimum(np.maximum(lim.heading_gain * wrap(yaw_ref - yaw),
                                 -lim.heading_rate_radps), lim.heading_rate_radps)


def climb(z: Array, z_ref: Array, lim: TrackerLimits, dt: float) -> Array:
    """New altitude (n,): move toward z_ref at most climb_rate_mps * dt."""
    step = lim.climb_rate_mps * dt
    return z + np.minimum(np.maximum(z_ref - z, -step), step)


class VehicleStep(NamedTuple):
    """New state of the stepped UAVs (rows as given): horizontal velocity (k, 2) m/s set
    on the bodies, the model's acceleration memory (k, 2) m/s^2 (passed back as
    ``acc_prev`` next step), heading (k,) rad in [-pi, pi), altitude (k,) m."""

    vel: Array
    acc: Array
    yaw: Array
    z: Array


class VehicleModel(Protocol):
    """One vehicle model: built once from ``[vehicle]``, stepped every physics step."""

    @classmethod
    def from_config(cls, cfg: VehicleConfig) -> VehicleModel: ...

    def step(self, pos: Array, vel: Array, acc_prev: Array, yaw: Array, z: Array,
             ref_xy: Array, ref_yaw: Array, ref_z: Array, wind: Array, dt: float
             ) -> VehicleStep:
        """Advance the live UAVs (rows) by ``dt`` s; ``wind`` (2,) m/s."""
        ...


@dataclass(frozen=True)
class TrackerModel:
    """The MRS-like tracker: the functions above, with the ground rule that a UAV below
    0.2 m holds still (no horizontal command, no turning) while it climbs."""

    limits: TrackerLimits

    @classmethod
    def from_config(cls, cfg: VehicleConfig) -> TrackerModel:
        lim = cfg.limits()
        return cls(TrackerLimits(
            max_speed_mps=lim["max_speed_mps"], max_accel_mps2=lim["max_accel_mps2"],
            max_jerk_mps3=lim["max_jerk_mps3"], heading_rate_radps=lim["heading_rate_radps"],
            position_gain=cfg.position_gain, heading_gain=cfg.heading_gain,
            drag_per_s=cfg.drag_per_s))

    def step(self, pos: Array, vel: Array, acc_prev: Array, yaw: Array, z: Array,
             ref_xy: Array, ref_yaw: Array, ref_z: Array, wind: Array, dt: float
             ) -> VehicleStep:
        if len(z) <= SCALAR_MAX_N:
            return _step_scalar(self.limits, pos, vel, acc_prev, yaw, z, ref_xy, ref_yaw,
                                ref_z, wind, dt)
        lim = self.limits
        grounded = z <= 0.2  # on the ground the tracker holds still
        held = bool(grounded.any())  # (the masked writes below only then: most steps none)
        a_cmd = tracker_acceleration(pos, vel, acc_prev, ref_xy, wind, lim, dt)
        if held:
            a_cmd[grounded] = 0.0
        acc = net_acceleration(a_cmd, vel, wind, lim)
        if held:
            acc[grounded] = -vel[grounded] / dt
        new_vel = vel + acc * dt
        rate = heading_rate(yaw, ref_yaw, lim)
        if held:
            rate[grounded] = 0.0
        return VehicleStep(new_vel, a_cmd, np.asarray(wrap(yaw + rate * dt)),
                           climb(z, ref_z, lim, dt))


def _step_scalar(lim: TrackerLimits, pos: Array, vel: Array, acc_prev: Array, yaw: Array,
                 z: Array, ref_xy: Array, ref_yaw: Array, ref_z: Array, wind: Array,
                 dt: float) -> VehicleStep:
    """:meth:`TrackerModel.step` row by row on Python floats: each line is the numpy
    path's operation on one UAV, in the same order (tests/test_world.py compares them
    bit for bit)."""
    kp, vmax, amax = lim.position_gain, lim.max_speed_mps, lim.max_accel_mps2
    tau, drag = lim.velocity_time_constant_s, lim.drag_per_s
    jerk = lim.max_jerk_mps3 * dt if lim.max_jerk_mps3 > 0 else None
    hg, hr = lim.heading_gain, lim.heading_rate_radps
    climb_step = lim.climb_rate_mps * dt
    vel_out: list[tuple[float, float]] = []
    acc_out: list[tuple[float, float]] = []
    yaw_out: list[float] = []
    z_out: list[float] = []
    for (px, py), (vx, vy), (apx, apy), psi, h, (rx, ry), psi_ref, h_ref, (wx, wy) in zip(
            pos.tolist(), vel.tolist(), acc_prev.tolist(), yaw.tolist(), z.tolist(),
            ref_xy.tolist(), ref_yaw.tolist(), ref_z.tolist(), wind.tolist(), strict=True):
        if h <= 0.2:  # on the ground the tracker holds still
            ax = ay = 0.0
            nx, ny = -vx / dt, -vy / dt
            rate = 0.0
        else:
            dx, dy = _clip_norm2(kp * (rx - px), kp * (ry - py), vmax)
            ax, ay = _clip_norm2((dx - vx) / tau + drag * vx, (dy - vy) / tau + drag * vy, amax)
            if jerk is not None:
                jx, jy = _clip_norm2(ax - apx, ay - apy, jerk)
                ax, ay = apx + jx, apy + jy
            nx, ny = ax - drag * (vx - wx), ay - drag * (vy - wy)
            rate = _clip(hg * wrap_float(psi_ref - psi), -hr, hr)
        vel_out.append((vx + nx * dt, vy + ny * dt))
        acc_out.append((ax, ay))
        yaw_out.append(wrap_float(psi + rate * dt))
        z_out.append(h + _clip(h_ref - h, -climb_step, climb_step))
    return VehicleStep(np.array(vel_out, dtype=float).reshape(-1, 2),
                       np.array(acc_out, dtype=float).reshape(-1, 2),
                       np.array(yaw_out, dtype=float), np.array(z_out, dtype=float))


#: The vehicle models by ``vehicle.model`` name (the config's accepted values).
VEHICLE_MODELS: Registry[type[VehicleModel]] = Registry("vehicle.model")
VEHICLE_MODELS.register("tracker", TrackerModel)
