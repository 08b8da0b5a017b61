"""The flocking law of the thesis (chapter 4), pure: numpy arrays and dataclasses only.

No Zenoh, msgpack, clock, logging or global state here (docs/architecture.md "Import rules").
Conventions: world frame ENU, headings counter-clockwise from +x, radians, metres.

Bearing sign: the thesis's eq. 4.13 writes ``phi = eta_p - atan2(dy, dx)``; the
authors' code computes ``phi = wrap(atan2(dy, dx) - eta_p)`` (counter-clockwise
positive). Only the code's sign makes ``v`` turn the UAV towards attraction, so we
use the code's convention throughout (docs/reference.md 1.6).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from emulator.angles import wrap
from emulator.config import FlockingConfig

#: The law's defaults (thesis Table 2) have one source: the [flocking] schema.
_CFG = FlockingConfig()


@dataclass(frozen=True)
class FlockingParams:
    """Parameters of the law (defaults: thesis Table 2, from :class:`FlockingConfig`)."""

    d_des_m: float = _CFG.d_des_m
    eps: float = _CFG.eps
    alpha: float = _CFG.alpha
    lambda_: float = _CFG.lambda_
    k1: float = _CFG.k1
    k2: float = _CFG.k2
    bias_speed: float = _CFG.bias_speed
    gamma: float = _CFG.gamma
    height_m: float = _CFG.height_m
    smoothing: str = _CFG.smoothing  # "thesis" (eq. 4.10) or "code" (authors' interp)

    @classmethod
    def from_config(cls, cfg: FlockingConfig) -> FlockingParams:
        """The law's parameters from a validated ``[flocking]`` section."""
        return cls(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cls)})

    @property
    def d_p_m(self) -> float:
        """Maximum interaction range D_p = lambda * d_des (m)."""
        return self.lambda_ * self.d_des_m


@dataclass(frozen=True)
class FlockingOutput:
    """Result of one control step. ``used`` marks neighbours within D_p."""

    f_x: float
    f_y: float
    u: float
    v: float
    eta_s: float
    x_d: float
    y_d: float
    z_d: float
    eta_d: float
    used: NDArray[np.bool_]
    force: NDArray[np.float64]


def lj_magnitude(d: ArrayLike, d_des: float, eps: float, alpha: float) -> NDArray[np.float64]:
    """Generalized Lennard-Jones force magnitude p(d) (eq. 2.3), sigma from eq. 2.4.

    ``p > 0`` attracts (d > d_des), ``p < 0`` repels; ``p(d_des) = 0``. Shape of ``d``.
    """
    d = np.asarray(d, dtype=float)
    sigma = d_des / 2.0 ** (1.0 / alpha)
    ratio = sigma / d
    return -(4.0 * alpha * eps / d) * (2.0 * ratio ** (2.0 * alpha) - ratio**alpha)


def range_bearing_exchange(own_xy: ArrayLike, own_yaw: float,
                           neighbours_xy: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Range (eq. 4.12) and bearing (eq. 4.13, code's sign) from world-frame positions.

    own_xy: (2,), neighbours_xy: (m, 2) in metres; returns (d (m,), phi (m,)) with phi in
    the focal body frame, counter-clockwise positive, wrapped to [-pi, pi).
    """
    nb = np.asarray(neighbours_xy, dtype=float).reshape(-1, 2)
    delta = nb - np.asarray(own_xy, dtype=float)[:2]
    d = np.hypot(delta[:, 0], delta[:, 1])
    phi = np.asarray(wrap(np.arctan2(delta[:, 1], delta[:, 0]) - own_yaw), dtype=float)
    return d, phi.reshape(-1)


def range_bearing_body(neighbours_body_xy: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Range and bearing of body-frame positions (UVDAR, section 4.4.2): no subtraction of
    the focal position. Input (m, 2) with x forward, y left; returns (d (m,), phi (m,))."""
    nb = np.asarray(neighbours_body_xy, dtype=float).reshape(-1, 2)
    return np.hypot(nb[:, 0], nb[:, 1]), np.arctan2(nb[:, 1], nb[:, 0])


def proximal_vector(d: ArrayLike, phi: ArrayLike, params: FlockingParams
                    ) -> tuple[float, float, NDArray[np.bool_], NDArray[np.float64]]:
    """Proximal control vector (eq. 4.1/4.2): summed (not averaged, not clamped) over
    neighbours with ``d <= D_p``. Returns (f_x, f_y, used mask, per-neighbour force)."""
    d = np.asarray(d, dtype=float).reshape(-1)
    phi = np.asarray(phi, dtype=float).reshape(-1)
    used = (d <= params.d_p_m) & (d > 0.0)
    force = np.zeros_like(d)
    if used.any():
        force[used] = lj_magnitude(d[used], params.d_des_m, params.eps, params.alpha)
    return (float(np.sum(force * np.cos(phi))), float(np.sum(force * np.sin(phi))), used, force)


def mdmc(f_x: float, f_y: float, params: FlockingParams) -> tuple[float, float]:
    """Magnitude-dependent motion control (eq. 4.3): u = K1 f_x + B_s, v = K2 f_y."""
    return params.k1 * f_x + params.bias_speed, params.k2 * f_y


def smooth_heading(eta_p: float, eta_s_prev: float, gamma: float, form: str = "thesis") -> float:
    """SLERP heading smoothing for yaw-only rotations (eq. 4.9/4.10), wrapped to [-pi, pi).

    thesis: ``eta_s = eta_p + gamma * wrap(eta_s_prev - eta_p)`` (weight gamma on the
    previous smoothed heading); code: ``eta_s = eta_s_prev + gamma * wrap(eta_p - eta_s_prev)``.
    """
    if form == "thesis":
        return float(wrap(eta_p + gamma * float(wrap(eta_s_prev - eta_p))))
    if form == "code":
        return float(wrap(eta_s_prev + gamma * float(wrap(eta_p - eta_s_prev))))
    raise ValueError(f"smoothing form {form!r}: expected 'thesis' or 'code'")


def yaw_quaternion(eta: float) -> NDArray[np.float64]:
    """Unit quaternion (w, x, y, z) of a rotation by ``eta`` about +z."""
    return np.array([math.cos(eta / 2), 0.0, 0.0, math.sin(eta / 2)])


def slerp(q0: NDArray[np.float64], q1: NDArray[np.float64], s: float) -> NDArray[np.float64]:
    """Spherical linear interpolation from q0 (s=0) to q1 (s=1), shortest arc (eq. 4.9)."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 1.0 - 1e-12:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(1.0, dot))
    return (math.sin((1 - s) * theta) * q0 + math.sin(s * theta) * q1) / math.sin(theta)


def quaternion_yaw(q: NDArray[np.float64]) -> float:
    return float(wrap(2.0 * math.atan2(q[3], q[0])))


def reference(x: float, y: float, eta_p: float, eta_s: float, u: float, v: float,
              height_m: float) -> tuple[float, float, float, float]:
    """Position/heading reference (eq. 4.11), as the authors' code: x_d/y_d along the
    odometry heading eta_p, eta_d = wrap(eta_s + v). Returns (x_d, y_d, z_d, eta_d)."""
    return (x + u * math.cos(eta_p), y + u * math.sin(eta_p), height_m, float(wrap(eta_s + v)))


def flocking_step(params: FlockingParams, x: float, y: float, eta_p: float, eta_s_prev: float,
                  d: ArrayLike, phi: ArrayLike) -> FlockingOutput:
    """One control step of the law for a focal UAV at (x, y, eta_p), given neighbours'
    range ``d`` (m) and bearing ``phi`` (rad, body frame). Sections 4.1-4.3."""
    f_x, f_y, used, force = proximal_vector(d, phi, params)
    u, v = mdmc(f_x, f_y, params)
    eta_s = smooth_heading(eta_p, eta_s_prev, params.gamma, params.smoothing)
    x_d, y_d, z_d, eta_d = reference(x, y, eta_p, eta_s, u, v, params.height_m)
    return FlockingOutput(f_x, f_y, u, v, eta_s, x_d, y_d, z_d, eta_d, used, force)


def virtual_heading_step(params: FlockingParams, x: float, y: float, eta_p: float,
                         h_v_prev: float, eta_s_prev: float, eta_hold: float, d: ArrayLike,
                         phi: ArrayLike) -> tuple[FlockingOutput, float]:
    """The "virtual heading" variant of the original UVDAR runs (docs/reference.md 1.7):
    the heading reference is held at ``eta_hold`` and the UAV moves along a virtual
    heading ``h_v`` instead of turning its body. The virtual heading is the law's heading
    as if it were a body that reaches its reference at once: it is smoothed as the
    physical one is (``eta_s <- smooth(h_v, eta_s, gamma)``, the scenario's form) and
    turned by ``v`` (``h_v <- eta_s + v``), so turns add up as the body's do in the
    plain law. Bearings are measured in the body frame, so they are rotated into the
    virtual frame first. Returns (output, new h_v); ``output.eta_s`` is the new smoothed
    virtual heading."""
    phi_v = np.asarray(wrap(np.asarray(phi, dtype=float) + (eta_p - h_v_prev)), dtype=float)
    f_x, f_y, used, force = proximal_vector(d, phi_v, params)
    u, v = mdmc(f_x, f_y, params)
    eta_s = smooth_heading(h_v_prev, eta_s_prev, params.gamma, params.smoothing)
    h_v = float(wrap(eta_s + v))
    x_d, y_d = x + u * math.cos(h_v), y + u * math.sin(h_v)
    out = FlockingOutput(f_x, f_y, u, v, eta_s, x_d, y_d, params.height_m, float(wrap(eta_hold)),
                         used, force)
    return out, h_v
