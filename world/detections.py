"""One frame of UVDAR detections as arrays, and their per-observer dict form."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray


class UvdarDetections(NamedTuple):
    """One frame of raw detections (before the optional filter), k rows.

    observer: observer ids (k,); id: reported (classified) ids (k,), which alias;
    source: the true id of the UAV that produced the detection (k,), for diagnostics
    only, never for the agent; xyz: position in the observer's body frame (k, 3), m;
    cov: covariance (k, 3, 3), m^2, computed from xyz, n_points and age
    (emulator.uvdar_cov); n_points: visible image points used (k,); ranged: False for a
    single-point, bearing-only detection (k,); age: s since the detection was measured
    (k,), 0 unless the tracker emulation coasts it."""

    observer: NDArray[np.int64]
    id: NDArray[np.int64]
    source: NDArray[np.int64]
    xyz: NDArray[np.float64]
    cov: NDArray[np.float64]
    n_points: NDArray[np.int64]
    ranged: NDArray[np.bool_]
    age: NDArray[np.float64]


def empty_detections() -> UvdarDetections:
    z = np.zeros(0, dtype=np.int64)
    return UvdarDetections(z, z, z, np.zeros((0, 3)), np.zeros((0, 3, 3)), z,
                           np.zeros(0, dtype=bool), np.zeros(0))


def detections_by_observer(det: UvdarDetections, ids: Sequence[int]
                           ) -> dict[int, list[dict[str, Any]]]:
    """``{observer_id: [{"id", "x", "y", "z", "cov", "n", "age"}]}`` from detections whose
    rows are grouped by observer; every id of ``ids`` gets an entry, possibly empty. ``cov``
    is a tuple of 9 floats (row-major 3x3), ``n`` the image points, ``age`` (s)."""
    out: dict[int, list[dict[str, Any]]] = {int(i): [] for i in ids}
    if len(det.id) == 0:
        return out
    # few container allocations per detection (one dict, one tuple): with tens of
    # thousands of detections the garbage collector's passes dominate otherwise
    flat = iter(det.cov.reshape(-1).tolist())
    xs, ys, zs = det.xyz.T.tolist()
    rows = [{"id": i, "x": x, "y": y, "z": z, "cov": c, "n": n, "age": a}
            for i, x, y, z, c, n, a in
            zip(det.id.tolist(), xs, ys, zs, zip(*([flat] * 9), strict=True),
                det.n_points.tolist(), det.age.tolist(), strict=True)]
    cut = (np.flatnonzero(det.observer[1:] != det.observer[:-1]) + 1).tolist()
    starts, ends = [0, *cut], [*cut, len(rows)]
    for o, a, b in zip(det.observer[starts].tolist(), starts, ends, strict=True):
        out[o] = rows[a:b]
    return out
