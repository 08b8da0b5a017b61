"""UVDAR end to end: real processes, the cameras as the only source of neighbours."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import run_swarm

from emulator.config import from_dict
from emulator.logformat import uvdar_from_record
from emulator.report import comparable, read_mcap, report_from_mcap

pytestmark = pytest.mark.integration


def test_three_cameras_flock(tmp_path: Path, run_id: str) -> None:
    # 90 s of swarming (the scenario's 240 s would only add steady state: t* is ~20 s; mu
    # over these 91 samples, the transient in, is 0.934 on this machine, 0.997 at 120 s)
    report = run_swarm(tmp_path, "thesis_uvdar_3cam.toml", "--duration", "90", run_id=run_id)
    assert report["sensing"] == "uvdar" and report["n_agents"] == 3
    assert report["completed"] is True
    assert report["order_steady_state"] >= 0.9
    assert report["collisions"] == 0
    assert report["blind_spot_frames"] == 0  # the back camera closes the blind sector
    assert "rx" not in report["messages"] and "netem_stats" not in report["messages"]
    assert report["messages"]["uvdar"] == 3 * 1000  # 10 Hz per observer, 10 s + 90 s
    meta, records, _ = read_mcap(tmp_path / "run.mcap")
    scenario = from_dict(json.loads(meta["scenario"]))
    objs = [obj for _, kind, obj in records if kind == "uvdar"]
    # every covariance is the model's: the log keeps none of them, and recomputes them
    assert sum("cov" in obj for obj in objs) == 0
    uvdar = [uvdar_from_record(obj, scenario.uvdar) for obj in objs]
    detections = [d for msg in uvdar for d in msg.detections]
    assert len(detections) > 2 * 3 * 900  # each UAV sees its 2 neighbours nearly always
    assert all(len(d["cov"]) == 9 and d["cov"][0] > 0 and d["n"] >= 1 for d in detections)
    # positions on the 1 mm grid: the shortest decimal form has at most 3 decimals
    assert all(round(d["x"] * 1000) / 1000 == d["x"] for d in detections)
    assert not scenario.uvdar.filter and all(d["age"] == 0.0 for d in detections)
    recomputed, _ = report_from_mcap(tmp_path / "run.mcap")
    assert comparable(recomputed) == comparable(report)


def test_two_cameras_run_to_the_end_and_count_blind_spot_frames(tmp_path: Path,
                                                                 run_id: str) -> None:
    # 30 s of swarming: 123 of its frames have a blind pair (0.41) on this machine
    report = run_swarm(tmp_path, "thesis_uvdar.toml", "--duration", "30", run_id=run_id)
    assert report["completed"] is True and report["sim_duration_s"] == pytest.approx(40.0)
    assert report["lost_agents"] == []
    swarm_frames = 301  # 30 s of swarming at 10 Hz, both ends included
    assert 0 < report["blind_spot_frames"] <= swarm_frames
    assert report["blind_spot_fraction"] == pytest.approx(
        report["blind_spot_frames"] / swarm_frames)
    # a run without a radio has no netem: the recorder ends on the summary, and the world,
    # which waits for it to leave, ends at once (a review: each waited 5 s for the other)
    world_log = (tmp_path / "logs" / "world.log").read_text()
    assert "the recorder did not leave" not in world_log, world_log[-1000:]
