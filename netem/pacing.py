"""How the netem relay meets time: one pacer per clock mode (``run.clock``).

The relay (netem/relay.py) is a Zenoh shell with time-agnostic steps: follow truth's
live agents, apply live changes, step :class:`netem.links.Netem` to a sim time, publish
rx and stats. A pacer (as SimPy's ``rt.py`` wraps a time-agnostic ``step()``) decides
when those steps run and at which sim time; it also receives the relay's inputs:

- ``lockstep``: per world frame k, as soon as every agent alive in truth k-1 has sent
  its ref k-1 (which carries its radio transmissions), feed them to the models at their
  send time, advance the models to t_k with the positions of frame k-1, and publish one
  rx bundle stamped k to every live agent (empty when nothing is due). Deterministic.
- ``realtime``: packets enter the models when they arrive (stamped with the sim time
  then); at each frame's start t_k (by the relay's clock, :class:`TruthClock`) the models
  step to t_k and one rx bundle stamped k, with every delivery due in (t_{k-1}, t_k],
  goes to every live agent (empty when nothing is due), as in lockstep: the world's
  odometry k announces it, and the agent steps frame k with both (:func:`deadline_s`).
  The 1 Hz statistics come mid-frame (:func:`stats_after`).
"""

from __future__ import annotations

import math
import queue
from collections import deque
from typing import TYPE_CHECKING, Any, Protocol

from emulator.clock import WallClock
from emulator.protocol import Ref, Summary, Truth
from emulator.registry import Registry

if TYPE_CHECKING:
    from netem.relay import NetemRelay

#: realtime: the relay's sim clock takes the best of the truths heard over this many
#: frames of wall time (TruthClock)
TRUTH_CLOCK_FRAMES = 10
#: realtime: the 1 Hz statistics are taken this far (a fraction of a frame) into a frame:
#: away from its start, where the bundles go out and every agent steps
STATS_PHASE = 0.5


def stats_after(t: float, frame_s: float) -> float:
    """Realtime: when the 1 Hz statistics after those at ``t`` are due: ``STATS_PHASE``
    into the frame 1 s later. They hold netem's loop ~8 ms at 60 UAVs (~40 ms in a message
    with every link); taken at a frame's start, with its bundles, they made the agents'
    answers late there (docs/decisions.md, "Network")."""
    return (math.floor((t + 1.0) / frame_s + 1e-9) + STATS_PHASE) * frame_s


def deadline_s(due_s: float, frame_s: float) -> float:
    """Realtime: when a delivery due at ``due_s`` goes out: at the start of the first
    frame at or after it, in that frame's bundle. An agent takes its rx only at its step,
    when the frame's odometry comes, so the bundle gives it what a message per due time
    would; it is never early."""
    return math.ceil(due_s / frame_s - 1e-9) * frame_s


class RelayPacer(Protocol):
    #: rx publishers block rather than drop under congestion (every bundle must arrive).
    blocking: bool
    #: The relay measures how late deliveries go out after their due time (relay_late_*).
    reports_lateness: bool

    def on_tx(self, msg: Ref) -> None:
        """A ref carrying an agent's radio transmissions arrived (Zenoh callback)."""
        ...

    def on_truth(self, truth: Truth) -> None:
        """A truth frame arrived (Zenoh callback)."""
        ...

    def on_summary(self, summary: Summary) -> None:
        """The world's summary arrived: the run is over (Zenoh callback)."""
        ...

    def run(self) -> None:
        """The relay's loop, until the run ends or the process is stopped."""
        ...


class LockstepRelayPacer:
    blocking = True
    reports_lateness = False

    def __init__(self, relay: NetemRelay) -> None:
        self.relay = relay
        # the world's last frame: from the scenario, not from the summary's arrival (its
        # agents may leave, emptying the barrier, before the summary is heard)
        self.final_k: int = relay.sc.run.last_frame
        self.next_stats = 0.0  # sim time of the next 1 Hz statistics
        self.last_rx_t = 0.0  # sim time of the last rx bundle: what the statistics cover

    def on_tx(self, msg: Ref) -> None:
        self.relay.barrier.put(msg.k, msg.id, msg)

    def on_truth(self, truth: Truth) -> None:
        self.relay.frames.put(truth)

    def on_summary(self, summary: Summary) -> None:
        if summary.completed:
            # deterministic end: every answer up to the frame before the last is coming
            # (the world had them all); nothing after it will
            self.relay.barrier.abort(after=self.final_k - 1)
        else:
            self.relay.barrier.abort()

    def run(self) -> None:
        """rx k (deliveries due by t_k) goes out as soon as every agent alive in truth k-1
        has sent its ref k-1, with the positions of frame k-1: netem works while the world
        integrates frame k-1, off the critical path. rx 0 is empty. Deterministic."""
        relay = self.relay
        truths: dict[int, Truth] = {}
        k = 0
        ended = False  # the summary came; truths up to the last frame precede it
        while not relay.stop.is_set():
            if k > self.final_k:
                break  # rx of the last frame is out: the run is over
            while k - 1 not in truths and not relay.stop.is_set():
                try:
                    truth = relay.frames.get(timeout=0.5)
                except queue.Empty:
                    if ended:
                        return self.finish()
                    continue
                if truth is None:
                    ended = True
                    if k <= self.final_k:
                        continue
                    return self.finish()
                truths[truth.k] = truth
                if k == 0 and truth.k == 0:
                    break
            if relay.stop.is_set():
                break
            if k == 0:
                self.frame_zero(truths[0])
                k = 1
                continue
            if not self.frame(k, truths.pop(k - 1)):
                break
            k += 1
        self.finish()

    # the frame steps, also driven by the in-process engine (emulator/inprocess.py)
    def frame_zero(self, truth: Truth) -> None:
        """rx 0, empty, once truth 0 is out."""
        relay = self.relay
        live = relay.sync_alive(truth)
        relay.mark_window(truth.t)
        relay.publish_rx(0, 0.0, relay.deliver(0.0, {}), live)

    def frame(self, k: int, prev: Truth) -> bool:
        """rx k from the refs k-1 (waited for) and truth k-1 (``prev``); False when the
        run ended meanwhile."""
        relay = self.relay
        live = relay.sync_alive(prev)
        relay.begin_frame(prev)
        txs, _ = relay.barrier.wait(k - 1, relay.sc.run.barrier_timeout_s, relay.stop,
                                    expect=live)
        if relay.barrier.aborted:
            return False
        relay.mark_window(prev.t)  # before the sends of that frame, when it starts the window
        for agent in sorted(txs):
            if agent in live and relay.faults.may_send(agent, txs[agent].k):
                for payload in txs[agent].payloads:
                    relay.model.send(txs[agent].t, agent, payload)
        positions = {i: (prev.x[j], prev.y[j]) for j, i in enumerate(prev.ids)}
        relay.send_bundle(k, positions, prev, live)
        t_k = self.last_rx_t = k * relay.sc.run.frame_s
        if t_k + 1e-9 >= self.next_stats:
            # stamped with the bundle's time: what fell due by t_k is counted (a review:
            # stamped t_{k-1}, the statistics held deliveries of the frame after)
            relay.publish_stats(t_k)
            self.next_stats = math.floor(t_k + 1e-9) + 1.0  # then on whole seconds
        return True

    def finish(self) -> None:
        """The last statistics, after the run: stamped at its last rx bundle at the latest
        (a run ending between two seconds read a second past its end)."""
        self.relay.publish_stats(min(self.next_stats, self.last_rx_t), final=True)


class TruthClock:
    """The world's sim time as the realtime relay knows it, from truths as they arrive.

    A truth of sim time ``t`` heard at wall ``w`` (the relay's own clock) says that sim
    time at wall ``u`` is at least ``t + (u - w)``: it was published no earlier than its
    frame, and both clocks run at 1x. The later it arrived, the looser that bound. The
    estimate is the tightest bound over the truths of the last ``window_s`` of wall (the
    one that came soonest), so a truth delayed by a busy moment does not set the relay's
    clock back by its delay; the window lets the clock follow a world that fell behind
    its schedule (it then holds the earlier bounds at most ``window_s``). No clock is
    shared between the processes: they may be on different hosts."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._marks: deque[tuple[float, float]] = deque()  # (wall, t - wall), offsets falling

    def heard(self, t: float, wall: float) -> None:
        offset = t - wall
        marks = self._marks
        while marks and marks[-1][1] <= offset:
            marks.pop()  # older and no tighter: never the best again
        marks.append((wall, offset))
        while marks[0][0] < wall - self.window_s:
            marks.popleft()

    def at(self, wall: float) -> float:
        """Sim time at ``wall`` (0 before any truth; never below 0)."""
        return max(0.0, wall + self._marks[0][1]) if self._marks else 0.0


class RealtimeRelayPacer:
    blocking = False
    reports_lateness = True  # netem_stats carry relay_late_* (deliveries behind their due)

    def __init__(self, relay: NetemRelay) -> None:
        self.relay = relay
        self.clock = WallClock()
        self._last_sim = 0.0
        self.truth_clock = TruthClock(TRUTH_CLOCK_FRAMES * relay.sc.run.frame_s)
        self.summary: Summary | None = None  # the world's, once heard

    def on_tx(self, msg: Ref) -> None:  # straight to the loop, stamped with its arrival
        self.relay.frames.put(("tx", msg, self.clock.elapsed()))

    def _next_queued(self) -> Any:
        """The next item already queued, or False."""
        try:
            return self.relay.frames.get_nowait()
        except queue.Empty:
            return False

    def on_truth(self, truth: Truth) -> None:
        self.relay.frames.put(("truth", truth, self.clock.elapsed()))

    def on_summary(self, summary: Summary) -> None:
        self.summary = summary  # before the end is queued (netem.relay)
        self.relay.barrier.abort()

    def run(self) -> None:
        """Packets go on the air when they arrive; at each frame's start the frame's
        bundle goes out (:func:`deadline_s`; a relay that fell behind sends the bundle of
        each frame it missed, in order). Sim time is the world's as the truths tell it
        (:class:`TruthClock`: the soonest-arrived of the last frames' truths, plus the
        wall time since it arrived; realtime runs at 1x). At the end, every frame the
        world ran has had its bundle: the world's summary follows its last frame's start
        by milliseconds, so it can overtake the relay's clock (or reach the loop with
        that frame's truth), and the last frame's odometry announced the bundle too."""
        relay = self.relay
        truth: Truth | None = None
        clock = self.truth_clock
        frame_s = relay.sc.run.frame_s
        next_stats = STATS_PHASE * frame_s
        # statistics are of the run's sim time: none stamped after its last frame (netem's
        # clock runs on until the summary comes)
        end_t = relay.sc.run.last_frame * frame_s
        next_k: int | None = None  # the next bundle's frame (from the first truth heard)
        live: set[int] = set()
        positions: dict[int, tuple[float, float]] = {}

        last_stats_t = 0.0

        def final_t() -> float:
            """The final statistics' time: the next due, but not past the run's end nor
            the last truth heard (a run stopped early ends there), nor before the last."""
            heard = truth.t if truth is not None else 0.0
            return max(last_stats_t, min(next_stats, end_t, heard))

        def sim_at(wall: float) -> float:
            self._last_sim = max(self._last_sim, clock.at(wall))  # steps need monotonic time
            return self._last_sim

        while not relay.stop.is_set():
            now = sim_at(self.clock.elapsed())
            # wake at the next frame's start or the statistics, whichever comes first
            wait_s = 0.05 if next_k is None else min(
                0.05, max(0.0, min(next_k * frame_s, next_stats) - now))
            try:
                item = relay.frames.get(timeout=wait_s) if wait_s > 0 else relay.frames.get_nowait()
            except queue.Empty:
                item = False
            ended = False
            while item is not False:  # drain everything that arrived, in order
                if item is None:  # the run is over: what arrived before it still counts
                    ended = True
                    item = self._next_queued()
                    continue
                kind, msg, wall = item
                if kind == "truth":
                    truth = msg
                    clock.heard(truth.t, wall)
                    relay.mark_window(truth.t)
                    live = relay.sync_alive(truth)
                    positions = {i: (truth.x[j], truth.y[j]) for j, i in enumerate(truth.ids)}
                    relay.begin_frame(truth)
                    if next_k is None:
                        next_k = truth.k
                elif (truth is not None and msg.id in live
                      and relay.faults.may_send(msg.id, msg.k)):
                    # stamped with its arrival even when the loop is behind (a backlog must
                    # not collapse onto one throttle tick); late sends are handled by the
                    # next step, and their lateness shows in relay_late_*
                    t_air = clock.at(wall)
                    tick = relay.model.tick_after(msg.id, msg.t)
                    if (tick is not None and msg.t <= t_air <= msg.t + frame_s
                            and tick > relay.model.now_s + 1e-9):
                        # on the air at its step, as in lockstep, when it came within the
                        # frame and the tick it waits for is still to come: the agent's
                        # answer time is the emulator's, and a tick inside it released the
                        # pose of the step before (a review: 21 of 49 releases 0.2 s
                        # staler than lockstep for a source whose tick came 8 ms after
                        # the steps)
                        t_air = msg.t
                    for payload in msg.payloads:
                        relay.model.send(t_air, msg.id, payload)
                item = self._next_queued()
            if ended:
                last_k = -1 if self.summary is None or truth is None else min(
                    self.summary.frames - 1,  # the world's last frame ...
                    truth.k + 1,  # ... whose truth may come after its summary, no later
                    relay.sc.run.last_frame)
                if next_k is not None and next_k <= last_k:
                    # the world started frame last_k: sim time has reached it
                    now = max(sim_at(self.clock.elapsed()), last_k * frame_s)
                    while next_k <= last_k:
                        relay.send_bundle(next_k, positions, truth, live, out_s=now)
                        next_k += 1
                return relay.publish_stats(final_t(), final=True)
            if truth is None or next_k is None:
                continue
            now = sim_at(self.clock.elapsed())
            # every frame started since the last, none past the run's last frame (a late
            # summary must not make netem deliver frames that never ran)
            while next_k * frame_s <= now + 1e-9 and next_k <= relay.sc.run.last_frame:
                relay.send_bundle(next_k, positions, truth, live, out_s=now)
                next_k += 1
            if now + 1e-9 >= next_stats and next_stats <= end_t + 1e-9:
                last_stats_t = min(now, end_t)
                relay.publish_stats(last_stats_t)
                next_stats = stats_after(now, frame_s)
        relay.publish_stats(final_t(), final=True)


#: The relay's pacer of each clock mode.
RELAY_PACERS: Registry[Any] = Registry("run.clock")
RELAY_PACERS.register("lockstep", LockstepRelayPacer)
RELAY_PACERS.register("realtime", RealtimeRelayPacer)


def relay_pacer(relay: NetemRelay) -> RelayPacer:
    return RELAY_PACERS.get(relay.sc.run.clock)(relay)
