"""The launcher's share of fault injection: ``crash``, ``restart``, ``freeze`` (docs/faults.md).

The world decides the frame at which an agent stops answering and announces it in a
``fault`` event; only then does the launcher signal the process (SIGKILL, SIGSTOP,
SIGCONT) -- so in lockstep the moment the OS delivers the signal cannot change the
result. A restart kills the process and starts a new one with the same ``--id`` at
once; the world keeps it out of the swarm (no inputs) until the fault's end frame.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import threading
from collections.abc import Callable
from typing import Any

from emulator.faults import PROCESS_KINDS
from emulator.protocol import Event

_LOG = logging.getLogger("swarmemu.launcher")


class ProcessFaults:
    def __init__(self, children: dict[int, Any], spawn: Callable[[int, int], Any]) -> None:
        """``children``: agent id -> launcher ``Child``; ``spawn(id, incarnation)`` starts
        a new agent process for ``id`` and returns its ``Child``."""
        self.children = children
        self.spawn = spawn
        self.todo: queue.Queue[int] = queue.Queue()
        self.frozen: set[int] = set()
        self.restarts: dict[int, int] = {}
        self.log: list[str] = []
        self._lock = threading.Lock()

    def _signal(self, agent: int, sig: int) -> None:
        child = self.children.get(agent)
        if child is None or child.popen.poll() is not None:
            return
        try:
            os.killpg(child.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def on_event(self, event: Event) -> None:
        """A world event (from a Zenoh callback): act on process faults at once."""
        data = event.data
        if event.kind != "fault" or data.get("kind") not in PROCESS_KINDS or event.id < 0:
            return
        kind, phase, agent = data["kind"], data.get("phase"), event.id
        with self._lock:
            if kind in ("crash", "restart") and phase == "start":
                child = self.children.get(agent)
                if child is not None:
                    child.expected_exit = True
                self._signal(agent, signal.SIGKILL)
                self.log.append(f"t={event.t:.1f}s SIGKILL agent {agent} ({kind})")
                if kind == "restart":
                    self.todo.put(agent)
            elif kind == "freeze" and phase == "start":
                self._signal(agent, signal.SIGSTOP)
                self.frozen.add(agent)
                self.log.append(f"t={event.t:.1f}s SIGSTOP agent {agent}")
            elif kind == "freeze" and phase == "end":
                self._signal(agent, signal.SIGCONT)
                self.frozen.discard(agent)
                self.log.append(f"t={event.t:.1f}s SIGCONT agent {agent}")

    def poll(self) -> None:
        """From the launcher's loop: start the new processes of restarts."""
        while True:
            try:
                agent = self.todo.get_nowait()
            except queue.Empty:
                return
            old = self.children.get(agent)
            if old is not None:
                try:
                    old.popen.wait(timeout=5.0)
                except Exception:  # noqa: BLE001 - a process that ignores SIGKILL: go on
                    _LOG.warning("agent %d did not exit after SIGKILL", agent)
            n = self.restarts.get(agent, 0) + 1
            self.restarts[agent] = n
            self.children[agent] = self.spawn(agent, n)
            self.log.append(f"started agent {agent} again (incarnation {n})")

    def release(self) -> None:
        """Before stopping the swarm: continue frozen processes so they can exit."""
        with self._lock:
            for agent in sorted(self.frozen):
                self._signal(agent, signal.SIGCONT)
            self.frozen.clear()
