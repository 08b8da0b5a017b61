"""Timing: the throttle releases the same sequence in lockstep and realtime, each source on
its own seeded phase (network.rate_phase)."""

from __future__ import annotations

import numpy as np
import pytest

from emulator import config
from emulator.config import NetworkConfig
from emulator.errors import ConfigError
from netem.links import Netem, rate_phase

FRAME_S = 0.1
CONTROL_EVERY = 2  # agents broadcast at 5 Hz: every other 10 Hz frame
IDS = (0, 1, 2, 3)
POS = {i: (float(i), 0.0) for i in IDS}


def _net(phase: str = "random", seed: int = 1) -> Netem:
    return Netem(NetworkConfig(rate_hz=2.0, rate_phase=phase), list(IDS),
                 np.random.SeedSequence(seed))


def _sends(frames: int) -> list[tuple[float, int, bytes]]:
    """(t, src, payload) of 5 Hz senders stamped on frame times k * 0.1 s, in frame order."""
    return [(k * FRAME_S, src, f"{src}:{k}".encode())
            for k in range(frames) if k % CONTROL_EVERY == 0 for src in IDS]


def lockstep_path(net: Netem, sends, frames: int) -> list[tuple[int, float, bytes]]:
    """As the lockstep relay: the sends of frame k-1, then step(t_k)."""
    by_frame: dict[int, list] = {}
    for t, src, payload in sends:
        by_frame.setdefault(round(t / FRAME_S), []).append((t, src, payload))
    out = []
    for k in range(1, frames + 1):
        for t, src, payload in by_frame.get(k - 1, []):
            net.send(t, src, payload)
        out += net.step_deliveries(k * FRAME_S, POS)
    return sorted((d.src, d.release_s, d.payload) for d in out if d.dst == (d.src + 1) % 4)


def realtime_path(net: Netem, sends, frames: int, late_s: np.ndarray, bundles: bool = False,
                  buckets: list | None = None) -> list[tuple[int, float, bytes]]:
    """As the realtime relay: each send when it comes, a step at every due time
    (``Netem.next_event_s``) but late by a random amount, and at the end. ``bundles``: as
    the relay does (netem.pacing): a step to each frame's start t_k (deadline_s), taken
    late by a random amount, the sends that came by then first; ``buckets`` gets each
    bundle's (t_k, due times)."""
    from netem.pacing import deadline_s

    out, i, end = [], 0, frames * FRAME_S
    queue = list(sends)
    while True:
        due = net.next_event_s()
        step_to = due
        if due is not None and bundles:
            step_to = deadline_s(due, FRAME_S)
        wake = None if step_to is None else step_to + late_s[i % len(late_s)]
        i += 1
        if queue and (wake is None or queue[0][0] <= wake):
            net.send(*queue.pop(0))
            continue
        if wake is None or wake > end:
            break
        got = net.step_deliveries(step_to if bundles else wake, POS)
        if buckets is not None:
            buckets.append((step_to, [d.due_s for d in got]))
        out += got
    out += net.step_deliveries(end, POS)
    return sorted((d.src, d.release_s, d.payload) for d in out if d.dst == (d.src + 1) % 4)


@pytest.mark.parametrize("phase", ["random", "aligned"])
def test_lockstep_and_realtime_release_the_same_sequence(phase):
    frames = 200  # 20 s
    sends = _sends(frames)
    lock = lockstep_path(_net(phase), sends, frames)
    late = np.random.default_rng(7).uniform(0.0, 0.03, 97)
    real = realtime_path(_net(phase), sends, frames, late)
    assert lock == real
    # a bundle per frame, at its start (as the relay): the same releases, and each bundle
    # holds exactly what fell due in its frame, (t_{k-1}, t_k]
    buckets: list = []
    assert realtime_path(_net(phase), sends, frames, late, bundles=True,
                         buckets=buckets) == lock
    assert sum(len(d) for _, d in buckets) > 300
    for t_k, dues in buckets:
        assert abs(t_k / FRAME_S - round(t_k / FRAME_S)) < 1e-9
        assert all(t_k - FRAME_S - 1e-9 < d <= t_k + 1e-9 for d in dues), (t_k, dues)
    for src in IDS:
        ticks = [t for s, t, _ in lock if s == src]
        assert len(ticks) == 40  # 2 Hz x 20 s, not 3 Hz
        assert np.allclose(np.diff(ticks), 0.5, atol=1e-9)
        # each tick carries the newest broadcast sent strictly before it
        for s, t, payload in lock:
            if s == src:
                k = int(payload.decode().split(":")[1])
                assert t - 0.2 - 1e-9 < k * FRAME_S < t


def test_phases_are_seeded_per_source_and_aligned_is_on_the_grid():
    seed = np.random.SeedSequence(1)
    phases = [rate_phase(seed, src) for src in range(100)]
    assert phases == [rate_phase(np.random.SeedSequence(1), src) for src in range(100)]
    assert len(set(phases)) == 100 and 0.0 <= min(phases) and max(phases) < 1.0
    assert 0.35 < float(np.mean(phases)) < 0.65  # uniform on [0, 1)
    assert phases != [rate_phase(np.random.SeedSequence(2), src) for src in range(100)]
    frames = 100
    for phase in ("random", "aligned"):
        got = lockstep_path(_net(phase), _sends(frames), frames)
        firsts = {src: min(t for s, t, _ in got if s == src) for src in IDS}
        if phase == "aligned":
            assert set(firsts.values()) == {0.5}
        else:
            expected = {src: (rate_phase(np.random.SeedSequence(1), src)) / 2.0 for src in IDS}
            expected = {s: v if v > 1e-9 else v + 0.5 for s, v in expected.items()}
            assert firsts == pytest.approx(expected, abs=1e-12)
            assert len(set(firsts.values())) == len(IDS)


def test_rate_phase_is_validated():
    with pytest.raises(ConfigError, match=r"network\.rate_phase.*aligned"):
        config.from_dict({"network": {"rate_phase": "shared"}})
    assert config.from_dict({}).network.rate_phase == "random"


def test_relay_lateness_percentiles():
    from collections import Counter

    from netem.relay import relay_lateness

    assert relay_lateness(Counter()) == {"relay_deliveries": 0, "relay_late_p50_s": None,
                                         "relay_late_p99_s": None, "relay_late_max_s": None}
    got = relay_lateness(Counter({3: 98, 100: 1, 500: 1}))  # 0.1 ms bins
    assert got == {"relay_deliveries": 100, "relay_late_p50_s": 0.0003,
                   "relay_late_p99_s": 0.01, "relay_late_max_s": 0.05}


def test_agent_reports_what_it_received_and_its_input_age():
    from agent.stack import AgentStack
    from emulator.protocol import Odom, Pose

    stack = AgentStack(0, config.from_dict({}))

    def odom(k: int) -> Odom:
        return Odom(k=k, t=k * 0.1, id=0, x=0.0, y=0.0, z=2.5, yaw=0.0, vx=0.0, vy=0.0,
                    mission="start", rx=True, uvdar=False)

    poses = tuple(Pose(src=s, seq=7, t=0.3, x=5.0 * s, y=0.0, z=2.5, yaw=0.0).encode()
                  for s in (1, 2))
    own = Pose(src=0, seq=1, t=0.3, x=0.0, y=0.0, z=2.5, yaw=0.0).encode()
    ref = stack.step(odom(4), poses + (own, b"\x00junk"), None, (0.35, 0.36, 0.37, 0.38))
    assert (ref.rx_src, ref.rx_seq, ref.rx_tx_s) == ((1, 2), (7, 7), (0.35, 0.36))
    assert ref.input_age_max_s == pytest.approx(0.4 - 0.3)  # control frame: oldest pose
    assert ref.late_steps == ref.skipped_steps == 0
    ref = stack.step(odom(5))
    assert ref.rx_src == () and ref.input_age_max_s == -1.0  # no control step at k = 5
    legacy = stack.step(odom(6), poses[:1])  # netem gave no tx_s: the pose's own time
    assert legacy.rx_tx_s == (0.3,)


def test_realtime_deliveries_go_out_in_their_frames_bundle_never_early():
    """An agent takes its rx at its step, when the frame's odometry comes: a delivery due
    in (t_{k-1}, t_k] goes out at t_k, in bundle k; never before its due time, never a
    frame after it."""
    from netem.pacing import deadline_s

    frame = 0.1
    for due in (0.0001, 0.01, 0.05, 0.0749, 0.0999, 0.1):
        assert deadline_s(due, frame) == pytest.approx(0.1)
    assert deadline_s(0.0, frame) == 0.0  # frame 0's bundle: what is due at t = 0
    assert deadline_s(0.1000001, frame) == pytest.approx(0.2)
    assert deadline_s(1.23, frame) == pytest.approx(1.3)
    assert deadline_s(0.3, frame) == pytest.approx(0.3)  # a float k * frame: its own frame
    assert deadline_s(0.001, 0.02) == pytest.approx(0.02)
    rng = np.random.default_rng(3)
    for due in rng.uniform(0.0, 50.0, 2000):
        out = deadline_s(float(due), frame)
        assert due <= out + 1e-9 and out < due + frame
        assert abs(out / frame - round(out / frame)) < 1e-9  # a frame's start


def test_realtime_statistics_come_mid_frame_once_a_second():
    """netem's 1 Hz statistics (~8 ms at 60 UAVs, ~40 ms with every link) are taken half a
    frame in, away from the frames' starts, where the bundles go out and every agent
    steps: the next ones half a frame into the frame 1 s later."""
    from netem.pacing import STATS_PHASE, stats_after

    frame = 0.1
    assert STATS_PHASE == 0.5
    assert stats_after(0.05, frame) == pytest.approx(1.05)
    assert stats_after(0.053, frame) == pytest.approx(1.05)  # taken a little late
    assert stats_after(2.049, frame) == pytest.approx(3.05)
    assert stats_after(2.1, frame) == pytest.approx(3.15)  # half a frame late: the next
    assert stats_after(0.015, 0.03) == pytest.approx(1.005)  # a frame that does not divide 1 s
    t = STATS_PHASE * frame
    for _ in range(50):  # 1 Hz on average, each half a frame in
        t = stats_after(t + 0.004, frame)
        assert abs(t / frame - round(t / frame) - 0.5) < 1e-6 or \
            abs(t / frame - round(t / frame) + 0.5) < 1e-6
    assert t == pytest.approx(50.05)
