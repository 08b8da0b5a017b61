"""Timing end to end: real processes, a real router, the real MCAP file read back."""

from __future__ import annotations

import json
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, run_swarm, swarmemu_cmd

from emulator.logformat import deliveries
from emulator.report import read_mcap

pytestmark = pytest.mark.integration


def receptions(mcap: Path, receiver: int, t0: float, t1: float) -> Counter[int]:
    """Poses per source in the rx bundles stamped in [t0, t1) to ``receiver``."""
    got: Counter[int] = Counter()
    for d in deliveries(read_mcap(mcap)[1]):
        if d.receiver == receiver and t0 - 1e-9 <= d.t < t1 - 1e-9:
            got[d.src] += 1
    return got


def test_lockstep_exchange_is_2hz_and_fidelity_ok_live_and_from_the_log(
        thesis_exchange_run: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    run_dir, report = thesis_exchange_run  # 10 s hover + 240 s swarming (tests/conftest.py)
    # per source at receiver 0, 10 s: 20 poses (2 Hz), not 30 (the old 3 Hz)
    got = receptions(run_dir / "run.mcap", 0, 20.0, 30.0)
    assert set(got) == {1, 2, 3}
    assert all(abs(n - 20) <= 1 for n in got.values()), got
    assert report["network"]["totals"]["released"] in range(4 * 2 * 250 - 4, 4 * 2 * 250 + 1)
    f = report["fidelity"]
    assert f["verdict"] == "ok", f["reasons"]
    ex = f["exchange"]
    assert ex["links"] == 12 and ex["window_s"] == [10.0, 250.0]
    assert ex["rate_hz"]["p5"] == ex["rate_hz"]["max"] == 2.0  # exact: 480 poses in 240 s
    assert 0.0 <= ex["latency_s"]["max"] <= 0.1 + 1e-9  # no delay: used by the next frame
    assert f["control"]["late_steps"] == f["control"]["skipped_steps"] == 0
    assert f["world"]["overruns"] == 0 and f["relay"] is None
    on_disk = json.loads((run_dir / "report.json").read_text())
    assert on_disk["fidelity"] == f
    proc = subprocess.run(swarmemu_cmd("report", str(run_dir / "run.mcap"), "--out",
                                       str(tmp_path / "again"), "--json"),
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout)["fidelity"] == f


def test_realtime_that_cannot_keep_up_says_degraded(tmp_path: Path, run_id: str) -> None:
    # 40 UAVs on 10 ms frames with 1 ms physics: ~4000 agent answers per second of
    # sim time, far more than this machine's ~600-1000/s (docs/performance.md; 10 UAVs
    # kept up at its fastest, 18 Dec: 0-6% of frames overran, against 19-30% with 20; on
    # 24 Dec, with the world ahead of the agents and room in Zenoh's queues, 20 kept up
    # once in CI: `ok`)
    report = run_swarm(tmp_path, "thesis_exchange.toml", "--clock", "realtime",
                       "--duration", "4", "--set", "run.hover_s=1", "--set", "swarm.n=40",
                       "--set", "run.frame_s=0.01", "--set", "run.physics_dt_s=0.001",
                       run_id=run_id)
    f = report["fidelity"]
    assert f["verdict"] == "degraded"
    assert f["reasons"], f
    assert f["world"]["overruns"] > 0.01 * f["world"]["frames"]
    assert any(r.startswith("world overran") for r in f["reasons"])


def test_realtime_world_and_netem_run_ahead_of_the_agents_as_the_os_allows(
        tmp_path: Path, run_id: str) -> None:
    """run.realtime_nice (-10): in realtime the world and netem ask for it before their
    threads start; the log says what they got (summary.nice, netem's totals.nice), and
    the report's fidelity shows it. Root (as here) gets it; a user without CAP_SYS_NICE
    keeps the nice it was started with, and the world's log says so."""
    import os

    from conftest import may_raise_priority
    report = run_swarm(tmp_path, "thesis_exchange.toml", "--clock", "realtime",
                       "--duration", "2", "--set", "run.hover_s=1", run_id=run_id)
    inherited = os.getpriority(os.PRIO_PROCESS, 0)
    expected = min(-10, inherited) if may_raise_priority(-10) else inherited
    f = report["fidelity"]
    assert f["world"]["nice"] == expected and f["relay"]["nice"] == expected, f
    world_log = (tmp_path / "logs" / "world.log").read_text()
    assert ("could not raise" in world_log) == (expected != -10 and inherited > -10)


def test_realtime_netem_sends_one_bundle_per_frame_never_early(
        tmp_path: Path, run_id: str) -> None:
    """Realtime netem sends each live agent one rx per frame, at the frame's start, with
    what fell due in that frame (netem.pacing.deadline_s), as lockstep does; the odometry
    announces it and the agent steps with both. Before, it sent one rx per due time (20
    UAVs at 2 Hz with their own tick phases: ~4 a frame) and later one at a flush plus one
    per due time in a frame's last 25 ms. Never a delivery before its due time (no delay
    here: its tick, ``tx_s``)."""
    report = run_swarm(tmp_path, "thesis_exchange.toml", "--clock", "realtime",
                       "--duration", "2", "--set", "run.hover_s=1", "--set", "swarm.n=20",
                       run_id=run_id)
    frame_s = 0.1
    per_frame: Counter[tuple[int, int]] = Counter()
    deliveries = 0
    early, outside = [], []
    for _, kind, obj in read_mcap(tmp_path / "run.mcap")[1]:
        if kind != "rx":
            continue
        per_frame[(obj["id"], obj["k"])] += 1
        t_k = obj["k"] * frame_s
        for src, tx in zip(obj["src"], obj["tx_s"], strict=True):
            deliveries += 1
            if obj["t"] < tx - 1e-9:
                early.append((src, obj["id"], tx, obj["t"]))
            if not t_k - frame_s - 1e-9 < tx <= t_k + 1e-9:
                outside.append((src, obj["id"], obj["k"], tx))
    assert not early, early[:5]
    assert not outside, outside[:5]  # bundle k: what fell due in (t_{k-1}, t_k]
    assert deliveries > 1200  # 20 x 19 links at 2 Hz over ~3 s (2 153 in a run here)
    frames = report["fidelity"]["world"]["frames"]
    assert max(per_frame.values()) == 1  # one per receiver and frame, not one per due time
    assert len(per_frame) >= 0.98 * 20 * frames, (len(per_frame), frames)
    f = report["fidelity"]
    steps = 20 * frames
    assert f["control"]["late_steps"] <= 0.02 * steps, f["control"]  # the bundle came in time
    relay = f["relay"]
    assert relay["deliveries"] == deliveries and relay["late_p50_s"] < 0.02, relay
    # netem's statistics are of the run's sim time: the last (final) one at the run's end
    # at the latest, none after it (it was stamped 3.95 s here: netem's clock ran on)
    stats = [(obj["t"], obj["final"]) for _, kind, obj in read_mcap(tmp_path / "run.mcap")[1]
             if kind == "netem_stats"]
    assert stats[-1][1] and not any(final for _, final in stats[:-1]), stats
    times = [t for t, _ in stats]
    assert times == sorted(times) and 2.0 <= times[-1] <= 3.0 + 1e-9, stats


def test_realtime_releases_the_pose_lockstep_would_on_each_tick(tmp_path: Path,
                                                                 run_id: str) -> None:
    """A review: in realtime netem stamped a transmission with its arrival (after the
    agent's step and the transport), so a source whose throttle tick came a few ms after
    the control steps released the pose of the step before: 19 of 49 and 7 of 50 releases
    of two sources 0.2 s staler than lockstep's, which the latency (from the tick) cannot
    show. Each release must carry the newest pose made strictly before its tick."""
    import bisect

    run_swarm(tmp_path, "thesis_exchange.toml", "--clock", "realtime", "--duration", "20",
              "--set", "run.hover_s=5", "--set", "swarm.n=10", "--no-figures", run_id=run_id)
    _, records, complete = read_mcap(tmp_path / "run.mcap")
    assert complete
    made: dict[int, list[tuple[float, int]]] = {}
    released: dict[tuple[int, float], int] = {}
    for _topic, kind, obj in records:
        if kind == "ref":
            for p in obj.get("tx") or ():
                made.setdefault(p["src"], []).append((p["t"], p["seq"]))
        elif kind == "rx":
            for s, q, tx in zip(obj["src"], obj["seq"], obj["tx_s"], strict=True):
                released[(s, round(tx, 9))] = q
    stale: Counter[int] = Counter()
    total: Counter[int] = Counter()
    for (src, tick), seq in released.items():
        poses = sorted(made[src])
        i = bisect.bisect_left([t for t, _ in poses], tick - 1e-9) - 1
        total[src] += 1
        stale[src] += i >= 0 and poses[i][1] != seq
    assert len(total) == 10 and min(total.values()) >= 45  # 2 Hz over ~25 s
    # (a pose that came more than a frame late is stamped with its arrival still: a loaded
    # machine may leave a few; the old stamping left 38% for one source)
    assert max(stale[s] / total[s] for s in total) <= 0.1, dict(stale)
