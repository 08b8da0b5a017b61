"""The covariance a UVDAR detection reports, as a function of what the detection carries.

A detection on the wire (``uvdar`` message, docs/protocol.md) carries its body-frame
position ``x, y, z`` (m, on a 1 mm grid), the number ``n`` of image points its estimate used,
its ``age`` (s since its last measurement; 0 for a fresh one, > 0 for a track the tracker
emulation coasts) and ``cov``, the row-major 3x3 covariance (m^2) that :func:`covariance`
computes from those and the scenario's ``[uvdar]`` table. Because ``cov`` is a function of
the other fields, the log keeps the fields and recomputes ``cov`` bit for bit
(docs/logs.md); the world and the log reader call this one function.

The model (docs/reference.md "UVDAR"): along the line of sight the range error of the
apparent LED separation, sigma_r = d**2 * sigma_theta / baseline (n >= 2; a one-point,
bearing-only detection has sigma ``bearing_only_sigma_m``); across it the averaged pixel
noise, sigma_t = d * sigma_theta / sqrt(n); a coasting track adds (COAST_SPEED_MPS *
age)**2 on every axis. Pure: numpy in, numpy out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from emulator.config import UvdarConfig

#: published body-frame positions are whole multiples of 1 / POSITION_PER_M m (1 mm): far
#: below the sensor's noise (sigma_t is 1.6 mm at 1 m with two points), and a position is
#: then 3-6 decimal digits long on the wire and in the log
POSITION_PER_M: float = 1000.0
#: published ages are rounded to this many decimals (1 us): ages are differences of frame times
AGE_DECIMALS: int = 6
#: a coasting track's covariance grows as (COAST_SPEED_MPS * age)**2 per axis (the
#: neighbour may move at about this speed relative to its last estimate)
COAST_SPEED_MPS: float = 1.0
#: The target's marker constellation must span at least this many pixels (cfg.baseline_m
#: seen at cfg.rad_per_px), else its left and right points merge into one blob whose
#: blinking mixes two frequencies and cannot be decoded: this sets the maximum range
#: (baseline 0.35 m, 0.22 deg/px -> 20.3 m). The real pose calculator merges image points
#: closer than 3 px [code]; 4.5 px = 3 px + about one sigma of the 1-px point noise of a
#: separation.
MIN_BASELINE_PX: float = 4.5


@dataclass(frozen=True)
class CovModel:
    """The parameters of :func:`covariance`, derived from ``[uvdar]``."""

    sigma_theta_rad: float  # one point's angular noise: pixel_noise_px * rad_per_px
    baseline_m: float
    bearing_only_sigma_m: float
    coast_speed_mps: float = COAST_SPEED_MPS

    @classmethod
    def from_config(cls, cfg: UvdarConfig) -> CovModel:
        return cls(sigma_theta_rad=cfg.pixel_noise_px * cfg.rad_per_px,
                   baseline_m=cfg.baseline_m,
                   bearing_only_sigma_m=max(max_range_m(cfg) - cfg.min_range_m, 1.0))

    def covariance(self, xyz: NDArray[np.float64], n: NDArray[np.int64],
                   age_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """(k, 3, 3) covariances (m^2) of detections at body-frame ``xyz`` (k, 3) m, from
        ``n`` (k,) image points, ``age_s`` (k,) s since measured. Elementwise IEEE
        operations in a fixed order, so the same inputs give the same bits anywhere."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        n = np.asarray(n, dtype=np.int64).reshape(-1)
        age = np.asarray(age_s, dtype=np.float64).reshape(-1)
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        d = np.sqrt(x * x + y * y + z * z)
        if len(d) and d.min() > 0:  # the usual case: every detection away from the origin
            e = xyz / d[:, None]
        else:
            safe = np.where(d > 0, d, 1.0)
            e = np.where((d > 0)[:, None], xyz / safe[:, None], np.array([1.0, 0.0, 0.0]))
        sig = self.sigma_theta_rad
        ranged = n >= 2
        var_r = np.where(ranged, (d * d * sig / self.baseline_m) ** 2,
                         self.bearing_only_sigma_m ** 2)
        var_t = (d * (sig / np.sqrt(np.maximum(n, 1)))) ** 2
        grow = (self.coast_speed_mps * age) ** 2
        a = var_r - var_t
        # cov[:, i, j] = (a e_i) e_j, written per element (numpy's broadcast over two
        # trailing axes of 3 costs more than the 9 products)
        k = len(d)
        cov = np.empty((k, 9))
        ex, ey, ez = e[:, 0], e[:, 1], e[:, 2]
        for i, ae in enumerate((a * ex, a * ey, a * ez)):
            cov[:, 3 * i], cov[:, 3 * i + 1], cov[:, 3 * i + 2] = ae * ex, ae * ey, ae * ez
        diag = var_t + grow
        cov[:, 0] += diag
        cov[:, 4] += diag
        cov[:, 8] += diag
        return cov.reshape(k, 3, 3)


def max_range_m(cfg: UvdarConfig) -> float:
    """Farthest range (m) at which two LEDs are resolved MIN_BASELINE_PX apart."""
    return cfg.baseline_m / (MIN_BASELINE_PX * cfg.rad_per_px)


def quantize_position(xyz: NDArray[np.float64]) -> NDArray[np.float64]:
    """``xyz`` on the 1 mm grid: round(v * 1000) / 1000, the double nearest to a whole
    number of mm (so its shortest decimal form is at most 3 decimals)."""
    return np.round(np.asarray(xyz, dtype=np.float64) * POSITION_PER_M) / POSITION_PER_M


def quantize_age(age_s: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.round(np.asarray(age_s, dtype=np.float64), AGE_DECIMALS)
