"""Greeting agents before they say they are alive (protocol.Hello, docs/protocol.md "Joining").

Zenoh's liveliness token of an agent can reach the world before that agent's subscriptions
reach the world's (and netem's) publishers: across two routers whose link comes up while
the agents declare, the token was seen, frame 0 went out, and it reached nobody (the
agents never stepped and were dropped as frozen). So an agent declares its token only once
every process that feeds it has reached it on its own keys: the world and netem each run a
:class:`Greeter`, which puts a ``Hello`` on ``agent/<id>/hello`` every ``period_s`` for
every id whose token it does not hold, and the agent waits for them (:class:`Greetings`).
An agent declares that subscription after its input subscriptions, so a hello heard means
its inputs are routed too. Once the token is up the greeting stops: nothing is sent in a
steady run.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from emulator.errors import ProcessError
from emulator.keys import Keys
from emulator.protocol import Hello

_LOG = logging.getLogger(__name__)

#: seconds between two greetings of an agent not (yet) alive
PERIOD_S = 0.1


class Greeter:
    """Greets agents ``0 .. n-1`` whose liveliness token is not up, from a daemon thread.
    ``alive(agent, put)`` feeds it the liveliness samples the process already watches."""

    def __init__(self, role: str, keys: Keys, n: int, declare: Callable[[str], Any],
                 stop: threading.Event, period_s: float = PERIOD_S,
                 scenario: str = "") -> None:
        self.role = role
        self.n = n
        self.period_s = period_s
        self._stop = stop
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._up: set[int] = set()
        self._pubs = {i: declare(keys.hello(i)) for i in range(n)}
        self._msgs = {i: Hello(role=role, id=i, scenario=scenario).encode() for i in range(n)}
        self._thread = threading.Thread(target=self._run, name=f"{role}-greeter", daemon=True)

    def alive(self, agent: int, put: bool) -> None:
        if not 0 <= agent < self.n:
            return
        with self._lock:
            if put:
                self._up.add(agent)
            else:
                self._up.discard(agent)

    def start(self) -> Greeter:
        self._thread.start()
        return self

    def close(self) -> None:
        self._done.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def __enter__(self) -> Greeter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while not (self._done.is_set() or self._stop.is_set()):
            with self._lock:
                due = [i for i in range(self.n) if i not in self._up]
            for i in due:
                try:
                    self._pubs[i].put(self._msgs[i])
                except Exception as e:  # a closing session: the loop ends with it
                    _LOG.debug("%s: hello to agent %d not sent: %s", self.role, i, e)
            self._done.wait(self.period_s)


class Greetings:
    """An agent's side: which of the ``needed`` roles have greeted it."""

    def __init__(self, agent: int, needed: set[str], scenario: str = "") -> None:
        self.agent = agent
        self.needed = frozenset(needed)
        self.scenario = scenario
        self.heard: set[str] = set()
        #: role -> its scenario digest, when it is not this agent's (a host that read
        #: another scenario file, or other --set): the agent refuses the run
        self.mismatch: dict[str, str] = {}
        self._cond = threading.Condition()

    def heard_from(self, msg: Hello) -> None:
        if msg.id != self.agent:
            return
        with self._cond:
            if self.scenario and msg.scenario and msg.scenario != self.scenario:
                self.mismatch[msg.role] = msg.scenario
                self._cond.notify_all()
                return
            self.heard.add(msg.role)
            if self.needed <= self.heard:
                self._cond.notify_all()

    def missing(self) -> list[str]:
        with self._cond:
            return sorted(self.needed - self.heard)

    def wait(self, stop: threading.Event, ended: Callable[[], bool] = lambda: False,
             notice_every_s: float = 10.0) -> bool:
        """Until every needed role has greeted (True), or ``stop`` or ``ended()`` (False: the
        run is over); logs what it still waits for every ``notice_every_s`` (an agent may
        well start before the world)."""
        waited = 0.0
        with self._cond:
            while not self.needed <= self.heard:
                if self.mismatch:
                    role, theirs = sorted(self.mismatch.items())[0]
                    raise ProcessError(
                        f"agent {self.agent}: its scenario (digest {self.scenario}) is not the "
                        f"{role}'s ({theirs}): every process of a run must read the same "
                        "scenario file with the same --set and SWARMEMU_SET; this agent "
                        "does not join")
                if stop.is_set() or ended():
                    return False
                self._cond.wait(0.1)
                waited += 0.1
                if waited >= notice_every_s:
                    waited = 0.0
                    _LOG.warning("agent %d: waiting to hear %s on its keys (is the run up?)",
                                 self.agent, ", ".join(sorted(self.needed - self.heard)))
            return True
