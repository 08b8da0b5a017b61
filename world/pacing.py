"""How the world server's frame loop meets time: one pacer per clock mode (``run.clock``).

The loop in world/server.py is time-agnostic: per frame k it publishes the inputs,
asks its pacer for the agents' answers, and integrates the physics. As in SimPy's
``rt.py`` (real time as a thin wrapper around a time-agnostic ``step()``), the pacer is
the only part that differs between clock modes:

- ``lockstep``: frames run as fast as the slowest agent answers; the answers of frame k
  are awaited (a barrier, with a wall timeout for frozen agents); deterministic.
- ``realtime``: frame k starts at wall time k * frame_s (late frames count as overruns)
  and takes whatever answers have arrived, newest per agent.
"""

from __future__ import annotations

import threading

from collections.abc import Callable
from typing import Any, Protocol

from emulator.barrier import FrameBarrier
from emulator.clock import WallClock
from emulator.config import RunConfig
from emulator.registry import Registry

Answers = tuple[dict[int, Any], list[tuple[int, str]]]


class WorldPacer(Protocol):
    #: Publishers block rather than drop under congestion (every message must arrive).
    blocking: bool
    #: An agent's frozen timeout starts only once netem's rx bundle of the frame is out
    #: too (the world hears the bundles). In both modes netem sends one bundle per frame
    #: and the odometry announces it; in realtime the world does not wait for answers,
    #: so it need not hear the bundles either.
    rx_in_barrier: bool
    #: Sim seconds between clock messages (they feed progress displays).
    clock_period_s: float

    def start_frame(self, t: float, wall: WallClock) -> bool:
        """Called before frame at sim time ``t``; False when it starts late (an overrun)."""
        ...

    def answers(self, barrier: FrameBarrier, k: int,
                stop: threading.Event | None = None, expect: set[int] | None = None
                ) -> Answers:
        """The agents' references for frame k, and the agents dropped meanwhile (an
        agent that had its inputs and stayed silent run.barrier_timeout_s: frozen).
        Returns early once ``stop`` is set. ``expect``: the agents that answer this
        frame (the others are silent by a fault: not waited for, never frozen)."""
        ...


class LockstepPacer:
    blocking = True
    rx_in_barrier = True
    clock_period_s = 0.5  # truth carries every frame's time; the clock only shows progress

    def __init__(self, run: RunConfig) -> None:
        self.timeout_s = run.barrier_timeout_s

    def start_frame(self, t: float, wall: WallClock) -> bool:
        return True

    def answers(self, barrier: FrameBarrier, k: int,
                stop: threading.Event | None = None, expect: set[int] | None = None
                ) -> Answers:
        return barrier.wait(k, self.timeout_s, stop, expect=expect)


class RealtimePacer:
    blocking = False
    rx_in_barrier = False
    clock_period_s = 0.0  # every frame

    def __init__(self, run: RunConfig) -> None:
        self.timeout_s = run.barrier_timeout_s

    def start_frame(self, t: float, wall: WallClock) -> bool:
        return wall.sleep_until(t)

    def answers(self, barrier: FrameBarrier, k: int,
                stop: threading.Event | None = None, expect: set[int] | None = None
                ) -> Answers:
        return barrier.take(k, self.timeout_s, expect=expect)


#: The world's pacer of each clock mode.
WORLD_PACERS: Registry[Callable[[RunConfig], WorldPacer]] = Registry("run.clock")
WORLD_PACERS.register("lockstep", LockstepPacer)
WORLD_PACERS.register("realtime", RealtimePacer)


def world_pacer(run: RunConfig) -> WorldPacer:
    return WORLD_PACERS.get(run.clock)(run)
