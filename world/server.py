"""`swarmemu world`: the only source of truth and, in lockstep, of time.

Per frame k (t = k * frame_s): publish every agent's odometry (and the sensing mode's
detections when due) stamped k, the ground truth and the clock; then take the agents'
references stamped k from the clock mode's pacer (world/pacing.py: lockstep waits for
every live agent, realtime keeps the wall-clock pace and takes the newest). Then
integrate the physics.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from emulator import bus, mission
from emulator.barrier import FrameBarrier
from emulator.clock import WallClock
from emulator.config import Scenario
from emulator.errors import ProcessError, ProtocolError
from emulator.hello import Greeter
from emulator.keys import Keys
from emulator.proc import raise_priority, seed_streams, settle_heap
from emulator.protocol import (Clock, DropCounter, Event, Join, Mission, Odom, Ref, Rx, Summary,
                               Truth, Uvdar)
from sensing import WorldSensor, sensing_mode
from world.detections import detections_by_observer
from world.uvdar_wire import packed_messages
from world.faults import WorldFaults
from world.model import WorldModel
from world.pacing import world_pacer

_LOG = logging.getLogger("swarmemu.world")
#: published with blocking congestion control in every clock mode
RELIABLE = frozenset({"event", "mission", "summary", "truth_last", "clock_last"})
#: wall seconds, at most, the world waits after its summary for the recorder to leave
#: (then the log holds the summary and every frame) before it closes its session, as netem
#: and the agents do (bus.DRAIN_S)
DRAIN_S = bus.DRAIN_S
#: wall seconds the world keeps its session after a must-arrive message that no recorder
#: can acknowledge (no recorder up; the run refused before frame 0): a session closed at
#: once can lose what it queued last
LINGER_S = 0.5


@dataclass
class WorldOptions:
    run_id: str
    connect: str = bus.DEFAULT_ENDPOINT
    wait_roles: tuple[str, ...] = ()


class WorldServer:
    def __init__(self, scenario: Scenario, opts: WorldOptions, stop: threading.Event) -> None:
        self.sc = scenario
        self._digest = scenario.digest()  # agents asking to join must have the same
        self.opts = opts
        self.keys = Keys(opts.run_id)
        self.stop = stop
        self.nice = os.getpriority(os.PRIO_PROCESS, 0)  # what the OS schedules us at
        streams = seed_streams(scenario.run.seed)
        self.model = WorldModel(scenario, streams["world"])
        self.sensing = sensing_mode(scenario)
        self.sensor: WorldSensor | None = self.sensing.world_sensor(
            scenario, self.model.ids, np.random.default_rng(streams["sensor"]))
        self.pacer = world_pacer(scenario.run)
        # an agent's frozen timeout runs only once all its inputs of the frame are out:
        # the world's odometry and, in lockstep with the radio, netem's bundle
        rx_part = self.sensing.uses_radio and self.pacer.rx_in_barrier
        self.barrier = FrameBarrier(parts=frozenset({"odom", "rx"} if rx_part else {"odom"}))
        self.drops = DropCounter(_LOG)
        self.roles_alive: set[str] = set()
        self.recorder_gone = threading.Event()
        #: a role the run waited for (--wait) that left while the frames ran, and when
        #: (sim s): the run stops, not completed (without a launcher nobody else would)
        self.role_left: tuple[str, float] | None = None
        self._session: zenoh.Session | None = None  # while it runs (bus.note_router_lost)
        self._role_timers: dict[str, threading.Timer] = {}
        #: before frame 0: when each awaited role that had come went (monotonic)
        self._gone_before_start: dict[str, float] = {}
        self._looping = False
        self._t = 0.0
        self._assigned: set[int] = set()
        #: ids ``join`` handed out whose token has not come yet (a client that asked and
        #: never came keeps its id: the errors name them)
        self._unclaimed: set[int] = set()
        self._joins_told: set[int] = set()  # agents whose "join" event is out
        self._lock = threading.Lock()
        #: the events a view attached late needs (docs/protocol.md, "Standing events"):
        #: each active fault's start, by (fault id, agent), and each agent's `lost`, as
        #: published (payload, signature)
        self._standing: dict[tuple[Any, int], tuple[bytes, bytes | None]] = {}
        self._standing_lock = threading.Lock()  # its own: faults emit under theirs
        self.lost: dict[int, str] = {}
        self.timeline = mission.plan(scenario.run)
        self._acc = {"publish_s": 0.0, "wait_agents_s": 0.0, "physics_s": 0.0}
        # a live `swarmemu fault` request comes from outside (never signed, like netem
        # set): validated by WorldFaults, a rejected one counted with the malformed ones
        self.faults = WorldFaults(scenario, self.model, self._event, stop,
                                  on_reject=lambda e: self.drops.drop(self.keys.fault_request, e))
        self._silent_before: set[int] = set()
        # realtime: who was asked for an answer at the frame before, the newest frame each
        # agent answered, and the answers the world began a frame's physics without
        self._asked: set[int] = set()
        self._asked_before: set[int] = set()
        self._answered: dict[int, int] = {}
        self.late_answers = 0
        self.answers_due = 0  # the answers those were judged among (agent-frames)

    def _count_late_answers(self, k: int) -> tuple[int, int]:
        """Realtime, at frame k's physics: (late, due). ``due``: the agents asked at frame
        k-1 and alive still; ``late``: those of them whose answer to it, or to a newer
        frame, had not come. The world then holds their previous reference a frame
        longer. Lockstep waits for every answer instead."""
        alive, answered = self.model.alive, self._answered
        due = [a for a in self._asked_before if alive[a]]
        return sum(1 for a in due if answered.get(a, -1) < k - 1), len(due)

    def _timing(self, frames: int) -> dict[str, float]:
        """Mean wall seconds per frame spent publishing inputs (incl. sensing), waiting
        for the agents' answers (their compute + the Zenoh round trips), and in physics."""
        n = max(1, frames)
        return {k.replace("_s", "_per_frame_s"): v / n for k, v in self._acc.items()}

    # --- Zenoh callbacks: decode, hand over, never block ------------------------------------
    def _on_ref(self, sample: zenoh.Sample) -> None:
        msg = bus.decode_sample(sample, Ref, self.drops, owner_in_key=True)
        if msg is not None:
            self.barrier.put(msg.k, msg.id, msg)

    def _on_rx(self, sample: zenoh.Sample) -> None:
        msg = bus.decode_sample(sample, Rx, self.drops, owner_in_key=True)
        if msg is not None:
            self.barrier.input(msg.k, msg.id, "rx")

    def _on_fault_request(self, sample: zenoh.Sample) -> None:
        try:
            text = sample.payload.to_bytes().decode("utf-8")
        except UnicodeDecodeError as e:
            self.drops.drop(str(sample.key_expr), e)
            return
        self.faults.request(text, bus.request_id(sample))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        agent = Keys.agent_id(key)
        if (sample.kind == zenoh.SampleKind.DELETE and self._looping
                and self._session is not None and bus.note_router_lost(self._session)):
            self._router_lost()  # every token goes with the router: nobody left by itself
            return
        if agent is None:
            role = key.rsplit("/", 1)[-1]
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.roles_alive.add(role)
                    self._gone_before_start.pop(role, None)
                    timer = self._role_timers.pop(role, None)
                    if timer is not None:
                        timer.cancel()
                else:
                    self.roles_alive.discard(role)
                    if role == "recorder":
                        self.recorder_gone.set()
                    if not self._looping and role in self.opts.wait_roles:
                        self._gone_before_start.setdefault(role, time.monotonic())
                    if (self._looping and role in self.opts.wait_roles
                            and role not in self._role_timers):
                        # when it went, not when the grace ran out (frames go on meanwhile)
                        timer = threading.Timer(bus.WORLD_LEFT_GRACE_S, self._left,
                                                (role, self._t))
                        timer.daemon = True
                        self._role_timers[role] = timer
                        timer.start()
            return
        if not 0 <= agent < self.sc.swarm.n:
            return
        self.greeter.alive(agent, sample.kind == zenoh.SampleKind.PUT)
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._assigned.add(agent)
                self._unclaimed.discard(agent)
            self.faults.liveliness(agent, put=True)
            self.barrier.add(agent)
        elif not self.faults.liveliness(agent, put=False):  # a fault's victim: ours to judge
            self.barrier.remove(agent, "liveliness lost")

    def _router_lost(self) -> None:
        """The session lost its router mid-run: every remote token went with it, so no role
        and no agent left by itself (a review: the world blamed the recorder, and a lockstep
        world ran on to the end with every agent dropped). The run stops, not completed;
        nothing can reach the log now."""
        with self._lock:
            if self.role_left is not None and self.role_left[0] == "router":
                return
            self.role_left = ("router", self._t)
        _LOG.error("lost the Zenoh router at t=%.1f s sim (every other process's token "
                   "went with it); the run stops, not completed", self._t)
        self.stop.set()

    def _left(self, role: str, t_left: float) -> None:
        """``role``'s token has been gone WORLD_LEFT_GRACE_S while the frames ran: it
        died (a lockstep run would wait for it for ever; a realtime one would go on
        without its radio or its log). The run stops, not completed, and says why."""
        if self._session is not None and bus.note_router_lost(self._session):
            self._router_lost()
            return
        with self._lock:
            if not self._looping or role in self.roles_alive or self.role_left is not None:
                return
            self.role_left = (role, t_left)
        _LOG.error("%s left the run at t=%.1f s sim (its liveliness token went %g s ago); "
                   "the run stops, not completed", role, t_left, bus.WORLD_LEFT_GRACE_S)
        # in the log, before the summary that says "not completed": why, and when it went
        self._event(self._t, "info", -1, f"{role} left the run at t={t_left:.1f} s sim (its "
                    f"liveliness token went); the run stops here, at t={self._t:.1f} s, not "
                    "completed", {"role_left": role, "t_left": t_left})
        self.stop.set()

    def _on_join(self, query: zenoh.Query) -> None:
        try:
            theirs = query.payload.to_string() if query.payload is not None else ""
        except ValueError:  # not UTF-8: no digest (a review: a traceback, and no reply)
            self.drops.drop(self.keys.join, ProtocolError(
                "join: the query's payload is not UTF-8 text (a scenario digest)"))
            query.reply_err(b"join: the payload must be the scenario's digest, as text")
            return
        if theirs and theirs != self._digest:  # no id for an agent that flies another run
            query.reply_err(f"scenario differs: the agent's digest {theirs}, the world's "
                            f"{self._digest}".encode())
            return
        with self._lock:
            free = [i for i in range(self.sc.swarm.n) if i not in self._assigned]
            if not free:
                waiting = sorted(self._unclaimed)
                query.reply_err(("swarm full" + (
                    f": ids {waiting} went to clients whose token has not come (a client "
                    "that asks join and does not come keeps its id)" if waiting else ""))
                    .encode())
                return
            agent = free[0]
            self._assigned.add(agent)
            self._unclaimed.add(agent)
        query.reply(self.keys.join, Join(id=agent, n=self.sc.swarm.n).encode())

    # --- main loop ---------------------------------------------------------------------------
    def run(self) -> int:
        keys = self.keys
        with bus.open_client(self.opts.connect, self.sc.run.connect_timeout_s, self.stop) as session:
            self._session = session
            # greets every agent whose token is not up (emulator/hello.py), all run long:
            # a restarted agent needs it too
            self.greeter = Greeter("world", keys, self.sc.swarm.n,
                                   lambda key: bus.declare_publisher(session, key, False),
                                   self.stop, scenario=self._digest)
            session.declare_subscriber(keys.agents("ref"), self._on_ref)
            if self.barrier.parts and "rx" in self.barrier.parts:
                session.declare_subscriber(keys.agents("rx"), self._on_rx)
            session.liveliness().declare_subscriber(f"{keys.prefix}/alive/**", self._on_alive,
                                                    history=True)
            session.declare_queryable(keys.join, self._on_join)
            session.declare_queryable(keys.events, self._on_standing)
            session.declare_subscriber(keys.fault_request, self._on_fault_request)
            token = session.liveliness().declare_token(keys.alive("world"))
            lock = self.pacer.blocking
            # the run's rare, must-arrive messages block in every clock mode: a realtime
            # world that cannot keep up must not drop its own summary (the launcher and
            # the recorder would call the run failed)
            self.pub = {name: bus.declare_publisher(session, key, lock or name in RELIABLE)
                        for name, key in (
                ("truth", keys.truth), ("clock", keys.clock), ("event", keys.events),
                ("mission", keys.mission), ("summary", keys.summary),
                # the last frame's: its clock carries the run's totals (overruns, late
                # answers), which a realtime drop would leave at the frame before's
                ("truth_last", keys.truth), ("clock_last", keys.clock))}
            self.odom_pub = {i: bus.declare_publisher(session, keys.agent(i, "odom"), lock)
                             for i in self.model.ids}
            self.uvdar_pub = {i: bus.declare_publisher(session, keys.agent(i, "uvdar"), lock)
                              for i in self.model.ids}
            try:
                self.greeter.start()
                settle_heap()
                self._wait_for_swarm()
                if self.stop.is_set():
                    return 130
                with self._lock:
                    self._looping = True
                code = self._loop()
                with self._lock:
                    self._looping = False
                    for timer in self._role_timers.values():
                        timer.cancel()
                self._drain()
            finally:
                self.greeter.close()
                token.undeclare()
        self._session = None
        if self.role_left is not None and self.role_left[0] == "router":
            print(f"swarmemu world: lost its Zenoh router during run {self.opts.run_id} at "
                  f"t={self.role_left[1]:.1f} s sim (every other process's token went with "
                  "it); the run stopped there, not completed", file=sys.stderr, flush=True)
            return 2
        if self.role_left is not None:
            role, t = self.role_left
            print(f"swarmemu world: {role} left run {self.opts.run_id} at t={t:.1f} s sim (its "
                  f"liveliness token went and did not come back within "
                  f"{bus.WORLD_LEFT_GRACE_S:g} s); the run stopped there, not completed",
                  file=sys.stderr, flush=True)
            return 2
        return code

    def _drain(self) -> None:
        """After the summary: wait (at most DRAIN_S) for the recorder to leave, which it
        does once it holds the summary and netem's final statistics. A session closed at
        once can lose what it queued last (netem lost its final statistics so, 1 run in 8
        under load: bus.DRAIN_S), and the world's token stays up for as long as
        the log is being completed; without a recorder in the run there is nothing to
        wait for."""
        with self._lock:
            recording = "recorder" in self.roles_alive
            if self.role_left is not None and self.role_left[0] == "router":
                return  # nothing reaches anyone now (a review: it waited 5 s, and warned)
        if not recording:  # nobody to say the summary is in: let what is queued leave
            self.stop.wait(LINGER_S)
        elif not self.recorder_gone.wait(DRAIN_S):
            _LOG.warning("the recorder did not leave within %g s of the summary (it waits "
                         "for netem's final statistics); ending without it", DRAIN_S)

    def _tell_joins(self, joined: Iterable[int]) -> None:
        """The "join" event (t = 0) of each agent not told yet, in id order, as far as
        every agent before it is among ``joined``: the log has them in id order, as the
        in-process engine writes them, wherever the agents joined."""
        joined = set(joined)
        for i in self.model.ids:
            if i in self._joins_told:
                continue
            if i not in joined:
                return
            self._event(0.0, "join", i, f"agent {i} joined")
            self._joins_told.add(i)

    def _wait_for_swarm(self) -> None:
        clock = WallClock()
        need_roles = set(self.opts.wait_roles)
        while not self.stop.is_set():
            with self._lock:
                roles_ok = need_roles <= self.roles_alive
            if roles_ok:
                # the joins are told while the swarm gathers, in id order, once the roles
                # that log them are up. Told at frame 0, they were N events to N agents at
                # once, and the answers to frames 1-3 came late (docs/decisions.md, "Scale")
                self._tell_joins(self.barrier.joined())
                if self.barrier.wait_members(self.sc.swarm.n, 0.05):
                    self._tell_joins(self.barrier.joined())
                    return
            else:
                self.stop.wait(0.05)
            with self._lock:
                gone = sorted((t, r) for r, t in self._gone_before_start.items()
                              if r not in self.roles_alive)
            if gone and time.monotonic() - gone[0][0] >= bus.WORLD_LEFT_GRACE_S:
                if self._session is not None and bus.note_router_lost(self._session):
                    # every token went with the router: no role left by itself, and
                    # nothing can reach the log (a review: named as the role that went)
                    raise ProcessError(
                        f"lost its Zenoh router before frame 0 of run {self.opts.run_id} "
                        "(every other process's token went with it); the run did not start")
                # it came and went: waiting out run.join_timeout_s for it is no use. The
                # log says so too (the recorder may be up: the event is its last word)
                role = gone[0][1]
                self._event(0.0, "info", -1, f"{role} left the run before frame 0 (its "
                            "liveliness token went); the run does not start",
                            {"role_left": role, "t_left": 0.0})
                self.stop.wait(LINGER_S)  # no recorder can say it has it: let it leave
                raise ProcessError(
                    f"{role} left run {self.opts.run_id} before frame 0 (its liveliness "
                    "token went and did not come back within "
                    f"{bus.WORLD_LEFT_GRACE_S:g} s); the run did not start")
            if clock.elapsed() > self.sc.run.join_timeout_s:
                if self._session is not None and bus.note_router_lost(self._session):
                    raise ProcessError(
                        f"lost its Zenoh router before frame 0 of run {self.opts.run_id} "
                        "(no agent could join); the run did not start")
                with self._lock:
                    missing = sorted(need_roles - self.roles_alive)
                    waiting = sorted(self._unclaimed)
                raise ProcessError(
                    f"world: only {len(self.barrier.members)}/{self.sc.swarm.n} agents"
                    + (f" and not {missing}" if missing else "")
                    + f" joined within run.join_timeout_s={self.sc.run.join_timeout_s} s"
                    + (f" (ids {waiting} were given by join to clients that never declared "
                       "their token)" if waiting else ""))

    def _event(self, t: float, kind: str, agent: int, text: str,
               data: dict[str, Any] | None = None) -> None:
        payload = Event(t=t, kind=kind, id=agent, text=text, data=data or {}).encode()
        self.pub["event"].put(payload)
        self._stand(kind, agent, data or {}, payload)

    def _stand(self, kind: str, agent: int, data: dict[str, Any], payload: bytes) -> None:
        """Keep (or forget) an event among the standing ones :meth:`_on_standing` gives."""
        fid, phase = data.get("fault"), data.get("phase")
        with self._standing_lock:
            if kind == "fault" and isinstance(fid, int) and phase == "start":
                self._standing[(fid, agent)] = (payload,
                                                bus.signer().mac(self.keys.events, payload))
            elif kind == "fault" and isinstance(fid, int) and phase == "end":
                self._standing.pop((fid, agent), None)
            elif kind == "lost" and agent >= 0:
                self._standing[("lost", agent)] = (payload,
                                                   bus.signer().mac(self.keys.events, payload))
            elif kind == "join" and agent >= 0:
                self._standing.pop(("lost", agent), None)

    def _on_standing(self, query: zenoh.Query) -> None:
        """A query on the events key (a dashboard or Foxglove bridge attached mid-run):
        one reply per standing event, the bytes and signature it was published with, in
        the order published."""
        with self._standing_lock:
            standing = list(self._standing.values())
        try:
            for payload, mac in standing:
                if mac is None:
                    query.reply(self.keys.events, payload)
                else:
                    query.reply(self.keys.events, payload, attachment=mac)
        except zenoh.ZError as e:  # the querier left: nothing to answer
            _LOG.debug("standing events not answered: %s", e)

    def _loop(self) -> int:
        sc, model = self.sc, self.model
        frame_s, dt = sc.run.frame_s, sc.run.physics_dt_s
        substeps = round(frame_s / dt)
        last_k = sc.run.last_frame
        pacer = self.pacer
        clock_every = max(1, round(pacer.clock_period_s / frame_s))
        uvdar_every = (max(1, round(1.0 / (self.sensor.rate_hz * frame_s)))
                       if self.sensor is not None else 0)
        wall = WallClock()
        overruns, last_cmd, contacts_seen, k, t = 0, "none", 0, 0, 0.0
        obstacle_seen = 0
        self._tell_joins(model.ids)  # those not told while the swarm gathered
        first_wall = 0.0
        while True:
            t = self._t = k * frame_s
            if not pacer.start_frame(t, wall) and k > 0:
                overruns += 1
            if k == 0:
                first_wall = wall.elapsed()
            cmd = mission.command_at(self.timeline, t)
            if cmd != last_cmd:
                seq = [c for _, c in self.timeline].index(cmd)
                self.pub["mission"].put(Mission(seq=seq, cmd=cmd, at_s=t).encode())
                last_cmd = cmd
            # faults decide who answers this frame (world/faults.py), before its inputs
            silent = self.faults.begin_frame(k, t)
            for agent, why in self.faults.lost.items():
                self.lost.setdefault(agent, why)
            t0 = wall.elapsed()
            # the last frame closes the record (truth, clock) and asks nobody for an answer;
            # so does the frame a stop (SIGINT, SIGTERM) ends on: inputs of a frame nobody
            # will wait for would make agents step the one before without its rx (late)
            self._publish_frame(k, t, cmd, uvdar_every,
                                inputs=k < last_k and not self.stop.is_set(), silent=silent)
            self._acc["publish_s"] += wall.elapsed() - t0
            elapsed = wall.elapsed() - first_wall
            alive = [i for i in model.alive_ids() if i not in silent]
            if k % clock_every == 0 or k >= last_k or self.stop.is_set():
                last = k >= last_k or self.stop.is_set()
                self.pub["clock_last" if last else "clock"].put(Clock(
                    k=k, t=t, mode=sc.run.clock, frame_s=frame_s, wall_s=elapsed,
                    rtf=(t / elapsed) if elapsed > 0 else 0.0, overruns=overruns,
                    expected=sc.swarm.n, alive=len(alive),
                    duration_s=sc.run.hover_s + sc.run.duration_s,
                    late_answers=self.late_answers, answers_due=self.answers_due).encode())
            if k >= last_k or self.stop.is_set():
                break
            t0 = wall.elapsed()
            refs, dropped = pacer.answers(self.barrier, k, self.stop, expect=set(alive))
            t1 = wall.elapsed()
            self._acc["wait_agents_s"] += t1 - t0
            for agent, why in dropped:
                if agent not in self.lost:
                    self.lost[agent] = why
                    model.remove(agent)
                    self._event(t, "lost", agent, f"agent {agent} lost ({why}); dropped from "
                                "the barrier, the run goes on", {"why": why})
            answered = self._answered
            for agent, r in refs.items():
                if r.k > answered.get(agent, -1):
                    answered[agent] = r.k
            if not pacer.blocking and k > 0:
                late, due = self._count_late_answers(k)
                self.late_answers += late
                self.answers_due += due
            for agent in sorted(refs):
                r = refs[agent]
                if model.alive[agent] and agent not in silent:
                    model.set_reference(agent, r.x, r.y, r.z, r.yaw)
            for _ in range(substeps):
                model.step(dt)
            self._acc["physics_s"] += wall.elapsed() - t1
            if model.contacts > contacts_seen:
                self._event(t + frame_s, "collision", -1,
                            f"{model.contacts - contacts_seen} new body contact(s)")
                contacts_seen = model.contacts
            if model.obstacle_contacts > obstacle_seen:
                self._event(t + frame_s, "collision", -1,
                            f"{model.obstacle_contacts - obstacle_seen} new obstacle "
                            "contact(s)", {"obstacle": True})
                obstacle_seen = model.obstacle_contacts
            k += 1
        wall_s = wall.elapsed() - first_wall
        self.faults.refuse_pending(t)
        lost = sorted(self.lost)
        self.pub["summary"].put(Summary(
            t=t, wall_s=wall_s, frames=k + 1, lost=tuple(lost),
            lost_why=tuple(self.lost[i] for i in lost), invalid=self.drops.total,
            contacts=model.contacts, obstacle_contacts=model.obstacle_contacts,
            completed=k >= last_k, timing=self._timing(k),
            nice=self.nice).encode())
        return 130 if self.stop.is_set() and k < last_k else 0

    def _publish_frame(self, k: int, t: float, cmd: str, uvdar_every: int,
                       inputs: bool = True, silent: set[int] | frozenset[int] = frozenset()
                       ) -> None:
        """``silent``: agents that get no inputs this frame (faults)."""
        model = self.model
        alive = model.alive_ids()
        answering = [i for i in alive if i not in silent]
        # with the radio, netem sends one rx bundle per frame (both clock modes): the
        # odometry announces it and the agent steps with both
        rx_bundle = self.sensing.uses_radio
        rx_part = rx_bundle and self.pacer.rx_in_barrier
        uvdar_due = inputs and uvdar_every > 0 and k % uvdar_every == 0
        pos = model.positions()
        vel = model.velocities()
        detections: Mapping[int, Sequence[Mapping[str, Any]]] = {}
        packed: dict[int, bytes] | None = None
        blind = 0
        if self.sensor is not None and alive:
            ids = alive
            xyz = np.column_stack([pos[ids], model.z[ids]])
            arrays = getattr(self.sensor, "observe_arrays", None)  # UvdarSensor's
            if uvdar_due and arrays is None:  # a sensor of the WorldSensor protocol only
                detections = self.faults.detections(
                    k, self.sensor.observe(t, ids, xyz, model.yaw[ids]))
            dead = self.faults.dead_cameras(k) if arrays is not None else {}
            if uvdar_due and arrays is not None:
                det = arrays(t, ids, xyz, model.yaw[ids], dead=dead or None)
                if dead:  # (a coasting track in a dead camera's field only is not shown)
                    detections = self.faults.detections(k, detections_by_observer(det, ids),
                                                        measured=True, dead=dead)
                else:  # the messages straight from the arrays: the same bytes, ~10x less CPU
                    packed = packed_messages(det, ids, k, t)
                    if packed is None:
                        detections = detections_by_observer(det, ids)
            if dead:  # a UvdarSensor: its blind pairs count what the live cameras miss
                blind = self.sensor.blind_pairs(ids, xyz, model.yaw[ids],
                                                self.sc.flocking.d_p_m, dead=dead)
            else:
                blind = self.sensor.blind_pairs(ids, xyz, model.yaw[ids],
                                                self.sc.flocking.d_p_m)
        # truth first: the realtime relay's clock follows it (netem/pacing.py, TruthClock)
        self.pub["truth" if inputs else "truth_last"].put(Truth(
            k=k, t=t, ids=tuple(alive), x=tuple(float(pos[i, 0]) for i in alive),
            y=tuple(float(pos[i, 1]) for i in alive), z=tuple(float(model.z[i]) for i in alive),
            yaw=tuple(float(model.yaw[i]) for i in alive),
            vx=tuple(float(vel[i, 0]) for i in alive), vy=tuple(float(vel[i, 1]) for i in alive),
            phase=mission.PHASE_OF[cmd], alive=tuple(answering), blind_pairs=int(blind)).encode())
        for i in answering if inputs else ():
            o = self.faults.odometry(i, k, model.odometry(i))
            model.note_odometry(i, o)
            # netem bundles rx k for the agents that answered k-1: one back from a
            # fault's silence gets none this frame
            self.odom_pub[i].put(Odom(k=k, t=t, id=i, x=o.x, y=o.y, z=o.z, yaw=o.yaw, vx=o.vx,
                                      vy=o.vy, mission=cmd,
                                      rx=rx_bundle and i not in self._silent_before,
                                      uvdar=uvdar_due).encode())
            self.barrier.input(k, i, "odom")
            if rx_part and i in self._silent_before:
                self.barrier.input(k, i, "rx")  # none is coming: its inputs are all out
            if uvdar_due:
                self.uvdar_pub[i].put(packed[i] if packed is not None else Uvdar(
                    k=k, t=t, id=i, detections=tuple(detections.get(i, ()))).encode())
        self._silent_before = set(silent)
        self._asked_before, self._asked = self._asked, set(answering) if inputs else set()


def main(scenario: Scenario, run_id: str, connect: str, wait_roles: tuple[str, ...],
         stop: threading.Event) -> int:
    if scenario.run.clock == "realtime":  # before any thread starts: they inherit it
        raise_priority(scenario.run.realtime_nice, _LOG)
    server = WorldServer(scenario, WorldOptions(run_id, connect, wait_roles), stop)
    return server.run()
