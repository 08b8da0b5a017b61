"""One frame of UVDAR detections as arrays, and their per-observer dict form."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import msgpack
import numpy as np
from numpy.typing import NDArray

from emulator.protocol import PROTOCOL_VERSION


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



# -- the wire form, straight from the arrays ---------------------------------------------
# A detection as msgpack packs {"id", "x", "y", "z", "cov", "n", "age"} when id and n are
# positive fixints (0-127) and every other value a double: a fixed 140-byte record, so a
# frame's detections are one numpy structured array written big-endian, and a message is
# its header's bytes and a slice of it. Anything else (an id or n of 128 or more) takes
# the dict form through msgpack.
_KEY = {name: bytes([0xA0 | len(name)]) + name.encode() for name in
        ("id", "x", "y", "z", "cov", "n", "age", "detections")}
_RECORD = np.dtype([("map", "u1"), ("k_id", "S3"), ("id", "u1"),
                    ("k_x", "S2"), ("t_x", "u1"), ("x", ">f8"),
                    ("k_y", "S2"), ("t_y", "u1"), ("y", ">f8"),
                    ("k_z", "S2"), ("t_z", "u1"), ("z", ">f8"),
                    ("k_cov", "S4"), ("arr", "u1"), ("cov", [("t", "u1"), ("v", ">f8")], (9,)),
                    ("k_n", "S2"), ("n", "u1"),
                    ("k_age", "S4"), ("t_age", "u1"), ("age", ">f8")])
_SIZE = _RECORD.itemsize  # 140 bytes; a double is 0xcb and its 8 bytes big-endian
assert _SIZE == 140


def packed_messages(det: UvdarDetections, ids: Sequence[int], k: int, t: float
                    ) -> dict[int, bytes] | None:
    """The encoded ``uvdar`` message of every observer in ``ids`` (frame ``k``, sim time
    ``t``), byte for byte what ``Uvdar(k, t, id, detections).encode()`` gives for the
    dicts of :func:`detections_by_observer`; None when some id or n is outside 0-127 (the
    caller then encodes the dicts)."""
    rows = len(det.id)
    if rows and (int(det.id.min()) < 0 or int(det.id.max()) > 127
                 or int(det.n_points.min()) < 0 or int(det.n_points.max()) > 127):
        return None
    rec = np.empty(rows, dtype=_RECORD)
    rec["map"] = 0x87
    rec["k_id"], rec["id"] = _KEY["id"], det.id
    for j, axis in enumerate("xyz"):
        rec[f"k_{axis}"], rec[f"t_{axis}"], rec[axis] = _KEY[axis], 0xCB, det.xyz[:, j]
    rec["k_cov"], rec["arr"] = _KEY["cov"], 0x99
    rec["cov"]["t"] = 0xCB
    rec["cov"]["v"] = det.cov.reshape(rows, 9)
    rec["k_n"], rec["n"] = _KEY["n"], det.n_points
    rec["k_age"], rec["t_age"], rec["age"] = _KEY["age"], 0xCB, det.age
    data = rec.tobytes()
    starts: dict[int, tuple[int, int]] = {}
    if rows:
        cut = (np.flatnonzero(det.observer[1:] != det.observer[:-1]) + 1).tolist()
        for o, a, b in zip(det.observer[[0, *cut]].tolist(), [0, *cut], [*cut, rows],
                           strict=True):
            starts[o] = (a, b)
    out: dict[int, bytes] = {}
    for i in ids:
        head = msgpack.packb({"v": PROTOCOL_VERSION, "k": k, "t": t, "id": int(i),
                              "detections": []}, use_bin_type=True)
        a, b = starts.get(int(i), (0, 0))
        n = b - a
        arr = bytes([0x90 | n]) if n < 16 else b"\xdc" + n.to_bytes(2, "big")
        out[int(i)] = head[:-1] + arr + data[a * _SIZE:b * _SIZE]
    return out
