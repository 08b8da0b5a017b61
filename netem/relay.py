"""`swarmemu netem`: relays pose broadcasts between agents through the link models.

Lockstep, per world frame k: as soon as every agent alive in truth k-1 has sent its ref
k-1 (which carries its radio transmissions), feed them to :class:`netem.links.Netem` at
their send time, advance the models to t_k with the positions of frame k-1, and publish
one rx bundle stamped k to every live agent (empty when nothing is due).
Realtime: packets enter the models when they arrive and leave at their wall-clock due
time; rx messages carry only deliveries. Stats go out at 1 Hz sim time.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
from collections import Counter
from typing import Any

import zenoh

from emulator import bus
from emulator.barrier import FrameBarrier
from emulator.clock import WallClock
from emulator.config import NetworkConfig, Scenario
from emulator.errors import ConfigError
from emulator.keys import Keys
from emulator.proc import seed_streams
from emulator.protocol import DropCounter, Event, NetemStats, Ref, Rx, Summary, Truth
from netem.faults import NetemFaults
from netem.geometry import obstacle_blocker
from netem.links import Netem, validate_network

_LOG = logging.getLogger("swarmemu.netem")
COALESCE_S = 0.001  # realtime: deliveries due within 1 ms share one rx message


def parse_assignments(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings (values read as TOML) -> changes for ``Netem.update``."""
    from emulator.config import parse_override

    changes: dict[str, Any] = {}
    for item in items:
        (_, key), value = parse_override(f"network.{item}" if not item.startswith("network.")
                                         else item)
        changes[key] = value
    return changes


class NetemRelay:
    def __init__(self, scenario: Scenario, run_id: str, connect: str,
                 stop: threading.Event) -> None:
        self.sc = scenario
        self.keys = Keys(run_id)
        self.connect = connect
        self.stop = stop
        ids = list(range(scenario.swarm.n))
        self.model = Netem(scenario.network, ids, seed_streams(scenario.run.seed)["netem"],
                           blockers=obstacle_blocker(scenario.world.obstacles))
        self.barrier = FrameBarrier(set(ids))
        self.faults = NetemFaults(scenario, self.model)
        self.drops = DropCounter(_LOG)
        # lockstep: Truth frames; realtime: ("truth" | "tx", message, arrival wall s);
        # None when the run is over
        self.frames: queue.Queue[Any] = queue.Queue()
        self.changes: queue.Queue[tuple[dict[str, Any], str]] = queue.Queue()
        self._last_sim = 0.0
        self.final_k: int | None = None  # lockstep: the world's last frame, once known
        self.realtime = scenario.run.clock == "realtime"
        self.clock = WallClock()
        self.late_hist: Counter[int] = Counter()  # realtime: lateness behind due, 0.1 ms bins

    # --- callbacks ---------------------------------------------------------------------------
    def _on_tx(self, sample: zenoh.Sample) -> None:
        msg = bus.decode_sample(sample, Ref, self.drops, owner_in_key=True)
        if msg is None:
            return
        if self.realtime:  # straight to the loop, stamped with its arrival
            self.frames.put(("tx", msg, self.clock.elapsed()))
        else:
            self.barrier.put(msg.k, msg.id, msg)

    def _on_truth(self, sample: zenoh.Sample) -> None:
        truth = bus.decode_sample(sample, Truth, self.drops)
        if truth is not None:
            self.frames.put(("truth", truth, self.clock.elapsed()) if self.realtime else truth)

    def _on_summary(self, sample: zenoh.Sample) -> None:
        summary = bus.decode_sample(sample, Summary, self.drops)
        if summary is None:
            return
        if summary.completed and not self.realtime:
            # deterministic end: every answer up to the frame before the last is coming
            # (the world had them all); nothing after it will
            self.final_k = summary.frames - 1
            self.barrier.abort(after=self.final_k - 1)
        else:
            self.barrier.abort()
        self.frames.put(None)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        agent = Keys.agent_id(str(sample.key_expr))
        if (agent is not None and sample.kind == zenoh.SampleKind.DELETE
                and not self.faults.process_target(agent)):  # the world's truth says
            self.barrier.remove(agent, "liveliness lost")

    def _on_event(self, sample: zenoh.Sample) -> None:
        event = bus.decode_sample(sample, Event, self.drops)
        if event is not None and event.kind == "fault":
            self.faults.on_event(event.data)

    def _on_set(self, sample: zenoh.Sample) -> None:
        """Live change: a JSON object {key: value} or 'key=value key=value' text."""
        try:
            text = sample.payload.to_string()
            changes = (json.loads(text) if text.lstrip().startswith("{")
                       else parse_assignments(text.split()))
            if not isinstance(changes, dict):
                raise ConfigError("netem set: expected an object of key: value")
        except (ValueError, ConfigError) as e:
            self.drops.drop(str(sample.key_expr), e)
            return
        self.changes.put((changes, text))

    # --- loop --------------------------------------------------------------------------------
    def run(self) -> int:
        keys = self.keys
        with zenoh.open(bus.client_config(self.connect)) as session:
            session.declare_subscriber(keys.agents("ref"), self._on_tx)
            session.declare_subscriber(keys.truth, self._on_truth)
            session.declare_subscriber(keys.summary, self._on_summary)
            session.declare_subscriber(keys.netem_set, self._on_set)
            session.declare_subscriber(keys.events, self._on_event)
            session.liveliness().declare_subscriber(keys.alive_agents(), self._on_alive)
            lock = not self.realtime
            self.rx_pub = {i: bus.declare_publisher(session, keys.agent(i, "rx"), lock)
                           for i in range(self.sc.swarm.n)}
            self.stats_pub = session.declare_publisher(keys.netem_stats)
            self.event_pub = session.declare_publisher(keys.events)
            token = session.liveliness().declare_token(keys.alive("netem"))
            try:
                self._loop()
            finally:
                token.undeclare()
        return 0

    def _apply_changes(self, t: float) -> None:
        while True:
            try:
                changes, text = self.changes.get_nowait()
            except queue.Empty:
                return
            try:
                self.model.update(**changes)
                msg = f"netem set {text.strip()}"
            except ConfigError as e:
                msg = f"netem set rejected: {e}"
            self.event_pub.put(Event(t=t, kind="netem", id=-1, text=msg).encode())

    def _loop(self) -> None:
        if self.sc.run.clock == "lockstep":
            self._loop_lockstep()
        else:
            self._loop_realtime()

    def _sync_alive(self, truth: Truth) -> set[int]:
        """The agents that answer this frame (truth.alive): the others' radios are off
        (crashed, frozen, without odometry); a restarted one comes back."""
        live = set(truth.alive)
        radios = set(self.model.agents) - self.faults.spoofer_ids()
        for gone in sorted(radios - live):
            self.model.remove_agent(gone)
        for back in sorted(live - radios):
            self.model.add_agent(back)
        return live

    def _deliver(self, t: float, positions: dict[int, tuple[float, float]], k: int
                 ) -> dict[int, tuple[list[bytes], list[float]]]:
        """Step the models to t: per receiver, the payloads due and when each went on the
        air, after the radio faults of frame k (netem/faults.py). Realtime: also how late
        (s) each went out after its due time."""
        late = self.late_hist
        due = self.model.step_deliveries(t, positions)
        if self.realtime:
            for d in due:
                late[max(0, round((t - d.due_s) * 1e4))] += 1  # 0.1 ms bins
        return self.faults.deliver(due, t, k)

    def _publish(self, k: int, t: float, deliveries: dict[int, tuple[list[bytes], list[float]]],
                 live: set[int], empty_too: bool) -> None:
        for agent in sorted(live):
            payloads, tx_s = deliveries.get(agent, ((), ()))
            if payloads or empty_too:
                self.rx_pub[agent].put(Rx(k=k, t=t, id=agent, payloads=tuple(payloads),
                                          tx_s=tuple(tx_s)).encode())

    def _loop_lockstep(self) -> None:
        """rx k (deliveries due by t_k) goes out as soon as every agent alive in truth k-1
        has sent its ref k-1, with the positions of frame k-1: netem works while the world
        integrates frame k-1, off the critical path. rx 0 is empty. Deterministic."""
        truths: dict[int, Truth] = {}
        k, next_stats = 0, 0.0
        frame_s = self.sc.run.frame_s
        ended = False  # the summary came; truths up to the last frame precede it
        while not self.stop.is_set():
            if self.final_k is not None and k > self.final_k:
                break  # rx of the last frame is out: the run is over
            while k - 1 not in truths and not self.stop.is_set():
                try:
                    truth = self.frames.get(timeout=0.5)
                except queue.Empty:
                    if ended:
                        return self._publish_stats(next_stats)
                    continue
                if truth is None:
                    ended = True
                    if self.final_k is not None and k <= self.final_k:
                        continue
                    return self._publish_stats(next_stats)
                truths[truth.k] = truth
                if k == 0 and truth.k == 0:
                    break
            if self.stop.is_set():
                break
            if k == 0:
                prev = truths[0]
                live = self._sync_alive(prev)
                self._publish(0, 0.0, self._deliver(0.0, {}, 0), live, empty_too=True)
                k = 1
                continue
            prev = truths.pop(k - 1)
            live = self._sync_alive(prev)
            self._apply_changes(prev.t)
            self.faults.frame(prev)
            txs, _ = self.barrier.wait(k - 1, self.sc.run.barrier_timeout_s, expect=live)
            if self.barrier.aborted or (self.final_k is not None and k > self.final_k):
                break
            for agent in sorted(txs):
                if agent in live and self.faults.may_send(agent, txs[agent].k):
                    for payload in txs[agent].payloads:
                        self.model.send(txs[agent].t, agent, payload)
            t = k * frame_s
            positions = {i: (prev.x[j], prev.y[j]) for j, i in enumerate(prev.ids)}
            self._publish(k, t, self._deliver(t, self.faults.positions(prev, positions), k),
                          live - self.faults.silent(k), empty_too=True)
            if prev.t + 1e-9 >= next_stats:
                self._publish_stats(prev.t)
                next_stats = prev.t + 1.0
            k += 1
        self._publish_stats(next_stats)

    def _loop_realtime(self) -> None:
        """Packets go on the air when they arrive and are delivered at their wall-clock
        due time (a timer on ``Netem.next_event_s``), not on frame ticks. Sim time is the
        latest truth's t plus the wall time since it arrived (realtime runs at 1x)."""
        truth: Truth | None = None
        truth_wall = 0.0
        next_stats = 0.0
        live: set[int] = set()
        positions: dict[int, tuple[float, float]] = {}

        def arrival_sim(wall: float) -> float:
            return max(0.0, truth.t + (wall - truth_wall)) if truth is not None else 0.0

        def sim_at(wall: float) -> float:
            self._last_sim = max(self._last_sim, arrival_sim(wall))  # steps need monotonic time
            return self._last_sim

        while not self.stop.is_set():
            due = self.model.next_event_s()
            now = sim_at(self.clock.elapsed())
            # wake at the due time plus a little slack, so packets due within the same
            # millisecond go out in one rx per receiver instead of one each
            wait_s = 0.05 if due is None else min(0.05, max(0.0, due + COALESCE_S - now))
            try:
                item = self.frames.get(timeout=wait_s) if wait_s > 0 else self.frames.get_nowait()
            except queue.Empty:
                item = False
            while item is not False:  # drain everything that arrived, in order
                if item is None:  # the run is over
                    return self._publish_stats(next_stats)
                kind, msg, wall = item
                if kind == "truth":
                    truth, truth_wall = msg, wall
                    live = self._sync_alive(truth)
                    positions = {i: (truth.x[j], truth.y[j]) for j, i in enumerate(truth.ids)}
                    self._apply_changes(truth.t)
                    self.faults.frame(truth)
                elif (truth is not None and msg.id in live
                      and self.faults.may_send(msg.id, msg.k)):
                    # stamped with its arrival even when the loop is behind (a backlog must
                    # not collapse onto one throttle tick); late sends are handled by the
                    # next step, and their lateness shows in relay_late_*
                    t_air = arrival_sim(wall)
                    for payload in msg.payloads:
                        self.model.send(t_air, msg.id, payload)
                try:
                    item = self.frames.get_nowait()
                except queue.Empty:
                    item = False
            if truth is None:
                continue
            now = sim_at(self.clock.elapsed())
            self._publish(truth.k, now,
                          self._deliver(now, self.faults.positions(truth, positions), truth.k),
                          live, empty_too=False)
            if now + 1e-9 >= next_stats:
                self._publish_stats(now)
                next_stats = now + 1.0
        self._publish_stats(next_stats)

    def _publish_stats(self, t: float) -> None:
        st = self.model.stats()
        totals = dict(st["totals"], invalid_dropped=self.drops.total, **self.faults.counts)
        if self.realtime:
            totals.update(relay_lateness(self.late_hist))
        self.stats_pub.put(NetemStats(t=t, totals=totals, links=st["links"]).encode())


def relay_lateness(hist: Counter[int]) -> dict[str, Any]:
    """relay_late_p50_s / _p99_s / _max_s (how long after its due time a delivery went
    out, 0.1 ms resolution; None before any) and relay_deliveries."""
    n = sum(hist.values())
    out: dict[str, Any] = {"relay_deliveries": n}
    keys = sorted(hist)
    for name, q in (("relay_late_p50_s", 0.50), ("relay_late_p99_s", 0.99)):
        value, seen, rank = None, 0, max(1, math.ceil(q * n))
        for key in keys:
            seen += hist[key]
            if seen >= rank:
                value = round(key * 1e-4, 4)
                break
        out[name] = value
    out["relay_late_max_s"] = round(keys[-1] * 1e-4, 4) if keys else None
    return out


def main(scenario: Scenario, run_id: str, connect: str, stop: threading.Event) -> int:
    return NetemRelay(scenario, run_id, connect, stop).run()


def send_set(connect: str, run_id: str, assignments: list[str]) -> dict[str, Any]:
    """`swarmemu netem set KEY=VALUE ...`: validate locally against the ``[network]``
    schema (as ``--set`` is: key names, types, ranges; ConfigError naming the key), then
    publish to a running swarm. Nothing is sent when a change is invalid."""
    changes = parse_assignments(assignments)
    if not changes:
        raise ConfigError("netem set: expected at least one KEY=VALUE, e.g. loss=0.3")
    validate_network(NetworkConfig(), changes)
    with zenoh.open(bus.client_config(connect)) as session:
        session.put(Keys(run_id).netem_set, json.dumps(changes))
    return changes
