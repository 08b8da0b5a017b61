"""Real processes, a real Zenoh router on loopback, the real MCAP file read back."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import (ROOT, SCENARIOS, batch_frames, kill_all, processes_with, run_swarm,
                      swarmemu_cmd, wait_gone)

from emulator.errors import EmulatorError
from emulator.report import comparable, read_mcap, report_from_mcap

pytestmark = pytest.mark.integration


def test_thesis_exchange_flocks_and_mcap_report_matches(
        thesis_exchange_run: tuple[Path, dict[str, Any]]) -> None:
    """The thesis's pose-exchange run, lockstep, 240 s, default seed."""
    tmp_path, report = thesis_exchange_run
    assert report["completed"] is True
    assert report["sim_duration_s"] == pytest.approx(250.0)
    assert len(report["order_series"]) == 241  # psi at 1 Hz, t = 0..240 s of swarming
    assert report["order_steady_state"] >= 0.95
    assert report["collisions"] == 0
    assert report["min_distance_m"] > 1.0
    assert report["groups_final"] == 1
    assert report["lost_agents"] == []
    assert report["invalid_dropped"] == 0
    frames = 2501  # k = 0..2500 at 0.1 s
    assert report["messages"]["truth"] == frames
    assert report["messages"]["odom"] == 4 * (frames - 1)  # the last frame asks no answer
    assert report["messages"]["ref"] == 4 * (frames - 1)
    assert report["messages"]["rx"] == 4 * frames
    for name in ("run.mcap", "report.json", "order.png", "trajectories.png"):
        assert (tmp_path / name).stat().st_size > 1000, name
    recomputed, _ = report_from_mcap(tmp_path / "run.mcap")
    assert recomputed["log_complete"] is True
    assert comparable(recomputed) == comparable(report)
    # lockstep asks for no priority: the world runs at the nice it was started with
    assert report["fidelity"]["world"]["nice"] == os.getpriority(os.PRIO_PROCESS, 0)
    meta, _, _ = read_mcap(tmp_path / "run.mcap")
    assert meta["seed"] == "1" and json.loads(meta["scenario"])["flocking"]["d_des_m"] == 6.0
    # the world publishes a frame's truth before its odometry: each odometry is logged at
    # its own frame's time (it was the frame before's when truth came last)
    odom = batch_frames(tmp_path / "run.mcap", "odom")
    assert sum(len(rows) for _, rows in odom) == 4 * (frames - 1)
    assert all(rows == [f] * len(rows) for f, rows in odom), odom[:3]


def test_same_seed_same_truth_other_seed_different(tmp_path: Path, run_id: str) -> None:
    """Also: --no-figures writes the same run without order.png and trajectories.png."""
    short = ("--duration", "20", "--set", "run.hover_s=3")
    a = run_swarm(tmp_path / "a", "thesis_exchange.toml", *short, "--seed", "7", run_id=run_id + "a")
    b = run_swarm(tmp_path / "b", "thesis_exchange.toml", *short, "--seed", "7", "--no-figures",
                  run_id=run_id + "b")
    c = run_swarm(tmp_path / "c", "thesis_exchange.toml", *short, "--seed", "8", run_id=run_id + "c")
    assert a["truth_frames"] == b["truth_frames"] == 231
    assert a["truth_digest"] == b["truth_digest"]
    assert a["order_series"] == b["order_series"]
    assert c["truth_digest"] != a["truth_digest"]
    assert {p.name for p in (tmp_path / "a").glob("*.png")} == {"order.png", "trajectories.png"}
    assert not list((tmp_path / "b").glob("*.png")) and (tmp_path / "b" / "report.json").is_file()


def test_the_log_ends_on_netems_final_statistics_and_the_world_leaves_after_the_recorder(
        tmp_path: Path, run_id: str) -> None:
    """The recorder's log is complete once the world's summary and netem's last statistics
    (the only ones marked final) are in: it leaves then, and the world, which waits for
    it, after it (before, the recorder waited for the world to leave, then 0.5 s more)."""
    import zenoh
    from harness import LiveRun

    from emulator import bus

    live = LiveRun(tmp_path, run_id, "--duration", "6", "--set", "run.hover_s=1")
    left: list[str] = []
    try:
        with zenoh.open(bus.client_config(live.endpoint())) as session:
            def on_alive(sample: zenoh.Sample) -> None:
                if sample.kind == zenoh.SampleKind.DELETE:
                    left.append(str(sample.key_expr).rsplit("/", 1)[-1])

            session.liveliness().declare_subscriber(f"swarm/{run_id}/alive/*", on_alive,
                                                    history=True)
            live.watch()
            live.wait_frame(1)  # our subscriber was up while the run was
            code, report = live.finish()
    finally:
        live.close()
    assert code == 0 and report is not None and report["completed"] is True
    assert left.index("recorder") < left.index("world"), left
    frames = 71
    _, records, _ = read_mcap(tmp_path / "run.mcap")
    stats = [obj for _, kind, obj in records if kind == "netem_stats"]
    assert [s.get("final", False) for s in stats] == [False] * (len(stats) - 1) + [True]
    assert sum(1 for _, kind, _ in records if kind == "summary") == 1
    logged, _ = report_from_mcap(tmp_path / "run.mcap")
    assert logged["log_complete"] is True
    assert logged["messages"]["truth"] == frames
    assert logged["messages"]["ref"] == logged["messages"]["odom"] == 4 * (frames - 1)
    assert logged["messages"]["rx"] == 4 * frames
    assert comparable(logged) == comparable(report)


def _start(tmp_path: Path, run_id: str, *extra: str) -> subprocess.Popen[str]:
    cmd = swarmemu_cmd("run", str(SCENARIOS / "thesis_exchange.toml"), "--out", str(tmp_path),
                       "--run-id", run_id, "--quiet", "--json", *extra)
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _wait_for_frames(mcap: Path, proc: subprocess.Popen[str], frames: int,
                     timeout_s: float = 60.0) -> None:
    """Until the log on disk (its closed chunks) holds ``frames`` truth records."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        try:
            _, records, _ = read_mcap(mcap)
        except EmulatorError:  # not there yet, or its magic bytes not yet written
            records = []
        if sum(1 for _, kind, _ in records if kind == "truth") >= frames:
            return
        time.sleep(0.3)
    raise AssertionError(f"{mcap} did not reach {frames} frames")


def test_sigint_stops_everything_and_leaves_readable_mcap(tmp_path: Path, run_id: str) -> None:
    proc = _start(tmp_path, run_id)
    try:
        _wait_for_frames(tmp_path / "run.mcap", proc, 75)
        assert len(processes_with(run_id)) >= 7  # launcher, recorder, netem, world, 4 agents
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        proc.wait(timeout=10)
        left = wait_gone(run_id, 5.0 - (time.monotonic() - t0))
        assert left == [], f"processes left behind: {left}"
        assert proc.returncode == 130
    finally:
        kill_all(run_id)
    report, _ = report_from_mcap(tmp_path / "run.mcap")
    assert report["log_complete"] is True  # the recorder finalized the file
    assert 10 < report["truth_frames"] < 2501
    assert report["completed"] is False
    # the frames that ran kept their timing, but the verdict does not speak for a whole run
    fid = report["fidelity"]
    assert fid["verdict"] == "incomplete", fid["reasons"]
    assert fid["reasons"][-1].startswith(
        f"the run did not complete (sim time {report['sim_duration_s']:.1f} of 250.0 s)")


def _signal_agent_mid_run(tmp_path: Path, run_id: str, agent: int, sig: int,
                          *extra: str) -> dict:
    """Start a run, send ``sig`` to one agent process at frame 50 (seen live, from an
    outside client: the log on disk closes a chunk only every 5 s, and a 4-UAV run can be
    over by then), return the final report."""
    from harness import LiveRun

    live = LiveRun(tmp_path, run_id, *extra)
    try:
        live.watch()
        live.wait_frame(50)
        live.signal("agent", sig, agent=agent)
        code, report = live.finish()
    finally:
        live.close()
    assert code == 0, live.stderr[-2000:]
    assert report is not None and report["completed"] is True
    return report


def test_sigkill_of_one_agent_run_goes_on_and_report_names_it(tmp_path: Path, run_id: str) -> None:
    report = _signal_agent_mid_run(tmp_path, run_id, 2, signal.SIGKILL, "--duration", "40")
    assert report["lost_agents"] == [2]
    assert "liveliness" in report["lost_why"]["2"]
    assert report["sim_duration_s"] == pytest.approx(50.0)
    assert any(e["kind"] == "lost" and e["id"] == 2 for e in report["events"])
    recomputed, _ = report_from_mcap(tmp_path / "run.mcap")
    assert recomputed["lost_agents"] == [2]


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_report_reads_log_of_a_sigkilled_recorder(tmp_path: Path, run_id: str,
                                                  compression: str) -> None:
    """Every chunk the recorder closed before SIGKILL is read back, compressed or not."""
    proc = _start(tmp_path, run_id, "--set", f'record.compression="{compression}"')
    try:
        _wait_for_frames(tmp_path / "run.mcap", proc, 100)
        recorders = [p for p in processes_with(run_id) if p in processes_with(" record ")]
        assert len(recorders) == 1
        import os

        os.kill(recorders[0], signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        kill_all(run_id)
    assert proc.returncode == 2  # the launcher reports the dead recorder and stops the swarm
    report, _ = report_from_mcap(tmp_path / "run.mcap")
    assert report["log_complete"] is False
    assert report["truth_frames"] >= 100  # what was on disk before the kill
    assert len(report["order_series"]) > 0 or report["truth_frames"] < 100
    cli = subprocess.run(swarmemu_cmd("report", str(tmp_path / "run.mcap"), "--json"), cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout)["truth_frames"] == report["truth_frames"]


def test_realtime_run_keeps_real_time(tmp_path: Path, run_id: str) -> None:
    report = run_swarm(tmp_path, "thesis_exchange.toml", "--clock", "realtime", "--duration",
                       "8", "--set", "run.hover_s=2", run_id=run_id, timeout_s=90)
    assert report["clock"] == "realtime"
    assert report["sim_duration_s"] == pytest.approx(10.0)
    assert 0.95 <= report["rtf"] <= 1.05
    assert report["lost_agents"] == []


def test_garbage_on_the_wire_is_dropped_and_counted(tmp_path: Path, run_id: str,
                                                     router_endpoint: str) -> None:
    """Random bytes, wrong types and NaN on live keys: nobody crashes, every drop counted."""
    import math

    import msgpack
    import zenoh

    from emulator import bus
    from emulator.protocol import Ref

    endpoint = router_endpoint
    try:
        proc = _start(tmp_path, run_id, "--connect", endpoint, "--duration", "30")
        _wait_for_frames(tmp_path / "run.mcap", proc, 25)
        bad_ref = Ref(k=5, t=0.5, id=1, x=0, y=0, z=0, yaw=0, state="x", neighbours=0,
                      input_age_s=0, invalid=0).to_json()
        bad_ref["x"] = math.nan
        with zenoh.open(bus.client_config(endpoint)) as s:
            s.put(f"swarm/{run_id}/agent/0/odom", b"\xc1\xff garbage")
            s.put(f"swarm/{run_id}/agent/1/ref", msgpack.packb(bad_ref))
            s.put(f"swarm/{run_id}/agent/2/rx", msgpack.packb({"v": 1, "k": "no"}))
            s.put(f"swarm/{run_id}/agent/3/rx", msgpack.packb({"v": 99}))
        out, err = proc.communicate(timeout=120)
    finally:
        kill_all(run_id)
    assert proc.returncode == 0, err[-2000:]
    report = json.loads(out)
    assert report["completed"] is True and report["lost_agents"] == []
    assert report["invalid_logged"] is None  # only the log knows
    # none of it is signed by the run: every receiver drops and counts what it receives
    assert report["invalid_by"]["world"] == 3  # the NaN reference, the two rx (barrier inputs)
    assert report["invalid_by"]["netem"] == 2  # the NaN reference and the odom garbage
    agents = report["invalid_by"]["agents"]
    assert agents["0"] == 1 and agents["2"] == 1 and agents["3"] == 1  # odom, rx, rx
    assert report["invalid_dropped"] == 8
    recomputed, _ = report_from_mcap(tmp_path / "run.mcap")
    assert recomputed["invalid_logged"] == 4  # kept on the log's _invalid channel
    assert comparable(recomputed) == comparable(report)


def test_frozen_agent_is_dropped_after_the_barrier_timeout(tmp_path: Path, run_id: str) -> None:
    """SIGSTOP keeps the liveliness token for the ~10 s lease: the barrier's own timeout
    must drop the agent, and the run goes on."""
    report = _signal_agent_mid_run(tmp_path, run_id, 1, signal.SIGSTOP, "--duration", "30",
                                   "--set", "run.barrier_timeout_s=2")
    assert report["lost_agents"] == [1]
    assert report["lost_why"]["1"] == "frozen"
    assert report["messages"]["truth"] == 401
