"""Fisheye cameras of the UVDAR model: the camera table and the field-of-view test
(body frame: x forward, y left, z up; angles in rad)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from emulator.config import CAMERA_PRESETS
from emulator.errors import ConfigError


def camera_table(cameras: Any) -> NDArray[np.float64]:
    """Cameras as an array (C, 3): yaw, horizontal FOV, vertical FOV (rad).

    ``cameras`` is a preset name of ``CAMERA_PRESETS`` or a list of
    ``[yaw_deg, hfov_deg, vfov_deg]``."""
    if isinstance(cameras, str):
        if cameras not in CAMERA_PRESETS:
            raise ConfigError(f"uvdar.cameras: {cameras!r} is not accepted; expected one of "
                              + ", ".join(repr(c) for c in CAMERA_PRESETS)
                              + " or a list of [yaw_deg, hfov_deg, vfov_deg]")
        cameras = CAMERA_PRESETS[cameras]
    try:
        table = np.asarray(cameras, dtype=float).reshape(-1, 3)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"uvdar.cameras: expected [yaw_deg, hfov_deg, vfov_deg] triples, "
                          f"got {cameras!r}") from e
    if len(table) == 0 or not np.all(np.isfinite(table)) or np.any(table[:, 1] <= 0) \
            or np.any(table[:, 1] > 360) or np.any(table[:, 2] <= 0) or np.any(table[:, 2] > 180):
        raise ConfigError(f"uvdar.cameras: expected a non-empty list of [yaw_deg, hfov_deg in "
                          f"(0, 360], vfov_deg in (0, 180]], got {cameras!r}")
    return np.radians(table)


def in_fov(az: NDArray[np.float64], el: NDArray[np.float64],
           cameras: NDArray[np.float64]) -> NDArray[np.bool_]:
    """True where body-frame direction (azimuth ``az``, elevation ``el``, rad, any shape)
    lies in the field of some camera of ``cameras`` (C, 3). Each camera's field is an
    azimuth/elevation box around its optical axis (horizontal, at yaw): ``|az - yaw| <=
    hfov / 2`` and ``|el| <= vfov / 2``."""
    az = np.asarray(az, dtype=float)
    el = np.asarray(el, dtype=float)
    ce = np.cos(el)
    return in_fov_xyz(ce * np.cos(az), ce * np.sin(az), np.sin(el), cameras)


def in_fov_xyz(x: NDArray[np.float64], y: NDArray[np.float64], z: NDArray[np.float64],
               cameras: NDArray[np.float64]) -> NDArray[np.bool_]:
    """:func:`in_fov` for body-frame direction vectors (x, y, z), any shape, not
    necessarily unit: the same test without trigonometry (``cos(az - yaw) >= cos(hfov/2)``
    and ``|z| <= tan(vfov / 2) * hypot(x, y)``)."""
    h = np.hypot(x, y)
    ok = np.zeros(np.shape(h), dtype=bool)
    for yaw_c, hfov, vfov in cameras.tolist():
        if hfov < 2.0 * math.pi:
            in_az = (x * math.cos(yaw_c) + y * math.sin(yaw_c)) >= math.cos(hfov / 2) * h
        else:  # all around (no rounding at the seam)
            in_az = np.ones(np.shape(h), dtype=bool)
        if vfov < math.pi:
            in_az &= np.abs(z) <= math.tan(vfov / 2) * h
        ok |= in_az
    return ok

