"""Timing tool of the UVDAR model (``python -m world.uvdar_bench``): not part of the
model, it reads a clock."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from emulator.config import UvdarConfig
from emulator.protocol import Uvdar
from world.uvdar import UvdarSensor
from world.uvdar_wire import packed_messages


def grid_swarm(n: int, spacing_m: float = 5.0, height_m: float = 2.5, seed: int = 0
               ) -> tuple[list[int], NDArray[np.float64], NDArray[np.float64]]:
    """n UAVs on a square grid (row-major) at ``spacing_m``, random headings (seeded):
    (ids, xyz (n, 3), yaw (n,))."""
    side = math.ceil(math.sqrt(n))
    k = np.arange(n)
    xyz = np.stack([(k % side) * spacing_m, (k // side) * spacing_m,
                    np.full(n, height_m)], axis=1).astype(float)
    yaw = np.random.default_rng(seed).uniform(-math.pi, math.pi, n)
    return list(range(n)), xyz, yaw


def bench_uvdar(n: int, frames: int = 20, cfg: UvdarConfig | None = None, seed: int = 0,
                arrays_only: bool = False, speed_mps: float = 1.0, wire: str = "") -> float:
    """Wall seconds per frame of observe() (all observers) for n UAVs on a 5 m grid (the
    d_des of the thesis's UVDAR runs), each flying straight at ``speed_mps`` along its
    random heading, frames 1 / rate_hz apart (so the neighbour list is rebuilt as it
    would be in a run). ``arrays_only`` times measure() instead (no dict building).
    ``wire``: also make every observer's encoded ``uvdar`` message, ``"packed"`` as the
    world does (observe_arrays() and world.detections.packed_messages()) or ``"dicts"``
    (observe() and Uvdar(...).encode(), the world before 17 Dec).
    Best of 3 runs (the machine may be shared). A measurement tool, not part of the
    model: it reads a clock."""
    import time

    cfg = cfg or UvdarConfig()
    ids, xyz, yaw = grid_swarm(n, seed=seed)
    sensor = UvdarSensor(cfg, ids, np.random.default_rng(seed))
    step = speed_mps * sensor.period_s * np.column_stack([np.cos(yaw), np.sin(yaw),
                                                          np.zeros(n)])
    poses = [xyz + k * step for k in range(frames + 1)]
    best = math.inf
    for _ in range(3):
        sensor.measure(ids, poses[0], yaw)  # warm-up, and a fresh neighbour list
        t0 = time.perf_counter()
        for k in range(1, frames + 1):
            t = k * sensor.period_s
            if arrays_only:
                sensor.measure(ids, poses[k], yaw)
            elif wire == "packed":
                packed_messages(sensor.observe_arrays(t, ids, poses[k], yaw), ids, k, t)
            elif wire == "dicts":
                dets = sensor.observe(t, ids, poses[k], yaw)
                for i in ids:
                    Uvdar(k=k, t=t, id=i, detections=tuple(dets[i])).encode()
            else:
                sensor.observe(t, ids, poses[k], yaw)
        best = min(best, (time.perf_counter() - t0) / frames)
    return best


def bench_world_frame(n: int, frames: int = 20, cfg: UvdarConfig | None = None,
                      body_radius_m: float = 0.25, d_p_m: float = 10.8, repeat: int = 3,
                      seed: int = 0, speed_mps: float = 1.0) -> dict[str, float]:
    """Process CPU seconds per frame of what the world server does each UVDAR frame
    (``observe_arrays``, the packed ``uvdar`` messages, ``blind_pairs`` within ``d_p_m``)
    for n UAVs on the 5 m grid of :func:`bench_uvdar`, best of ``repeat``; and the
    detections per frame. A measurement tool, not part of the model: it reads a clock."""
    import time

    cfg = cfg or UvdarConfig()
    ids, xyz, yaw = grid_swarm(n, seed=seed)
    best, dets = math.inf, 0.0
    for _ in range(max(1, repeat)):
        sensor = UvdarSensor(cfg, ids, np.random.default_rng(seed), body_radius_m=body_radius_m)
        step = speed_mps * sensor.period_s * np.column_stack([np.cos(yaw), np.sin(yaw),
                                                              np.zeros(n)])
        poses = [xyz + k * step for k in range(frames + 1)]
        sensor.measure(ids, poses[0], yaw)  # warm-up, and a fresh neighbour list
        count = 0
        t0 = time.process_time()
        for k in range(1, frames + 1):
            t = k * sensor.period_s
            det = sensor.observe_arrays(t, ids, poses[k], yaw)
            packed_messages(det, ids, k, t)
            sensor.blind_pairs(ids, poses[k], yaw, d_p_m)
            count += len(det.id)
        best = min(best, (time.process_time() - t0) / frames)
        dets = count / frames
    return {"cpu_s": best, "detections": dets}


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="UVDAR model cost per frame")
    parser.add_argument("--n", type=int, nargs="+", default=[10, 100, 1000])
    parser.add_argument("--frames", type=int, default=20)
    args = parser.parse_args()
    for n_uav in args.n:
        full = bench_uvdar(n_uav, args.frames)
        raw = bench_uvdar(n_uav, args.frames, arrays_only=True)
        old = bench_uvdar(n_uav, args.frames, wire="dicts")
        new = bench_uvdar(n_uav, args.frames, wire="packed")
        print(f"N={n_uav:5d}: measure (arrays) {raw * 1e3:8.2f} ms/frame, observe (dicts) "
              f"{full * 1e3:8.2f}, with the wire: dicts encoded {old * 1e3:8.2f}, packed "
              f"(the world's) {new * 1e3:8.2f}")
