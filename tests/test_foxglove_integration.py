"""Foxglove channels of a real run: a real swarm, a real router, the real run.mcap read back."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import jsonschema
import pytest
from conftest import ROOT, SCENARIOS, kill_all, processes_with, swarmemu_cmd

from emulator.foxglove_scene import EVENTS_TOPIC, ORDER_TOPIC, SCENE_TOPIC, TF_TOPIC, schema
from emulator.report import read_mcap

pytestmark = pytest.mark.integration


def _t(stamp: dict) -> float:
    return round(stamp["sec"] + stamp["nsec"] * 1e-9, 6)


def test_run_mcap_carries_the_scene_and_a_sigkilled_uav_is_deleted(tmp_path: Path,
                                                                     run_id: str) -> None:
    cmd = swarmemu_cmd("run", str(SCENARIOS / "thesis_exchange.toml"), "--out", str(tmp_path),
                       "--run-id", run_id, "--quiet", "--json", "--duration", "20")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    mcap = tmp_path / "run.mcap"
    try:
        deadline = time.monotonic() + 60
        while not (mcap.exists() and mcap.stat().st_size > 30_000):  # zstd: a few sim seconds
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        victims = [p for p in processes_with(run_id) if p in processes_with("--id 2")]
        assert len(victims) == 1
        os.kill(victims[0], signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        kill_all(run_id)
    assert proc.returncode == 0, err[-2000:]
    meta, records, complete = read_mcap(mcap)
    assert complete
    truth_ids = {round(o["t"], 6): o["ids"] for topic, ty, o in records if ty == "truth"}
    by_topic: dict[str, list[dict]] = {}
    for topic, _ty, obj in records:
        by_topic.setdefault(topic, []).append(obj)
    scenes = by_topic[SCENE_TOPIC]
    # 10 Hz of sim time from the 10 Hz truth: one scene per truth frame
    assert len(scenes) == len(truth_ids)
    for topic in (SCENE_TOPIC, TF_TOPIC, EVENTS_TOPIC, ORDER_TOPIC):
        validator = jsonschema.Draft7Validator(schema(topic))
        for obj in by_topic[topic]:
            validator.validate(obj)
    deleted_at = None
    for scene in scenes:
        uavs = sorted(e["id"] for e in scene["entities"] if e["id"].startswith("uav/"))
        t = _t(scene["entities"][0]["timestamp"])
        assert uavs == [f"uav/{i}" for i in sorted(truth_ids[t])], t
        if any(d["id"] == "uav/2" for d in scene["deletions"]):
            assert deleted_at is None
            deleted_at = t
    assert deleted_at is not None, "the SIGKILLed UAV's entity was never deleted"
    # links/K are the neighbours K's last control step used: as many as /order counts
    # (a review: the senders of the poses that one step received, none in half the frames)
    order_at = {round(o["t"], 6): o for o in by_topic[ORDER_TOPIC]}
    compared = with_links = 0
    for scene in scenes:
        t = _t(scene["entities"][0]["timestamp"])
        if deleted_at - 1.0 <= t <= deleted_at + 3.0 or t not in order_at:
            continue  # the SIGKILLed UAV's pose is held by the others for stale_s (2 s)
        for e in scene["entities"]:
            if e["id"].startswith("links/"):
                k = e["id"].split("/")[1]
                drawn = len(e["lines"][0]["points"]) - 1 if e["lines"] else 0
                # no count (no answer drawn: frame 0, before its first ref): no links
                assert drawn == order_at[t]["neighbours"].get(k, 0), (t, k, e["lines"])
                compared += 1
                with_links += drawn > 0
    assert compared > 300 and with_links > 100, (compared, with_links)
    assert 2 in truth_ids[round(deleted_at - 0.1, 6)] and 2 not in truth_ids[deleted_at]
    # the transform of each UAV is its truth pose
    last_truth = [o for _topic, ty, o in records if ty == "truth"][-1]
    last_tf = by_topic[TF_TOPIC][-1]["transforms"]
    assert [tf["child_frame_id"] for tf in last_tf] == [f"uav_{i}" for i in last_truth["ids"]]
    for n, tf in enumerate(last_tf):
        assert tf["translation"]["x"] == pytest.approx(last_truth["x"][n], abs=0.005)  # drawn to the cm
        assert tf["translation"]["y"] == pytest.approx(last_truth["y"][n], abs=0.005)
    assert any(log["name"] == "lost/uav2" and log["level"] == 4 for log in by_topic[EVENTS_TOPIC])
    assert [o["alive"] for o in by_topic[ORDER_TOPIC]][-1] == 3
