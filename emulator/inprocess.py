"""`swarmemu run --engine inprocess`: the whole swarm in one process, no middleware.

The same parts as a distributed run -- :class:`world.server.WorldServer`'s frame loop,
:class:`netem.relay.NetemRelay`'s lockstep steps, one :class:`agent.node.AgentNode` (and
its unchanged :class:`agent.stack.AgentStack`) per UAV, :class:`emulator.recorder.McapRecorder`
and :class:`emulator.report.ReportBuilder` -- exchange the same encoded messages on the same
keys through :class:`LocalBus`, a first-in first-out queue instead of Zenoh. A put is
queued; the world's pacer delivers the queue, in order, before it takes the agents' answers
of a frame, so every part sees its inputs in the order a quiet network gives them. Lockstep
only (the distributed lockstep run is deterministic, so the two give the same
``truth_digest``: tests/test_inprocess.py). Process faults are emulated from the
launcher's plan (emulator.procfaults.ProcessPlan, overlapping faults included): ``crash``
drops the agent's node (its state is gone), ``restart`` gives it a new one at once,
``freeze`` needs nothing (the world sends a silent agent no inputs).
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from agent.node import AgentNode
from emulator.config import Scenario
from emulator.errors import ConfigError, ProtocolError
from emulator.faults import PROCESS_KINDS
from emulator.keys import Keys
from emulator.procfaults import KILL, SPAWN, STOP, ProcessPlan
from emulator.progress import Progress
from emulator.protocol import (
    MESSAGE_TYPES,
    Clock,
    Event,
    Odom,
    Ref,
    Rx,
    Summary,
    Truth,
    Uvdar,
    remember_poses,
)
from emulator.recorder import McapRecorder
from emulator.report import NEEDED, ReportBuilder, write_outputs
from netem.pacing import LockstepRelayPacer
from netem.relay import NetemRelay
from sensing import sensing_mode
from world.pacing import LockstepPacer
from world.server import WorldOptions, WorldServer

Handler = Callable[[str, bytes], None]


class LocalBus:
    """Publish/subscribe by key expression in one process: ``put`` queues the sample,
    :meth:`pump` hands each to every subscriber of its key, in the order put (a callback
    that puts queues behind what is already waiting). Key expressions as Zenoh's: ``*``
    one chunk, ``**`` any number."""

    def __init__(self) -> None:
        self._subs: list[tuple[tuple[str, ...], Handler]] = []
        self._routes: dict[str, list[Handler]] = {}
        self._queue: deque[tuple[str, bytes]] = deque()
        self.samples = 0
        self._current: bytes | None = None  # the sample being handed out ...
        self._decoded: dict[type, Any] = {}  # ... decoded once for all its subscribers

    def subscribe(self, expr: str, handler: Handler) -> None:
        self._subs.append((tuple(expr.split("/")), handler))
        self._routes.clear()

    def publisher(self, key: str) -> _Publisher:
        return _Publisher(self, key)

    def put(self, key: str, payload: bytes) -> None:
        self._queue.append((key, payload))

    def decode(self, cls: Any, payload: bytes) -> Any:
        """``cls.decode(payload)``, once per sample (messages are immutable): every part
        that hears it validates the same bytes, so one validation stands for all."""
        if payload is not self._current:
            self._current, self._decoded = payload, {}
        msg = self._decoded.get(cls)
        if msg is None:
            msg = self._decoded[cls] = cls.decode(payload)
        return msg

    def pump(self) -> None:
        queue = self._queue
        while queue:
            key, payload = queue.popleft()
            route = self._routes.get(key)
            if route is None:
                chunks = tuple(key.split("/"))
                route = self._routes[key] = [h for expr, h in self._subs if _matches(expr, chunks)]
            self.samples += 1
            for handler in route:
                handler(key, payload)


class _Publisher:
    def __init__(self, bus: LocalBus, key: str) -> None:
        self.bus, self.key = bus, key

    def put(self, payload: bytes) -> None:
        self.bus.put(self.key, payload)


def _matches(expr: tuple[str, ...], key: tuple[str, ...]) -> bool:
    if not expr:
        return not key
    if expr[0] == "**":
        return any(_matches(expr[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (expr[0] == "*" or expr[0] == key[0]) and _matches(expr[1:], key[1:])


class _Pacer(LockstepPacer):
    """The world's lockstep pacer, with the other parts stepped in line: netem's rx k
    before frame k, and the queue delivered before the answers are taken."""

    def __init__(self, engine: InProcessEngine) -> None:
        super().__init__(engine.sc.run)
        self.engine = engine

    def start_frame(self, t: float, wall: Any) -> bool:
        self.engine.before_frame(round(t / self.engine.sc.run.frame_s))
        return True

    def answers(self, barrier: Any, k: int, stop: threading.Event | None = None,
                expect: set[int] | None = None) -> Any:
        self.engine.bus.pump()
        return super().answers(barrier, k, stop, expect)


def check(scenario: Scenario, connect: str | None = None, secure: bool = False) -> None:
    """A ConfigError when ``scenario`` (or an option) asks for what this engine has not."""
    if scenario.run.clock != "lockstep":
        raise ConfigError(f"run.clock = {scenario.run.clock!r}: --engine inprocess runs lockstep "
                          "only (a wall-clock pace is what the processes engine is for); "
                          "pass --clock lockstep (it comes last, over the file, SWARMEMU_SET "
                          "and --set) or use --engine processes")
    if connect:
        raise ConfigError("--connect: --engine inprocess uses no router; drop --connect or use "
                          "--engine processes")
    if secure:
        raise ConfigError("--secure: --engine inprocess has no bus to secure; drop --secure (or "
                          "SWARMEMU_SECURE) or use --engine processes")


class InProcessEngine:
    def __init__(self, scenario: Scenario, out_dir: Path, run_id: str,
                 stop: threading.Event, show: str = "quiet", figures: bool = True) -> None:
        check(scenario)
        self.figures = figures
        remember_poses()  # every agent stack here decodes the same broadcasts
        self.sc = scenario
        self.run_id = run_id
        self.keys = keys = Keys(run_id)
        self.stop = stop
        self.bus = bus = LocalBus()
        self.out_dir = out_dir
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "scenario.json").write_text(json.dumps(scenario.to_dict(), indent=2) + "\n")
        # the log and the report first: they hear each sample before what it causes
        self.recorder = McapRecorder(out_dir / "run.mcap", scenario, run_id)
        try:
            self._build(scenario, run_id, show)
        except BaseException:
            self.recorder.finish()  # a readable (empty) log, not a half-written file
            raise

    def _build(self, scenario: Scenario, run_id: str, show: str) -> None:
        keys, bus, stop = self.keys, self.bus, self.stop
        bus.subscribe(keys.all(), self._record)
        self.builder = ReportBuilder(scenario, run_id=run_id)
        self.truths: dict[int, Truth] = {}
        self.world = world = WorldServer(scenario, WorldOptions(run_id), stop)
        world.pacer = _Pacer(self)
        world.pub = {name: bus.publisher(key) for name, key in (
            ("truth", keys.truth), ("clock", keys.clock), ("event", keys.events),
            ("mission", keys.mission), ("summary", keys.summary),
            ("truth_last", keys.truth), ("clock_last", keys.clock))}
        world.odom_pub = {i: bus.publisher(keys.agent(i, "odom")) for i in world.model.ids}
        world.uvdar_pub = {i: bus.publisher(keys.agent(i, "uvdar")) for i in world.model.ids}
        bus.subscribe(keys.agents("ref"), self._world_ref)
        if "rx" in world.barrier.parts:
            bus.subscribe(keys.agents("rx"), self._world_rx)
        self.relay: NetemRelay | None = None
        if sensing_mode(scenario).uses_radio:
            relay = self.relay = NetemRelay(scenario, run_id, "", stop)
            assert isinstance(relay.pacer, LockstepRelayPacer)
            relay.rx_pub = {i: bus.publisher(keys.agent(i, "rx")) for i in range(scenario.swarm.n)}
            relay.stats_pub = relay.final_stats_pub = bus.publisher(keys.netem_stats)
            relay.event_pub = bus.publisher(keys.events)
            bus.subscribe(keys.agents("ref"), self._netem_ref)
            bus.subscribe(keys.agents("odom"), self._netem_odom)
        bus.subscribe(keys.truth, self._truth)
        bus.subscribe(keys.events, self._event)
        bus.subscribe(keys.summary, self._summary)
        self.agents: dict[int, AgentNode] = {}
        self.plan = ProcessPlan()  # what the launcher would signal (emulator/procfaults.py)
        for i in range(scenario.swarm.n):
            self._start_agent(i)
            bus.subscribe(keys.agent(i, "odom"), self._agent_input(i, "_odom", Odom))
            bus.subscribe(keys.agent(i, "rx"), self._agent_input(i, "_rx", Rx))
            bus.subscribe(keys.agent(i, "uvdar"), self._agent_input(i, "_uvdar", Uvdar))
        self.process_log: list[str] = []
        self.progress = Progress(scenario, run_id, show)
        self._events: list[str] = []

    # --- the parts' inputs -------------------------------------------------------------------
    def _record(self, key: str, payload: bytes) -> None:
        type_name = self.keys.message_type(key)
        cls = MESSAGE_TYPES.get(type_name) if type_name is not None else None
        msg = None
        if cls is not None:
            try:
                msg = self.bus.decode(cls, payload)
            except ProtocolError:
                msg = None
        self.recorder.write(key, payload, time.time_ns(), msg=msg)
        if type_name is None:
            return
        self.builder.count(type_name)
        if type_name in NEEDED and msg is not None:
            self.builder.ingest(type_name, msg)
            if isinstance(msg, Event):
                self._events.append(f"t={msg.t:.1f}s {msg.kind}: {msg.text}")
            elif isinstance(msg, Clock):
                self.progress.update(msg, self._events)
                self._events = []

    def _world_ref(self, key: str, payload: bytes) -> None:
        msg = self.bus.decode(Ref, payload)
        self.world.barrier.put(msg.k, msg.id, msg)

    def _world_rx(self, key: str, payload: bytes) -> None:
        msg = self.bus.decode(Rx, payload)
        self.world.barrier.input(msg.k, msg.id, "rx")

    def _netem_ref(self, key: str, payload: bytes) -> None:
        assert self.relay is not None
        self.relay.pacer.on_tx(self.bus.decode(Ref, payload))

    def _netem_odom(self, key: str, payload: bytes) -> None:
        assert self.relay is not None
        msg = self.bus.decode(Odom, payload)
        self.relay.barrier.input(msg.k, msg.id, "odom")

    def _truth(self, key: str, payload: bytes) -> None:
        truth = self.bus.decode(Truth, payload)
        self.truths[truth.k] = truth
        if truth.k == 0 and self.relay is not None:
            self.relay.pacer.frame_zero(truth)

    def _event(self, key: str, payload: bytes) -> None:
        event = self.bus.decode(Event, payload)
        if event.kind == "lost" and event.id >= 0:
            self.plan.lost(event.id)
        if event.kind != "fault":
            return
        if self.relay is not None:
            self.relay.faults.on_event(event.data)
        if event.data.get("kind") in PROCESS_KINDS and event.id >= 0:
            self._process_fault(event)
        node = self.agents.get(event.id)
        if node is not None:
            node.event(event)

    def _summary(self, key: str, payload: bytes) -> None:
        summary = self.bus.decode(Summary, payload)
        if self.relay is not None:
            self.relay.pacer.on_summary(summary)

    def _agent_input(self, i: int, box: str, cls: Any) -> Handler:
        def handler(key: str, payload: bytes) -> None:
            node = self.agents.get(i)
            if node is None:  # crashed: nobody hears it
                return
            try:
                msg = self.bus.decode(cls, payload)
            except ProtocolError as e:
                node.drops.drop(key, e)
                return
            node.store(getattr(node, box), msg, key)
        return handler

    # --- processes ---------------------------------------------------------------------------
    def _start_agent(self, i: int) -> None:
        node = AgentNode(self.sc, self.run_id, "", i, self.stop)
        node.start_local(self.bus.publisher(self.keys.agent(i, "ref")).put)
        self.agents[i] = node
        self.world.faults.liveliness(i, put=True)
        self.world.barrier.add(i)

    def _process_fault(self, event: Event) -> None:
        """What the launcher's signals do to a process (emulator/procfaults.py), here:
        the same plan of actions, from the same events."""
        kind, phase, agent = event.data["kind"], event.data.get("phase", ""), event.id
        for action in self.plan.fault(kind, phase, agent, int(event.data.get("fault", -1))):
            if action == KILL:
                self.agents.pop(agent, None)
                self.process_log.append(f"t={event.t:.1f}s agent {agent} gone ({kind})")
                if not self.world.faults.liveliness(agent, put=False):
                    self.world.barrier.remove(agent, "liveliness lost")
                if self.relay is not None and not self.relay.faults.process_target(agent):
                    self.relay.barrier.remove(agent, "liveliness lost")
            elif action == SPAWN:
                self._start_agent(agent)
                self.process_log.append(f"t={event.t:.1f}s agent {agent} started again")
            else:  # the world gives a silent agent no inputs: nothing to stop or continue
                self.process_log.append(f"t={event.t:.1f}s agent {agent} "
                                        f"{'frozen' if action == STOP else 'continued'}")

    # --- the frame -----------------------------------------------------------------------------
    def before_frame(self, k: int) -> None:
        """Called by the world's pacer before frame k: deliver what is queued, then netem's
        rx k (from the refs and truth of frame k-1)."""
        self.bus.pump()
        relay = self.relay
        if relay is not None and k >= 1 and (k - 1) in self.truths:
            relay.pacer.frame(k, self.truths.pop(k - 1))
        for old in [x for x in self.truths if x < k - 1]:
            del self.truths[old]

    def run(self) -> dict[str, Any]:
        wall0 = time.monotonic()
        self.progress.start()
        try:
            code = self.world._loop()
            self.bus.pump()
            if self.relay is not None:
                self.relay.pacer.finish()
                self.bus.pump()
        finally:
            self.progress.stop()
            self.recorder.finish()
        report = self.builder.result("inprocess")
        report["engine"] = "inprocess"
        report["interrupted"] = code == 130 and self.stop.is_set()
        report["out_dir"] = str(self.out_dir)
        report["router"] = None
        report["engine_wall_s"] = round(time.monotonic() - wall0, 3)
        if self.process_log:
            report["process_faults"] = self.process_log
        write_outputs(report, self.builder, self.out_dir, figures=self.figures)
        return report


def run(scenario: Scenario, out_dir: Path, run_id: str, stop: threading.Event | None = None,
        show: str = "quiet", figures: bool = True) -> dict[str, Any]:
    """One swarm in this process, to the end (or until ``stop``); returns the report.
    ``show``: progress as emulator.progress (auto, bar, lines, quiet); ``figures``: draw
    order.png and trajectories.png."""
    stop = stop or threading.Event()
    return InProcessEngine(scenario, out_dir, run_id, stop, show, figures).run()


