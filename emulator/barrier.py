"""Lockstep barrier: wait until every live member has answered frame k (docs/architecture.md "Clocks").

Zenoh callbacks only ``put``/``remove``/``input`` under a lock; the stepping thread
``wait``s. A member that dies (liveliness token gone) is removed at once; one that stays
silent for ``timeout_s`` wall seconds (frozen: SIGSTOP keeps its token for the Zenoh
lease) is dropped.

An agent is never blamed for a stall upstream of it: with ``parts`` set, the frozen
timeout of member m for frame k runs only once every input part of frame k has gone out
to m (``input(k, m, part)``: e.g. the world's own odometry and netem's rx bundle), so a
stalled netem pauses the run instead of dropping the agents. And time during which this
process itself was stopped (SIGSTOP, suspend: a gap of more than ``STALL_GAP_S`` between
two looks at the clock) does not count either.
"""

from __future__ import annotations

import threading
from typing import Any

from emulator import clock as _clock

#: a wait never sleeps longer than this between looks at the clock
SLICE_S = 0.25
#: a gap this much longer than asked for between two looks means we were stopped
STALL_GAP_S = 1.0


class StallClock:
    """Monotonic seconds minus the time this process spent stopped (a look at the clock
    that comes more than STALL_GAP_S later than the caller meant to sleep)."""

    def __init__(self) -> None:
        self._last: float | None = None
        self._expect = 0.0
        self.stalled_s = 0.0

    def now(self, then_sleep_s: float = 0.0) -> float:
        """The clock now; ``then_sleep_s``: how long the caller will sleep before the next
        look (anything beyond it plus STALL_GAP_S is counted as a stall)."""
        t = _clock.monotonic()
        if self._last is not None:
            gap = t - self._last - self._expect
            if gap > STALL_GAP_S:
                self.stalled_s += gap
        self._last, self._expect = t, then_sleep_s
        return t - self.stalled_s

    def forget(self) -> None:
        """The caller goes off to do something else (no gap until the next look counts)."""
        self._last = None


class FrameBarrier:
    def __init__(self, members: set[int] | None = None,
                 parts: frozenset[str] | None = None) -> None:
        """``parts``: the inputs of a frame that must have gone out to a member before
        its frozen timeout starts (None: the timeout starts when the wait starts)."""
        self._cond = threading.Condition()
        self.parts = parts
        self._inputs: dict[int, dict[int, set[str]]] = {}
        self._armed: dict[int, dict[int, float]] = {}  # k -> member -> stall-clock time
        self._clock = StallClock()
        self._heard: dict[int, float] = {}  # realtime: member -> last answer or first input
        self._inbox: dict[int, dict[int, Any]] = {}
        self.members: set[int] = set(members or ())
        self.dropped: dict[int, str] = {}
        self._pending_drops: list[tuple[int, str]] = []
        self._latest: dict[int, Any] = {}
        self.aborted = False
        self._waiting_k: int | None = None
        self._abort_after: int | None = None
        self._expect: set[int] | None = None

    def abort(self, after: int | None = None) -> None:
        """End waits now: every wait (``after`` None), or only waits for frames after
        ``after`` (a run that completed: frames up to it will all be answered)."""
        with self._cond:
            self._abort_after = after
            self.aborted = after is None
            self._cond.notify_all()

    def _aborts(self, k: int) -> bool:
        return self.aborted or (self._abort_after is not None and k > self._abort_after)

    def add(self, member: int) -> None:
        with self._cond:
            if member not in self.dropped:
                self.members.add(member)
            self._cond.notify_all()

    def joined(self) -> set[int]:
        """The members now (a copy, safe to read while others join)."""
        with self._cond:
            return set(self.members)

    def remove(self, member: int, why: str) -> None:
        with self._cond:
            if member in self.members:
                self.members.discard(member)
                self.dropped[member] = why
                self._pending_drops.append((member, why))
            self._cond.notify_all()

    def input(self, k: int, member: int, part: str) -> None:
        """Input ``part`` of frame ``k`` has gone out to ``member``."""
        with self._cond:
            if self.parts is None or k in self._inbox and member in self._inbox[k]:
                return
            if self._waiting_k is not None and k < self._waiting_k:
                return
            got = self._inputs.setdefault(k, {}).setdefault(member, set())
            got.add(part)
            if got >= self.parts:
                self._armed.setdefault(k, {}).setdefault(member, self._clock_now())
                self._heard.setdefault(member, self._clock_now())
                self._cond.notify_all()

    def _clock_now(self) -> float:
        # a peek from a callback: stall detection belongs to the waiting thread
        return _clock.monotonic() - self._clock.stalled_s

    def put(self, k: int, member: int, msg: Any) -> None:
        with self._cond:
            self._heard[member] = self._clock_now()
            got = self._inbox.setdefault(k, {})
            got[member] = msg
            self._latest[member] = msg
            # wake the waiter only when its frame is complete: one wake-up per frame
            need = self.members if self._expect is None else self.members & self._expect
            if k == self._waiting_k and need <= got.keys():
                self._cond.notify_all()

    def wait(self, k: int, timeout_s: float, stop: threading.Event | None = None,
             expect: set[int] | None = None
             ) -> tuple[dict[int, Any], list[tuple[int, str]]]:
        """Block until every member has put frame ``k`` (or was dropped). Returns the
        messages of frame k by member and the members dropped since the last call. A
        member is dropped as frozen ``timeout_s`` wall seconds after the later of: the wait
        started, all its ``parts`` of frame k went out; time this process was stopped
        does not count. Returns early (incomplete) once ``stop`` is set.
        ``expect``: wait only for these members this frame (the others are silent by a
        fault: not waited for, not dropped)."""
        with self._cond:
            self._waiting_k = k
            self._expect = expect
            started = self._clock.now(SLICE_S)
            while True:
                got = self._inbox.get(k, {})
                missing = self.members - set(got)
                if expect is not None:
                    missing &= expect
                if not missing or self._aborts(k) or (stop is not None and stop.is_set()):
                    break
                now = self._clock.now(SLICE_S)
                armed = self._armed.get(k, {})
                frozen, next_due = [], None
                for m in missing:
                    if self.parts is not None and m not in armed:
                        continue  # its inputs are not all out: upstream is slow, not m
                    due = max(started, armed.get(m, started)) + timeout_s
                    if due <= now:
                        frozen.append(m)
                    else:
                        next_due = due if next_due is None else min(next_due, due)
                if frozen:
                    for m in sorted(frozen):
                        self.members.discard(m)
                        self.dropped[m] = "frozen"
                        self._pending_drops.append((m, "frozen"))
                    continue
                wait_s = SLICE_S if next_due is None else min(SLICE_S, next_due - now)
                self._cond.wait(max(0.001, wait_s))
            self._waiting_k = None
            self._expect = None
            self._clock.forget()
            return self._collect(k)

    def take(self, k: int, timeout_s: float | None = None, expect: set[int] | None = None
             ) -> tuple[dict[int, Any], list[tuple[int, str]]]:
        """Realtime: whatever has arrived for frames <= k, newest per member, no waiting.
        With ``timeout_s``: a member that had its inputs but answered nothing for that
        long (wall s, minus time this process was stopped) is dropped as frozen.
        ``expect``: the members that answer this frame; the others are silent by a fault
        (never dropped as frozen; their timeout starts afresh when they answer again)."""
        with self._cond:
            now = self._clock.now(SLICE_S)  # called once a frame
            if expect is not None:
                for m in self.members - expect:
                    self._heard.pop(m, None)  # silenced: no inputs, nothing to answer
            if timeout_s is not None:
                for m in sorted(self.members):
                    heard = self._heard.get(m)
                    if heard is not None and now - heard > timeout_s:
                        self.members.discard(m)
                        self.dropped[m] = "frozen"
                        self._pending_drops.append((m, "frozen"))
            return self._collect(k, latest=True)

    def _collect(self, k: int, latest: bool = False) -> tuple[dict[int, Any], list[tuple[int, str]]]:
        if latest:
            msgs = {m: v for m, v in self._latest.items() if m in self.members}
            self._latest.clear()
        else:
            msgs = {m: v for m, v in self._inbox.get(k, {}).items() if m in self.members}
        for box in (self._inbox, self._inputs, self._armed):
            for old in [kk for kk in box if kk <= k]:
                del box[old]
        drops, self._pending_drops = self._pending_drops, []
        return msgs, drops

    def wait_members(self, count: int, timeout_s: float) -> bool:
        """Block until at least ``count`` members joined."""
        deadline = _clock.monotonic() + timeout_s
        with self._cond:
            while len(self.members) < count:
                remaining = deadline - _clock.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True
