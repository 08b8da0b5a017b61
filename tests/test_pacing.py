"""The clock modes' pacers (world/pacing.py, netem/pacing.py): what differs between
lockstep and realtime, with the frame loops themselves time-agnostic."""

from __future__ import annotations

import os
import threading
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emulator.barrier import FrameBarrier
from emulator.clock import WallClock
from emulator.config import RunConfig
from emulator.errors import ConfigError
from netem.pacing import RELAY_PACERS, LockstepRelayPacer, RealtimeRelayPacer, TruthClock
from world.pacing import WORLD_PACERS, LockstepPacer, RealtimePacer, world_pacer


def test_every_clock_mode_has_a_pacer_in_each_process() -> None:
    modes = RunConfig.__dataclass_fields__["clock"].metadata["choices"]
    assert WORLD_PACERS.names() == RELAY_PACERS.names() == tuple(modes)
    assert isinstance(world_pacer(RunConfig(clock="lockstep")), LockstepPacer)
    assert isinstance(world_pacer(RunConfig(clock="realtime")), RealtimePacer)
    assert (LockstepRelayPacer.blocking, RealtimeRelayPacer.blocking) == (True, False)
    with pytest.raises(ConfigError, match=r"run.clock: 'fast' is not accepted; expected one "
                                          r"of 'lockstep', 'realtime'"):
        WORLD_PACERS.get("fast")


def test_lockstep_never_sleeps_and_waits_for_every_answer() -> None:
    pacer = world_pacer(RunConfig(clock="lockstep", barrier_timeout_s=5.0))
    assert (pacer.blocking, pacer.rx_in_barrier, pacer.clock_period_s) == (True, True, 0.5)
    wall = WallClock()
    assert pacer.start_frame(1000.0, wall) is True  # sim time is not wall time
    assert wall.elapsed() < 0.5
    barrier = FrameBarrier({0, 1})
    barrier.put(3, 0, "ref0")
    threading.Timer(0.2, barrier.put, (3, 1, "ref1")).start()
    refs, dropped = pacer.answers(barrier, 3)
    assert refs == {0: "ref0", 1: "ref1"} and dropped == []
    assert wall.elapsed() >= 0.2  # it waited for the late answer


def test_realtime_keeps_the_wall_pace_and_takes_what_has_arrived() -> None:
    pacer = world_pacer(RunConfig(clock="realtime"))
    assert (pacer.blocking, pacer.rx_in_barrier, pacer.clock_period_s) == (False, False, 0.0)
    wall = WallClock()
    assert pacer.start_frame(0.2, wall) is True
    assert wall.elapsed() >= 0.2  # slept to frame time
    assert pacer.start_frame(0.1, wall) is False  # that moment passed: an overrun
    barrier = FrameBarrier({0, 1})
    barrier.put(2, 0, "old")
    barrier.put(3, 0, "new")
    refs, dropped = pacer.answers(barrier, 3)
    assert refs == {0: "new"} and dropped == []  # agent 1 has not answered: not awaited


def test_lockstep_relay_ends_at_the_scenarios_last_frame_whenever_the_summary_comes() -> None:
    """CI found it: the agents left (netem's barrier emptied) before netem heard the
    world's summary, so the relay ran one frame past the end (an extra rx per agent and an
    extra netem_stats). The last frame comes from the scenario, not from that race."""
    from emulator.config import from_dict
    from emulator.protocol import Ref, Truth
    from netem.relay import NetemRelay

    sc = from_dict({"run": {"duration_s": 0.4, "hover_s": 0.1},
                             "swarm": {"n": 2}})
    assert sc.run.last_frame == 5
    relay = NetemRelay(sc, "t", "tcp/127.0.0.1:1", threading.Event())
    rx: list[tuple[int, int]] = []
    stats: list[tuple[float, bool]] = []
    relay.publish_rx = lambda k, t, d, live: rx.extend((k, a) for a in sorted(live))
    relay.publish_stats = lambda t, final=False: stats.append((t, final))
    zeros = (0.0, 0.0)
    for k in range(sc.run.last_frame + 1):  # the world's truths, up to its last frame
        relay.frames.put(Truth(k=k, t=k * 0.1, ids=(0, 1), x=zeros, y=(0.0, 6.0), z=zeros,
                               yaw=zeros, vx=zeros, vy=zeros, phase="swarming", alive=(0, 1)))
        if k < sc.run.last_frame:  # the last frame asks no answer
            for a in (0, 1):
                relay.barrier.put(k, a, Ref(k=k, t=k * 0.1, id=a, x=0.0, y=0.0, z=2.5, yaw=0.0,
                                                  state="swarming", neighbours=1, input_age_s=-1.0, invalid=0))
    for a in (0, 1):  # both agents leave after the last frame; no summary heard yet
        relay.barrier.remove(a, "liveliness lost")
    done = threading.Thread(target=relay.pacer.run)
    done.start()
    done.join(5.0)
    if done.is_alive():  # the world's end (truth None) frees it at the latest
        relay.frames.put(None)
        done.join(5.0)
    assert not done.is_alive()
    assert [k for k, a in rx if a == 0] == list(range(sc.run.last_frame + 1))  # rx 0..5
    assert len(rx) == 2 * (sc.run.last_frame + 1)
    # the first with rx 1 (t_1: what fell due by then), then one per whole second; the last
    # one closes the run, published as the final one, at the last rx (not past the end)
    assert stats == [(0.1, False), (0.5, True)]


@pytest.mark.parametrize(("frames", "bundles"), [(6, 6), (1000, 7)])
def test_realtime_relay_sends_every_frames_bundle_even_when_the_summary_comes_with_it(
        frames: int, bundles: int) -> None:
    """CI found it: the world publishes its summary milliseconds after its last frame's
    truth, so a busy relay drained both at once and ended before that frame's bundle went
    out (the odometry had announced it; 600 of the 620 bundles of a 20-UAV run were in the
    log). Now every frame the world ran gets its bundle, stamped no earlier than its start;
    a summary claiming more frames than that gets at most one past the last truth heard."""
    from emulator.config import from_dict
    from emulator.protocol import Summary, Truth
    from netem.relay import NetemRelay

    sc = from_dict({"run": {"duration_s": 10.0, "hover_s": 0.1, "clock": "realtime"},
                    "swarm": {"n": 2}})  # stopped at frame 5 when the summary says 6
    relay = NetemRelay(sc, "t", "tcp/127.0.0.1:1", threading.Event())
    assert isinstance(relay.pacer, RealtimeRelayPacer) and sc.run.last_frame > 7
    rx: list[tuple[int, int, float]] = []
    stats: list[bool] = []
    relay.publish_rx = lambda k, t, d, live: rx.extend((k, a, t) for a in sorted(live))
    relay.publish_stats = lambda t, final=False: stats.append(final)
    zeros = (0.0, 0.0)
    wall = relay.pacer.clock.elapsed()
    for k in range(6):  # all queued at once: the relay is behind, the summary right after
        relay.frames.put(("truth", Truth(k=k, t=k * 0.1, ids=(0, 1), x=zeros, y=(0.0, 6.0),
                                         z=zeros, yaw=zeros, vx=zeros, vy=zeros,
                                         phase="swarming", alive=(0, 1)), wall))
    relay.pacer.on_summary(Summary(t=0.5, wall_s=0.5, frames=frames, lost=(), lost_why=(),
                                   invalid=0, contacts=0, completed=False))
    relay.frames.put(None)
    done = threading.Thread(target=relay.pacer.run)
    done.start()
    done.join(5.0)
    assert not done.is_alive()
    assert [k for k, a, _ in rx if a == 0] == list(range(bundles))
    assert len(rx) == 2 * bundles
    assert all(t >= k * 0.1 - 1e-9 for k, _, t in rx)  # never stamped before its frame
    assert stats == [True]  # the final statistics, after the bundles


def test_the_realtime_relay_sends_no_bundle_past_the_runs_last_frame() -> None:
    """A review (compose, realtime, a loaded machine): the world's summary came late and
    netem went on sending a bundle for every frame its clock passed: rx for frames
    151..156 of a run whose last frame was 150, logged as valid and dropped by every agent
    as "outside the run". Now its last bundle is the run's last frame's."""
    import time

    from emulator.config import from_dict
    from emulator.protocol import Summary, Truth
    from netem.relay import NetemRelay

    sc = from_dict({"run": {"duration_s": 0.4, "hover_s": 0.1, "clock": "realtime"},
                    "swarm": {"n": 2}})
    relay = NetemRelay(sc, "t", "tcp/127.0.0.1:1", threading.Event())
    assert sc.run.last_frame == 5
    rx: list[int] = []
    relay.publish_rx = lambda k, t, d, live: rx.append(k)
    relay.publish_stats = lambda t, final=False: None
    zeros = (0.0, 0.0)
    done = threading.Thread(target=relay.pacer.run)
    done.start()
    for k in range(6):
        relay.frames.put(("truth", Truth(k=k, t=k * 0.1, ids=(0, 1), x=zeros, y=(0.0, 6.0),
                                         z=zeros, yaw=zeros, vx=zeros, vy=zeros,
                                         phase="swarming", alive=(0, 1)),
                          relay.pacer.clock.elapsed()))
        time.sleep(0.1)
    time.sleep(0.8)  # the summary is late: netem's clock runs 8 frames past the end
    relay.pacer.on_summary(Summary(t=0.5, wall_s=0.6, frames=6, lost=(), lost_why=(),
                                   invalid=0, contacts=0, completed=True))
    relay.frames.put(None)
    done.join(5.0)
    assert not done.is_alive()
    assert rx == list(range(6))


def test_the_realtime_relays_clock_keeps_the_truth_that_came_soonest() -> None:
    """The relay's sim clock (realtime) from truths as they arrive. Before, the latest
    truth set it, so a truth that came 15 ms late (the world still publishing, the relay's
    core busy) held the relay's clock 15 ms behind the world's: at 25 UAVs its 2 Hz ticks
    went out 16 ms late at the median, and 1% of the poses missed the receiver's next step
    (latency to use p99 0.124 s > 0.120 s)."""
    clock = TruthClock(window_s=1.0)
    assert clock.at(5.0) == 0.0  # nothing heard yet
    clock.heard(0.0, wall=10.002)  # frame 0, 2 ms after it was published
    assert clock.at(10.05) == pytest.approx(0.048)
    clock.heard(0.1, wall=10.117)  # frame 1, 17 ms late: the first truth is the tighter
    assert clock.at(10.15) == pytest.approx(0.148)
    clock.heard(0.2, wall=10.201)  # frame 2, 1 ms: tighter still
    assert clock.at(10.25) == pytest.approx(0.249)
    # the world fell behind its schedule (frames 80 ms late from frame 3 on): the tighter
    # bounds hold for the window, then the clock follows the world's frames
    for k in range(3, 40):
        clock.heard(0.1 * k, wall=10.0 + 0.1 * k + 0.08)
        # frame 2's bound (heard at 10.201) is in the window up to frame 11 (heard 11.18)
        expected = 0.1 * k + (0.089 if k <= 11 else 0.01)
        assert clock.at(10.0 + 0.1 * k + 0.09) == pytest.approx(expected), k
    assert clock.at(14.0) == pytest.approx(4.0 - 0.08)
    assert TruthClock(1.0).at(0.0) == 0.0
    early = TruthClock(1.0)
    early.heard(0.0, wall=3.0)
    assert early.at(2.5) == 0.0  # never below 0


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.3), st.floats(0.0, 0.05)), min_size=1, max_size=60),
       st.floats(0.05, 2.0), st.floats(0.0, 0.2))
def test_truth_clock_is_the_tightest_bound_of_its_window(
        frames: list[tuple[float, float]], window_s: float, ahead: float) -> None:
    """Against every bound in the window, recomputed: t_j + (u - w_j), its maximum over the
    truths heard within ``window_s`` of the last one (walls only grow; sim times too)."""
    clock = TruthClock(window_s)
    heard: list[tuple[float, float]] = []
    wall, t = 100.0, 0.0
    for step, delay in frames:
        wall, t = wall + step, t + step
        w = max(wall + delay, heard[-1][0] if heard else 0.0)  # arrivals keep their order
        clock.heard(t, w)
        heard.append((w, t))
        u = w + ahead
        bounds = [tj + (u - wj) for wj, tj in heard if wj >= w - window_s]
        assert clock.at(u) == pytest.approx(max(0.0, max(bounds)), abs=1e-12)


_PRIORITY_CHILD = """
import logging, os, sys
logging.basicConfig(level=logging.WARNING, format="%(message)s")
from emulator.proc import raise_priority
if sys.argv[2:] == ["user"]:  # as a user without CAP_SYS_NICE (started as root)
    os.setgid(65534)
    os.setuid(65534)
got = raise_priority(int(sys.argv[1]), logging.getLogger("t"))
# the file is empty where the process is in a cgroup of its own (a container): no autogroup
print(got, os.getpriority(os.PRIO_PROCESS, 0), (open("/proc/self/autogroup").read().split()
                                                or ["none"])[-1])
"""


def _autogroup_nice() -> int | None:
    """This process's autogroup nice; None where it is in no autogroup (the file is empty
    when its cgroup is not the root one, as in a container)."""
    words = open("/proc/self/autogroup").read().split()
    return int(words[-1]) if words else None


def _priority_child(nice: int, *extra: str, **popen: Any) -> tuple[list[int | None], str]:
    import subprocess
    import sys

    from conftest import ROOT
    proc = subprocess.run([sys.executable, "-c", _PRIORITY_CHILD, str(nice), *extra], cwd=ROOT,
                          capture_output=True, text=True, timeout=60, **popen)
    assert proc.returncode == 0, proc.stderr
    return [None if x == "none" else int(x) for x in proc.stdout.split()], proc.stderr


@pytest.mark.skipif(not os.path.exists("/proc/self/autogroup"), reason="no autogroups")
def test_raise_priority_takes_what_the_os_allows_and_says_when_it_cannot() -> None:
    """emulator.proc.raise_priority: the process's nice, and its session's autogroup only
    when it leads its session (as every process `swarmemu run` starts does)."""
    inherited = os.getpriority(os.PRIO_PROCESS, 0)
    mine = _autogroup_nice()
    # 0 asks nothing; it also shows what a new session's autogroup is here: nice 0, or none
    # at all where the kernel shows none (in a container's cgroup)
    got, err = _priority_child(0, start_new_session=True)
    fresh = got[2]
    assert got[:2] == [inherited, inherited] and fresh in (0, None) and err == ""
    from conftest import may_raise_priority
    if not may_raise_priority(-10):
        got, err = _priority_child(-10, start_new_session=True)
        assert got == [inherited, inherited, fresh] and "could not raise" in err
        return
    got, err = _priority_child(-10, start_new_session=True)  # a session leader: both
    assert got == [-10, -10, None if fresh is None else -10] and err == ""
    got, err = _priority_child(-10)  # in our session: its autogroup is ours, left alone
    assert got == [-10, -10, mine] and err == ""
    if os.geteuid() != 0:
        return
    # a user without CAP_SYS_NICE: it keeps its nice, and one warning says why
    got, err = _priority_child(-10, "user", start_new_session=True)
    assert got == [inherited, inherited, fresh]
    assert "could not raise this process's scheduling priority to nice -10" in err


_HEAP_CHILD = """
import gc, weakref
from emulator.proc import settle_heap
class A: pass
kept = A()
a, b = A(), A(); a.o, b.o = b, a; before = weakref.ref(a); del a, b
frozen = settle_heap()
start = [o is kept for o in gc.get_objects()].count(True)
c, d = A(), A(); c.o, d.o = d, c; after = weakref.ref(c); del c, d
young = A()
tracked = [o is young for o in gc.get_objects()].count(True)
collected = gc.collect()
print(frozen, gc.get_freeze_count(), before() is None, start, tracked, after() is None, collected)
"""


def test_settle_heap_collects_the_start_up_garbage_then_freezes_the_rest() -> None:
    """emulator.proc.settle_heap, which every role calls once it is set up (so that a
    swarm's agents do not each walk their whole start-up heap in the same frames): a
    garbage cycle from before is collected, not frozen; what is alive is frozen, out of the
    collector's view; what comes after is collected as usual."""
    import subprocess
    import sys

    from conftest import ROOT
    out = subprocess.run([sys.executable, "-c", _HEAP_CHILD], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    frozen, count, before_gone, start, tracked, after_gone, collected = out.stdout.split()
    assert int(frozen) == int(count) > 1000  # the interpreter's and the modules' objects
    assert before_gone == "True"  # collected before the freeze: nothing leaks into it
    assert int(start) == 0 and int(tracked) == 1  # frozen objects are not scanned; new ones are
    assert after_gone == "True" and int(collected) >= 2  # the collector still runs after
