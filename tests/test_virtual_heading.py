"""``flocking.virtual_heading`` end to end (in-process engine): the bodies hold their yaw,
the UAVs move along virtual headings that turn and align, and the run's order is over
their directions of travel (docs/reference.md 1.7)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import run_swarm

from emulator.metrics import order_parameter
from emulator.report import comparable, read_mcap, report_from_mcap


def test_virtual_heading_swarm_aligns_its_motion_and_the_report_says_over_what(
        tmp_path: Path, run_id: str) -> None:
    report = run_swarm(tmp_path, "thesis_uvdar_3cam.toml", "--engine", "inprocess",
                       "--duration", "60", "--set", "run.hover_s=2",
                       "--set", "flocking.virtual_heading=true", "--no-figures", run_id=run_id)
    assert report["completed"] is True and report["order_heading"] == "motion"
    # at the start of swarming the UAVs are at rest: their held yaws, not a false 1.0
    assert report["order_series"][0][1] < 0.9
    _, records, _ = read_mcap(tmp_path / "run.mcap")
    truths = sorted((obj for _, kind, obj in records if kind == "truth"), key=lambda o: o["k"])
    swarming = [o for o in truths if o["phase"] == "swarming"]
    assert len(swarming) == 600  # t = 2.0 .. 61.9 s; the frame at 62.0 s is "stopped"
    yaws = np.array([o["yaw"] for o in swarming])
    assert float(np.max(np.abs(yaws - yaws[0]))) < 0.05  # every body held at its heading
    # the report's series is psi over the velocities at 1 Hz, recomputed here from the log
    t0 = swarming[0]["t"]
    by_second = {round(o["t"] - t0, 6): o for o in truths}  # 60 s: the "stopped" frame
    series = report["order_series"]
    assert len(series) == 61
    for t, psi in series:
        o = by_second[round(t, 6)]
        motion = [math.atan2(vy, vx) if math.hypot(vx, vy) >= 0.05 else yaw  # at rest: yaw
                  for vx, vy, yaw in zip(o["vx"], o["vy"], o["yaw"], strict=True)]
        # to 1e-12: numpy's vectorised arctan2 (SIMD on AVX-512 CPUs) and math.atan2 can
        # differ in the last bit (docs/decisions.md, "Reproducibility")
        assert psi == pytest.approx(order_parameter(motion), rel=1e-12, abs=1e-12)
    tail = [psi for _, psi in series[-30:]]
    assert float(np.median(tail)) >= 0.95  # the motion aligns
    assert order_parameter(yaws[-1]) < 0.7  # the held bodies do not: yaw's psi is not the run's
    assert report["collisions"] == 0
    recomputed, _ = report_from_mcap(tmp_path / "run.mcap")
    live = {k: v for k, v in comparable(report).items() if k not in ("engine", "engine_wall_s")}
    assert comparable(recomputed) == live  # the report from the log: the same
