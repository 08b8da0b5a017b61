"""The clock modes' pacers (world/pacing.py, netem/pacing.py): what differs between
lockstep and realtime, with the frame loops themselves time-agnostic."""

from __future__ import annotations

import threading

import pytest

from emulator.barrier import FrameBarrier
from emulator.clock import WallClock
from emulator.config import RunConfig
from emulator.errors import ConfigError
from netem.pacing import RELAY_PACERS, LockstepRelayPacer, RealtimeRelayPacer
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
    assert (pacer.blocking, pacer.rx_bundles, pacer.clock_period_s) == (True, True, 0.5)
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
    assert (pacer.blocking, pacer.rx_bundles, pacer.clock_period_s) == (False, False, 0.0)
    wall = WallClock()
    assert pacer.start_frame(0.2, wall) is True
    assert wall.elapsed() >= 0.2  # slept to frame time
    assert pacer.start_frame(0.1, wall) is False  # that moment passed: an overrun
    barrier = FrameBarrier({0, 1})
    barrier.put(2, 0, "old")
    barrier.put(3, 0, "new")
    refs, dropped = pacer.answers(barrier, 3)
    assert refs == {0: "new"} and dropped == []  # agent 1 has not answered: not awaited
