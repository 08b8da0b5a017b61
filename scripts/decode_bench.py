"""Decoding cost of valid messages, with the straight-line decoders (emulator/protocol.py)
and with the field-by-field checks alone (the decoders switched off), in one process:

    .venv/bin/python scripts/decode_bench.py

Process CPU, best of 5. A pose, a 100-UAV truth, and the JSON check of a netem_stats
links map of 100 UAVs (9 900 links)."""

from __future__ import annotations

import sys
import time
import timeit
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from emulator import protocol  # noqa: E402
from emulator.protocol import Pose, Truth  # noqa: E402


def best_us(fn, number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5, timer=time.process_time)) / number * 1e6


def main() -> None:
    n = 100
    truth = Truth(k=5, t=0.5, ids=tuple(range(n)), x=tuple(i * 1.1 for i in range(n)),
                  y=tuple(i * 1.2 for i in range(n)), z=(2.5,) * n, yaw=(0.1,) * n,
                  vx=(0.2,) * n, vy=(0.3,) * n, phase="swarming", alive=tuple(range(n)),
                  blind_pairs=0).encode()
    pose = Pose(src=3, seq=10, t=12.5, x=1.23456789, y=-2.5, z=2.5, yaw=0.3).encode()
    for name, cls, data, number in (("pose", Pose, pose, 20000),
                                    ("truth, 100 UAVs", Truth, truth, 3000)):
        cls.decode(data)
        fast, fast_raw = cls.__dict__["_fast"], cls.__dict__["_fast_raw"]
        t_fast = best_us(lambda c=cls, d=data: c.decode(d), number)
        cls._fast, cls._fast_raw = (lambda body: None), (lambda data: None)
        t_slow = best_us(lambda c=cls, d=data: c.decode(d), number)
        cls._fast, cls._fast_raw = fast, fast_raw
        print(f"{name:16s} decode: {t_fast:8.1f} us straight-line, {t_slow:8.1f} us field checks")
    links = {f"{i}->{j}": {"sent": 10, "delivered": 9, "delivery_ratio": 0.9,
                           "latency_p50_s": 0.01, "latency_p99_s": None, "dropped": 1}
             for i in range(n) for j in range(n) if i != j}
    value = {"links": links, "totals": {"sent": 99000}}
    t_fast = best_us(lambda: protocol._json_finite(value, "p"), 3) / 1e3
    saved = protocol._json_ok
    protocol._json_ok = lambda v: False
    t_slow = best_us(lambda: protocol._json_finite(value, "p"), 3) / 1e3
    protocol._json_ok = saved
    print(f"netem_stats JSON check (9 900 links): {t_fast:.1f} ms fast, "
          f"{t_slow:.1f} ms element by element")


if __name__ == "__main__":
    main()
