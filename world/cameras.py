"""Fisheye cameras of the UVDAR model: the camera table and the field-of-view test
(body frame: x forward, y left, z up; angles in rad)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from emulator.scene import CameraSet


def camera_table(cameras: Any) -> NDArray[np.float64]:
    """Cameras as an array (C, 3): yaw, horizontal FOV, vertical FOV (rad).

    ``cameras`` is the parsed ``uvdar.cameras`` (:class:`emulator.scene.CameraSet`), or
    what it parses from: a preset name of ``CAMERA_PRESETS`` or a list of
    ``[yaw_deg, hfov_deg, vfov_deg]``."""
    cams = CameraSet.parse(cameras).cameras
    return np.radians(np.array([[c.yaw_deg, c.hfov_deg, c.vfov_deg] for c in cams],
                               dtype=float).reshape(-1, 3))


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
    # cameras of one vertical field share its test: (az_1 & v) | (az_2 & v) = (az_1 | az_2) & v
    by_vfov: dict[float, list[tuple[float, float]]] = {}
    for yaw_c, hfov, vfov in cameras.tolist():
        by_vfov.setdefault(vfov, []).append((yaw_c, hfov))
    for vfov, group in by_vfov.items():
        in_az = np.zeros(np.shape(h), dtype=bool)
        for yaw_c, hfov in group:
            if hfov < 2.0 * math.pi:
                in_az |= (x * math.cos(yaw_c) + y * math.sin(yaw_c)) >= math.cos(hfov / 2) * h
            else:  # all around (no rounding at the seam)
                in_az[...] = True
        if vfov < math.pi:
            in_az &= np.abs(z) <= math.tan(vfov / 2) * h
        ok |= in_az
    return ok
