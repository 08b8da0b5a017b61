"""The launcher's share of fault injection: ``crash``, ``restart``, ``freeze`` (docs/faults.md).

The world decides the frame at which an agent stops answering and announces it in a
``fault`` event; only then does the launcher signal the process (SIGKILL, SIGSTOP,
SIGCONT) -- so in lockstep the moment the OS delivers the signal cannot change the
result. A restart kills the process and starts a new one with the same ``--id`` at
once; the world keeps it out of the swarm (no inputs) until the fault's end frame.

Faults on one agent overlap as their union (:class:`ProcessPlan`, pure, shared with the
in-process engine): the process is stopped while any freeze on it lasts (one SIGSTOP,
one SIGCONT at the last freeze's end); a restart that starts while the agent is down
for another one changes nothing (the new process started for the first one waits
until the last restart's end); a crash is final (later faults on the agent do nothing,
no new process is started for it); so is an agent the world counts lost.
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

#: what a process fault's event means for the agent's process
KILL, SPAWN, STOP, CONT = "kill", "spawn", "stop", "cont"


class ProcessPlan:
    """Which process actions (:data:`KILL`, :data:`SPAWN`, :data:`STOP`, :data:`CONT`)
    the world's fault events mean, agent by agent, in the order the world sent them
    (pure: the launcher signals, the in-process engine drops and makes nodes).

    - ``freeze``: STOP when the first active freeze on a running process starts, CONT
      when the last one ends (never while another freeze on it is active). A freeze
      that starts while the agent is down for a restart does not stop the new process
      (it has to come up to rejoin); the world keeps it silent all the same.
    - ``restart``: KILL and SPAWN at the start of the first; one that starts while
      another is active does nothing (the downtime is their union: the world lets the
      agent rejoin at the last one's end).
    - ``crash``, or a ``lost`` event: final; later faults on the agent do nothing.
    """

    def __init__(self) -> None:
        self.crashed: set[int] = set()  # final: crashed, or counted lost by the world
        self.freezes: dict[int, set[int]] = {}  # agent -> active freeze fault ids
        self.restarts: dict[int, set[int]] = {}  # agent -> active restart fault ids
        self.stopped: set[int] = set()  # SIGSTOPped and not continued yet

    def lost(self, agent: int) -> list[str]:
        """The world counts the agent lost: no process is started for it any more (a
        stopped one stays stopped until :meth:`ProcessFaults.release`)."""
        self.crashed.add(agent)
        self.freezes.pop(agent, None)
        self.restarts.pop(agent, None)
        return []

    def fault(self, kind: str, phase: str, agent: int, fault_id: int) -> list[str]:
        """The actions of one fault event (``phase`` start or end) on ``agent``."""
        if agent in self.crashed or kind not in PROCESS_KINDS:
            return []
        if kind == "crash":
            if phase != "start":
                return []
            self.lost(agent)
            self.stopped.discard(agent)
            return [KILL]
        if kind == "restart":
            active = self.restarts.setdefault(agent, set())
            if phase == "end":
                active.discard(fault_id)
                return []
            if phase != "start":
                return []
            first = not active
            active.add(fault_id)
            if not first:  # down already: the new process waits for the last end
                return []
            self.stopped.discard(agent)  # killed; the new process runs
            return [KILL, SPAWN]
        active = self.freezes.setdefault(agent, set())
        if phase == "start":
            active.add(fault_id)
            if agent in self.stopped or self.restarts.get(agent):
                return []
            self.stopped.add(agent)
            return [STOP]
        if phase == "end":
            active.discard(fault_id)
            if not active and agent in self.stopped:
                self.stopped.discard(agent)
                return [CONT]
        return []


class ProcessFaults:
    def __init__(self, children: dict[int, Any], spawn: Callable[[int, int], Any]) -> None:
        """``children``: agent id -> launcher ``Child``; ``spawn(id, incarnation)`` starts
        a new agent process for ``id`` and returns its ``Child``."""
        self.children = children
        self.spawn = spawn
        self.todo: queue.Queue[int] = queue.Queue()
        self.plan = ProcessPlan()
        self.restarts: dict[int, int] = {}
        self.log: list[str] = []
        self._lock = threading.Lock()

    @property
    def frozen(self) -> set[int]:
        """Agents whose process is stopped now."""
        return self.plan.stopped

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
        if event.id < 0:
            return
        with self._lock:
            if event.kind == "lost":
                self.plan.lost(event.id)
                return
            if event.kind != "fault" or data.get("kind") not in PROCESS_KINDS:
                return
            kind, phase, agent = data["kind"], data.get("phase", ""), event.id
            for action in self.plan.fault(kind, phase, agent, int(data.get("fault", -1))):
                if action == KILL:
                    child = self.children.get(agent)
                    if child is not None:
                        child.expected_exit = True
                    self._signal(agent, signal.SIGKILL)
                    self.log.append(f"t={event.t:.1f}s SIGKILL agent {agent} ({kind})")
                elif action == SPAWN:
                    self.todo.put(agent)
                elif action == STOP:
                    self._signal(agent, signal.SIGSTOP)
                    self.log.append(f"t={event.t:.1f}s SIGSTOP agent {agent}")
                elif action == CONT:
                    self._signal(agent, signal.SIGCONT)
                    self.log.append(f"t={event.t:.1f}s SIGCONT agent {agent}")

    def _gone(self, agent: int) -> bool:
        """Wait for the killed process of ``agent`` to exit (SIGKILL again if needed)."""
        old = self.children.get(agent)
        if old is None:
            return True
        for _ in range(2):
            try:
                old.popen.wait(timeout=5.0)
                return True
            except Exception:  # noqa: BLE001 - TimeoutExpired: kill it once more
                with self._lock:
                    self._signal(agent, signal.SIGKILL)
        return old.popen.poll() is not None

    def poll(self) -> None:
        """From the launcher's loop: start the new processes of restarts (never a second
        process for an id whose process still runs, nor one for a crashed agent)."""
        while True:
            try:
                agent = self.todo.get_nowait()
            except queue.Empty:
                return
            if not self._gone(agent):
                _LOG.warning("agent %d did not exit after SIGKILL: not started again", agent)
                self.log.append(f"agent {agent} did not exit: not started again")
                continue
            with self._lock:
                if agent in self.plan.crashed:  # crashed (or lost) meanwhile
                    continue
                n = self.restarts.get(agent, 0) + 1
                self.restarts[agent] = n
                self.children[agent] = self.spawn(agent, n)
                self.log.append(f"started agent {agent} again (incarnation {n})")

    def release(self) -> None:
        """Before stopping the swarm: continue stopped processes so they can exit."""
        with self._lock:
            for agent in sorted(self.plan.stopped):
                self._signal(agent, signal.SIGCONT)
            self.plan.stopped.clear()
