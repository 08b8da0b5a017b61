"""The only module that reads the wall clock (docs/architecture.md "Clocks").

Simulated time is always passed around explicitly (frame index k, sim seconds t);
this module paces realtime runs and measures wall durations.
"""

from __future__ import annotations

import time


class WallClock:
    """Monotonic wall time since construction, and pacing for realtime mode."""

    def __init__(self) -> None:
        self._t0 = time.perf_counter()

    def elapsed(self) -> float:
        """Wall seconds since the clock started."""
        return time.perf_counter() - self._t0

    def sleep_until(self, wall_s: float) -> bool:
        """Sleep until ``wall_s`` after start; False if that moment already passed (overrun)."""
        delay = wall_s - self.elapsed()
        if delay <= 0:
            return False
        time.sleep(delay)
        return True


def monotonic() -> float:
    return time.monotonic()
