"""The encoded ``uvdar`` messages of a frame, straight from the detection arrays (the
world server's I/O; the model in world/uvdar.py and world/detections.py stays free of
wire formats)."""

from __future__ import annotations

from collections.abc import Sequence

import msgpack
import numpy as np

from emulator.protocol import PROTOCOL_VERSION
from world.detections import UvdarDetections

# -- the wire form, straight from the arrays ---------------------------------------------
# A detection as msgpack packs {"id", "x", "y", "z", "cov", "n", "age"} when id and n are
# positive fixints (0-127) and every other value a double: a fixed 140-byte record, so a
# frame's detections are one numpy structured array written big-endian, and a message is
# its header's bytes and a slice of it. Anything else (an id or n of 128 or more) takes
# the dict form through msgpack.
_KEY = {name: bytes([0xA0 | len(name)]) + name.encode() for name in
        ("id", "x", "y", "z", "cov", "n", "age")}
_RECORD = np.dtype([("map", "u1"), ("k_id", "S3"), ("id", "u1"),
                    ("k_x", "S2"), ("t_x", "u1"), ("x", ">f8"),
                    ("k_y", "S2"), ("t_y", "u1"), ("y", ">f8"),
                    ("k_z", "S2"), ("t_z", "u1"), ("z", ">f8"),
                    ("k_cov", "S4"), ("arr", "u1"), ("cov", [("t", "u1"), ("v", ">f8")], (9,)),
                    ("k_n", "S2"), ("n", "u1"),
                    ("k_age", "S4"), ("t_age", "u1"), ("age", ">f8")])
_SIZE = _RECORD.itemsize  # 140 bytes; a double is 0xcb and its 8 bytes big-endian
assert _SIZE == 140
_DETECTIONS = b"\xaadetections"  # the key, a fixstr of 10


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
    # the header {"v", "k", "t", "id", "detections": [...]}: a map of 5 whose first three
    # entries are this frame's; each observer adds its id and its slice of the records
    prefix = b"\x85" + msgpack.packb({"v": PROTOCOL_VERSION, "k": k, "t": t},
                                      use_bin_type=True)[1:] + b"\xa2id"
    view = memoryview(data)
    out: dict[int, bytes] = {}
    for observer in map(int, ids):
        a, b = starts.get(observer, (0, 0))
        n = b - a
        out[observer] = b"".join((
            prefix, bytes((observer,)) if 0 <= observer < 128 else msgpack.packb(observer),
            _DETECTIONS, bytes((0x90 | n,)) if n < 16 else b"\xdc" + n.to_bytes(2, "big"),
            view[a * _SIZE:b * _SIZE]))
    return out
