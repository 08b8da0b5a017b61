"""`swarmemu agent`: one UAV's stack wired to Zenoh (a thin shell around AgentStack).

Inputs are buffered by frame index; frame k is stepped, in the Zenoh callback that
completes it, once its odometry and the rx bundle / UVDAR detections that the odometry
announces have arrived -- or as soon as a newer odometry exists (late inputs are then
stepped without). In lockstep the world
never sends k+1 before every agent answered k, so this is exact; in realtime it keeps
the agent current. Exactly one ref (reference + radio transmissions) is published per
stepped frame.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from typing import Any

import zenoh

from agent.stack import AgentStack
from emulator import bus
from emulator.config import Scenario
from emulator.errors import ProcessError, ProtocolError
from emulator.keys import Keys
from emulator.hello import Greetings
from emulator.proc import settle_heap
from emulator.protocol import DropCounter, Event, Hello, Join, Odom, Pose, Rx, Summary, Uvdar
from sensing import sensing_mode

_LOG = logging.getLogger("swarmemu.agent")
JOIN_QUERY_TIMEOUT_S = 5.0
#: inputs further ahead of the next frame to step than this (sim s) are not plausible
AHEAD_S = 5.0
#: realtime rx bundles are stamped with netem's sim time, up to this much after frame k
RX_SLACK_S = 5.0


def implausible(msg: Odom | Rx | Uvdar, next_k: int | None, sc: Scenario) -> str | None:
    """Why an input (valid on the wire) cannot belong to this run now, or None.

    Its frame must lie within the run (0 .. last frame), its time must be its frame's
    time (rx in realtime: up to RX_SLACK_S later), and once the agent has stepped a frame
    (``next_k`` not None) it must not be more than AHEAD_S ahead of the next one. Late
    inputs are fine (realtime delivers them with the next step)."""
    frame_s = sc.run.frame_s
    last_k = sc.run.last_frame
    if not 0 <= msg.k <= last_k:
        return f"frame {msg.k} is outside the run (0..{last_k})"
    lo = msg.k * frame_s - 1e-6
    hi = lo + 2e-6 + (RX_SLACK_S + frame_s if isinstance(msg, Rx) else 0.0)
    if not lo <= msg.t <= hi:
        return f"t={msg.t} s is not the time of frame {msg.k}"
    if next_k is not None and msg.k > next_k + max(2, round(AHEAD_S / frame_s)):
        return f"frame {msg.k} is too far ahead of frame {next_k}"
    return None


def _tx_times(rx: Rx) -> tuple[float, ...]:
    """rx's on-air times, one per payload (NaN-free; -1 where netem gave none)."""
    if len(rx.tx_s) == len(rx.payloads):
        return rx.tx_s
    return tuple(rx.tx_s[:len(rx.payloads)]) + (-1.0,) * (len(rx.payloads) - len(rx.tx_s))


class _Put:
    def __init__(self, put: Any) -> None:
        self.put = put


class AgentNode:
    def __init__(self, scenario: Scenario, run_id: str, connect: str, agent_id: int | None,
                 stop: threading.Event) -> None:
        self.sc = scenario
        self.keys = Keys(run_id)
        self.connect = connect
        self.agent_id = agent_id
        self.stop = stop
        self.drops = DropCounter(_LOG)
        self._cond = threading.Condition()
        self._odom: dict[int, Odom] = {}
        self._rx: dict[int, Rx] = {}
        self._uvdar: dict[int, Uvdar] = {}
        self._finished = False
        self._world_left = False  # its world died without a summary (bus.watch_world_left)
        self._ready = False  # publishers declared: callbacks may step
        self._k = 0  # next frame to step
        self._stepped = False
        self._event_drops = DropCounter()  # events are judged elsewhere: not ours to count
        self._stack: AgentStack | None = None
        self._ref_pub: Any = None

    def _on_input(self, inputs: dict[str, tuple[dict[int, Any], Any]],
                  sample: zenoh.Sample) -> None:
        """A sample on ``agent/<id>/*``: odometry, rx or UVDAR; the key's other samples
        (``hello``, which has its own subscriber) are not inputs."""
        key = str(sample.key_expr)
        which = inputs.get(key)
        if which is not None:
            self._store(which[0], which[1], sample, key)

    def _store(self, box: dict[int, Any], cls: Any, sample: zenoh.Sample, key: str) -> None:
        msg = bus.decode_sample(sample, cls, self.drops, owner_in_key=True)
        if msg is not None:
            self.store(box, msg, key)

    def store(self, box: dict[int, Any], msg: Any, key: str) -> None:
        """Buffer one decoded input heard on ``key`` and step what it completes."""
        cls = type(msg)
        with self._cond:
            # a signed input is the world's own: one far ahead follows a fault's silence
            # (freeze, gnss dropout), it is not a lie; the window holds without a secret
            ahead_of = self._k if self._stepped and not bus.signer().enabled else None
            why = implausible(msg, ahead_of, self.sc)
            if why is not None:
                self.drops.drop(key, ProtocolError(f"{cls.TYPE}: {why}"))
                return
            if box is self._rx and msg.k in box:  # realtime: several deliveries per frame
                old = box[msg.k]
                msg = Rx(k=msg.k, t=msg.t, id=msg.id, payloads=old.payloads + msg.payloads,
                         tx_s=_tx_times(old) + _tx_times(msg))
            box[msg.k] = msg
            self._step_ready()

    def _on_event(self, sample: zenoh.Sample) -> None:
        """The end of a fault that silenced this agent (freeze, gnss dropout, ...): the
        world's next input is as far ahead as the silence lasted, and it is plausible
        (matters without a run secret; with one, signed inputs skip the ahead window).
        Other events are not this agent's business (not counted: netem and the recorder
        judge the event key)."""
        msg = bus.decode_sample(sample, Event, self._event_drops)
        if msg is not None:
            self.event(msg)

    def event(self, msg: Event) -> None:
        if msg.kind == "fault" and msg.id == self.agent_id and msg.data.get("phase") == "end":
            with self._cond:
                self._stepped = False  # like a late joiner: take the next frame given

    def _on_hello(self, greetings: Greetings, sample: zenoh.Sample) -> None:
        msg = bus.decode_sample(sample, Hello, self.drops, owner_in_key=True)
        if msg is not None:
            greetings.heard_from(msg)

    def _on_summary(self, sample: zenoh.Sample) -> None:
        if bus.decode_sample(sample, Summary, self.drops) is not None:
            with self._cond:
                self._finished = True
                self._cond.notify_all()

    def _join(self, session: zenoh.Session) -> int:
        """Ask the world's join queryable for an id (so compose --scale works)."""
        deadline = time.monotonic() + self.sc.run.join_timeout_s
        while not self.stop.is_set() and time.monotonic() < deadline:
            # a generous query timeout: a world busy starting up (or a loaded machine) may
            # answer late, and an answer that comes after the timeout assigns an id nobody takes
            # the query carries our scenario's digest: the world refuses, and assigns no
            # id, when it is not its own (emulator/hello.py checks agents given --id)
            for reply in session.get(self.keys.join, payload=self.sc.digest(),
                                     timeout=JOIN_QUERY_TIMEOUT_S):
                if reply.ok is not None:
                    try:
                        return Join.decode(reply.ok.payload.to_bytes()).id
                    except Exception as e:
                        self.drops.drop(self.keys.join, e)
                else:
                    why = reply.err.payload.to_string()
                    if why.strip().lower() == "timeout":  # Zenoh's own: ask again
                        continue
                    if why.startswith("scenario differs"):
                        raise ProcessError(f"agent: join refused: {why}: every process of a run "
                                           "must read the same scenario file with the same "
                                           "--set and SWARMEMU_SET")
                    hint = ("" if "token has not come" in why else
                            "; with compose --scale, set SWARM_N to the same count")
                    raise ProcessError(f"agent: join refused: {why} (the world takes swarm.n="
                                       f"{self.sc.swarm.n} agents{hint})")
            self.stop.wait(0.2)
        raise ProcessError(f"agent: no world answered {self.keys.join} within "
                           f"{self.sc.run.join_timeout_s} s")

    def _step_ready(self) -> None:
        """Step every frame whose inputs are complete (or late). Called with the lock held,
        from the Zenoh callback that completed them: no thread hand-off on the frame's
        critical path. Stepping is ~0.1 ms, well within what a callback may take."""
        while self._ready and not self._finished:
            ready = sorted(kk for kk in self._odom if kk >= self._k)
            if not ready:
                return
            kk = ready[0]
            odom = self._odom[kk]
            newer = len(ready) > 1
            complete = ((not odom.rx or kk in self._rx)
                        and (not odom.uvdar or kk in self._uvdar))
            if not (complete or newer):
                return
            # every delivery stamped up to this frame (realtime may bring several)
            rxs = [self._rx[x] for x in sorted(self._rx) if x <= kk]
            payloads = tuple(p for rx in rxs for p in rx.payloads)
            tx_s = tuple(t for rx in rxs for t in _tx_times(rx))
            uv = self._uvdar.get(kk)
            for box in (self._odom, self._rx, self._uvdar):
                for old in [x for x in box if x <= kk]:
                    del box[old]
            stack = self._stack
            every = stack.control_every
            stack.late_steps += not complete
            stack.skipped_steps += sum(1 for x in range(self._k, kk) if x % every == 0)
            self._ref_pub.put(stack.step(odom, payloads, uv, tx_s).encode())
            self._k = kk + 1
            self._stepped = True

    def start_local(self, ref_put: Any) -> None:
        """Step without a session (the in-process engine, emulator/inprocess.py): inputs
        come through :meth:`store`, each ref goes to ``ref_put(bytes)``."""
        assert self.agent_id is not None
        self._stack = AgentStack(self.agent_id, self.sc, drops=self.drops)
        self._ref_pub = _Put(ref_put)
        with self._cond:
            self._ready = True

    def _open(self) -> zenoh.Session:
        """A session as this agent; without --id, the world's join first gives the id (and
        in compose --secure, a join-only identity is swapped for agent K's own)."""
        session = bus.open_client(self.connect, self.sc.run.connect_timeout_s, self.stop)
        if self.agent_id is None:
            try:
                self.agent_id = self._join(session)
            except BaseException:
                session.close()
                raise
            # a replica's id comes from the join order: said, so a container's loss in the
            # report ("agent 2 lost") can be tied to it (a review)
            print(f"swarmemu agent: joined run {self.keys.run} as agent {self.agent_id}",
                  file=sys.stderr, flush=True)
            own = bus.role_config_file(f"agent{self.agent_id}")
            if own is not None:
                session.close()
                session = bus.open_client(self.connect, self.sc.run.connect_timeout_s, self.stop,
                                          config_file=own)
        return session

    def run(self) -> int:
        with self._open() as session:
            aid = self.agent_id
            assert aid is not None
            self._stack = AgentStack(aid, self.sc, drops=self.drops)
            keys = self.keys
            self._ref_pub = bus.declare_publisher(session, keys.agent(aid, "ref"),
                                                  self.sc.run.clock == "lockstep")
            # decoders built now, not by 60 agents at once on the first frame (frames 1-3
            # of a realtime start then went without their answers: docs/decisions.md)
            for cls in (Odom, Rx, Uvdar, Pose, Summary, Event, Hello):
                cls.prepare()
            # one subscriber for the three inputs: one Python thread takes them in the
            # order they arrived, so odometry k+1 never overtakes the UVDAR frame k the
            # world sent before it (a subscriber each gets a thread each, in any order)
            inputs = {keys.agent(aid, "odom"): (self._odom, Odom),
                      keys.agent(aid, "rx"): (self._rx, Rx),
                      keys.agent(aid, "uvdar"): (self._uvdar, Uvdar)}
            session.declare_subscriber(keys.agent_keys(aid), lambda s: self._on_input(inputs, s),
                                       allowed_origin=zenoh.Locality.REMOTE)
            session.declare_subscriber(keys.summary, self._on_summary)
            watcher = bus.watch_world_left(session, keys, self._on_world_left)
            recorder = bus.RecorderWatch(session, keys)
            session.declare_subscriber(keys.events, self._on_event)
            # last: a hello heard on it means the inputs above are routed too (emulator/hello.py)
            greetings = Greetings(aid, {"world", "netem"} if sensing_mode(self.sc).uses_radio
                                  else {"world"}, scenario=self.sc.digest())
            session.declare_subscriber(keys.hello(aid), lambda s: self._on_hello(greetings, s))
            settle_heap()  # before its first input: the start-up heap is never scanned again
            with self._cond:
                self._ready = True
                self._step_ready()
            if not greetings.wait(self.stop, ended=lambda: self._finished):
                return self._end_status(aid)
            token = session.liveliness().declare_token(keys.alive("agent", aid))
            try:
                with self._cond:
                    while not self.stop.is_set() and not self._finished:
                        self._cond.wait(0.5)
            finally:
                token.undeclare()
                watcher.undeclare()
            if self._finished and not self.stop.is_set():
                # its last ref may still be queued: a session closed at once can lose it
                # (netem lost its final statistics so). The recorder leaves once every
                # agent's token has gone and the log is quiet (emulator/recorder.py)
                recorder.wait_gone(bus.DRAIN_S, self.stop)
            recorder.undeclare()
        return self._end_status(aid)

    def _end_status(self, aid: int) -> int:
        if self._world_left:
            print(f"swarmemu agent {aid}: {bus.world_left_text(self.keys.run)}",
                  file=sys.stderr, flush=True)
            return 2
        return 0

    def _on_world_left(self) -> None:
        """Its world died (no launcher to stop this process: compose, several hosts)."""
        with self._cond:
            if not self._finished:
                self._world_left = self._finished = True
                self._cond.notify_all()


def main(scenario: Scenario, run_id: str, connect: str, agent_id: int | None,
         stop: threading.Event) -> int:
    return AgentNode(scenario, run_id, connect, agent_id, stop).run()
