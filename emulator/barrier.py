"""Lockstep barrier: wait until every live member has answered frame k (docs/architecture.md "Clocks").

Zenoh callbacks only ``put``/``remove`` under a lock; the stepping thread ``wait``s.
A member that dies (liveliness token gone) is removed at once; one that stays silent
for ``timeout_s`` wall seconds (frozen: SIGSTOP keeps its token for ~10 s) is dropped.
"""

from __future__ import annotations

import threading
from typing import Any

from emulator import clock as _clock


class FrameBarrier:
    def __init__(self, members: set[int] | None = None) -> None:
        self._cond = threading.Condition()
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

    def remove(self, member: int, why: str) -> None:
        with self._cond:
            if member in self.members:
                self.members.discard(member)
                self.dropped[member] = why
                self._pending_drops.append((member, why))
            self._cond.notify_all()

    def put(self, k: int, member: int, msg: Any) -> None:
        with self._cond:
            got = self._inbox.setdefault(k, {})
            got[member] = msg
            self._latest[member] = msg
            # wake the waiter only when its frame is complete: one wake-up per frame
            need = self.members if self._expect is None else self.members & self._expect
            if k == self._waiting_k and need <= got.keys():
                self._cond.notify_all()

    def wait(self, k: int, timeout_s: float, expect: set[int] | None = None
             ) -> tuple[dict[int, Any], list[tuple[int, str]]]:
        """Block until every member has put frame ``k`` (or was dropped). Returns the
        messages of frame k by member and the members dropped since the last call.
        ``expect``: wait only for these members this frame (the others are silent by a
        fault: not waited for, not dropped)."""
        deadline = _clock.monotonic() + timeout_s  # wall timeout for frozen members only
        with self._cond:
            self._waiting_k = k
            self._expect = expect
            while True:
                got = self._inbox.get(k, {})
                missing = self.members - set(got)
                if expect is not None:
                    missing &= expect
                if not missing or self._aborts(k):
                    break
                remaining = deadline - _clock.monotonic()
                if remaining <= 0:
                    for m in sorted(missing):
                        self.members.discard(m)
                        self.dropped[m] = "frozen"
                        self._pending_drops.append((m, "frozen"))
                    break
                self._cond.wait(remaining)
            self._waiting_k = None
            self._expect = None
            return self._collect(k)

    def take(self, k: int) -> tuple[dict[int, Any], list[tuple[int, str]]]:
        """Realtime: whatever has arrived for frames <= k, newest per member, no waiting."""
        with self._cond:
            return self._collect(k, latest=True)

    def _collect(self, k: int, latest: bool = False) -> tuple[dict[int, Any], list[tuple[int, str]]]:
        if latest:
            msgs = {m: v for m, v in self._latest.items() if m in self.members}
            self._latest.clear()
        else:
            msgs = {m: v for m, v in self._inbox.get(k, {}).items() if m in self.members}
        for old in [kk for kk in self._inbox if kk <= k]:
            del self._inbox[old]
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
