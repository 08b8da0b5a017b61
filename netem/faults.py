"""netem's share of fault injection (docs/faults.md): ``radio``, ``partition``, ``spoof``.

Frame-indexed like the world: a fault is active in netem frame k when the world's
schedule says so (scripted faults from the scenario; live ones from the world's
``fault`` start event, which carries the frame). Pure on top of :class:`netem.links.Netem`:
the relay calls :meth:`NetemFaults.frame` once per frame, asks :meth:`may_send` before
each transmission enters the link models and passes every due delivery through
:meth:`deliver`.

- ``radio mute=tx``: the agent's transmissions never reach the air; ``rx``: nothing is
  delivered to it; ``both``. ``loss``: each copy on a link from or to it is lost with
  that probability (its own random stream); ``delay_s``: each such copy arrives that
  much later.
- ``partition``: ``network.partitions`` is replaced by the fault's groups while it is
  active; at its end the base partitions come back: the scenario's, or the last ones a
  live ``netem set partitions=...`` gave (:meth:`NetemFaults.set_partitions`: one given
  while a partition fault is in force waits for its end).
- ``spoof``: a rogue radio (netem agent id ``n + j``, j = 0, 1, ... in order of first
  use) sits at the target's true position plus ``offset_m`` and broadcasts, at
  ``rate_hz``, well-formed poses that claim to come from the target (``src`` = the
  target's id) at that position with the target's true heading. They go through every
  link model (throttle, range, loss, delay) like any radio's, so above
  ``network.rate_hz`` only that many a second go on the air (``spoofed_offered`` counts
  the poses, ``spoofed_sent`` those released); what it hears is dropped.
"""

from __future__ import annotations

import heapq
import queue
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from emulator.config import Scenario
from emulator.faults import (PROCESS_KINDS, Fault, Partition, Radio, Schedule, Spoof,
                             kinds_with, spec_from_event)
from emulator.protocol import Pose, Truth
from netem.links import Delivery, Netem


class NetemFaults:
    def __init__(self, scenario: Scenario, model: Netem) -> None:
        self.sc = scenario
        self.model = model
        self.n = scenario.swarm.n
        self.frame_s = scenario.run.frame_s
        self.schedule = Schedule(self.frame_s, list(scenario.faults))
        self.rng = np.random.default_rng(np.random.SeedSequence([scenario.run.seed, 0xFA17,
                                                                 0x4E7]))
        self.live: queue.Queue[Fault] = queue.Queue()
        # kinds added as plugins that act on deliveries (emulator.faults.Fault hooks)
        self._delivery_kinds = kinds_with("netem_delivery")
        # the partitions in force when no partition fault is: the scenario's, until a live
        # `netem set partitions=...` replaces them (set_partitions)
        self._scenario_partitions = [list(g) for g in scenario.network.partitions]
        self._base_partitions = [list(g) for g in scenario.network.partitions]
        self._base_set_s: float | None = None  # sim time of the live set that gave them
        self._partition: int | None = None  # fault id of the partition in force
        #: (t, text, data) -> a netem event (the relay publishes it); None: not told
        self.note: Callable[[float, str, dict[str, Any]], None] | None = None
        self._spoofers: dict[tuple[int, int], int] = {}  # (fault id, target) -> radio id
        self._spoof_next: dict[tuple[int, int], float] = {}
        self._spoof_seq: dict[tuple[int, int], int] = {}
        # copies a delay holds back
        self._held: list[tuple[float, int, Delivery]] = []  # (due, order, copy)
        self._order = 0
        self.k = 0
        self._process_targets = {a for f in self.schedule.faults if f.KIND in PROCESS_KINDS
                                 for a in f.targets}
        # spoofed_offered: the poses the spoofers handed their radios (rate_hz); what went
        # on the air of them (spoofed_sent) is their radios' throttle's to say (totals)
        self.counts = {"fault_muted_tx": 0, "fault_muted_rx": 0, "fault_lost": 0,
                       "fault_delayed": 0, "spoofed_offered": 0}
        # the radio faults active in a frame, and per agent, kept for the frame (a frame
        # asks for each of its ~2 000 deliveries at 100 UAVs); keyed by the number of
        # faults too, as a live fault may join the schedule
        self._radio_key: tuple[int, int] | None = None
        self._radio_now: list[Radio] = []
        self._radio_of: dict[int, list[Radio]] = {}

    # --- membership ------------------------------------------------------------------------
    def on_event(self, data: Mapping[str, Any]) -> None:
        """A world ``fault`` event: live faults become known here (scripted ones are in
        the scenario already)."""
        if data.get("phase") == "start" and data.get("live"):
            try:
                spec = spec_from_event(data)
            except (KeyError, TypeError, ValueError):
                return
            if spec.KIND in PROCESS_KINDS:
                self._process_targets.update(spec.targets)
            self.live.put(spec)

    def process_target(self, agent: int) -> bool:
        """The agent's process is killed or stopped by a fault: its liveliness is not
        news (the world's truth says when it answers)."""
        return agent in self._process_targets

    def silent(self, k: int) -> set[int]:
        """Agents that get no inputs in frame ``k`` (the world's rule, world/faults.py):
        crashed, restarting, frozen, without odometry, by any active fault (overlapping
        ones: their union, as the world's). Their rx k is not sent (a hung or dead
        process hears nothing), so nothing from before the silence waits in an agent's
        inbox for its first frame back."""
        out: set[int] = set()
        for f in self.schedule.faults:
            start, end = f.start_k(self.frame_s), f.end_k(self.frame_s)
            if f.KIND == "crash" and k >= start:
                out.update(f.targets)
            elif (f.KIND in ("restart", "freeze") or getattr(f, "dropout", False)) and \
                    start <= k and (end is None or k < end):
                out.update(f.targets)
        return out

    @property
    def base_partitions(self) -> list[list[int]]:
        """The partitions in force when no partition fault is (the scenario's, or the
        last live set's)."""
        return self._base_partitions

    def set_partitions(self, groups: Sequence[Sequence[int]], t: float) -> Fault | None:
        """A live ``netem set partitions=...`` (validated) at sim time ``t``: the new base
        partitions. With no partition fault in force they apply at once; else the fault
        keeps its groups to its end (a review: the set lifted a fault the report said held
        to its end, and a set before a fault was undone at its end, silently) and the
        base comes back then. Returns the partition fault that holds them back, or None."""
        self._base_partitions = [list(g) for g in groups]
        self._base_set_s = t
        held = next((f for f in self.schedule.faults if f.fault_id == self._partition), None)
        if held is None:
            self.model.update(partitions=self._base_partitions)
        return held

    def spoofer_ids(self) -> set[int]:
        return set(self._spoofers.values())

    def totals(self, sources: Mapping[str, Mapping[str, Any]]) -> dict[str, int]:
        """The fault counters for netem's totals; ``sources``: the model's per-source
        statistics (``Netem.stats()["sources"]``). ``spoofed_sent`` is what the rogue
        radios put on the air: their throttle's ``released`` (a review: it counted the
        poses offered, 20 for 4 s at 5 Hz, when network.rate_hz = 2 let 8 out)."""
        sent = sum(int(sources.get(str(radio), {}).get("released", 0))
                   for radio in set(self._spoofers.values()))
        return {**self.counts, "spoofed_sent": sent}

    # --- per frame -------------------------------------------------------------------------
    def frame(self, truth: Truth) -> None:
        """Start/stop what netem faults do at the frame of ``truth`` (its k and t)."""
        k, t = truth.k, truth.t
        self.k = k
        self._take_live()
        # overlapping partitions: the one started last is in force (a tie: the later one)
        parts = sorted(self.schedule.active(k, ("partition",)),
                       key=lambda f: (f.start_k(self.frame_s), f.fault_id))
        want = parts[-1].fault_id if parts else None
        if want != self._partition:
            groups = ([list(g) for g in parts[-1].groups] if parts and isinstance(
                parts[-1], Partition) else self._base_partitions)
            self.model.update(partitions=groups)
            ended, self._partition = self._partition, want
            if (want is None and ended is not None and self.note is not None
                    and self._base_partitions != self._scenario_partitions):
                # the base a live set gave comes back, not the scenario's: say so (the
                # world's end event says only that the fault ended)
                self.note(t, f"netem partitions: partition fault {ended} ended; back to "
                          f"{self._base_partitions} (set live at t={self._base_set_s:g} s), "
                          f"not the scenario's {self._scenario_partitions}",
                          {"partitions": self._base_partitions, "set_s": self._base_set_s,
                           "after_fault": ended})
        active = {(f.fault_id, a): f for f in self.schedule.active(k, ("spoof",))
                  for a in f.targets}
        for key in [key for key in self._spoofers if key not in active]:
            self.model.remove_agent(self._spoofers[key])
        for key, f in sorted(active.items()):
            assert isinstance(f, Spoof)
            target = key[1]
            if target not in truth.ids:
                continue
            if key not in self._spoofers:
                self._spoofers[key] = self.n + len(self._spoofers)
                self._spoof_next[key] = t
                self._spoof_seq[key] = 0
            # a sender only (what it would hear is nobody's), in its target's group
            self.model.add_agent(self._spoofers[key], receives=False, group_as=target)
            if t + 1e-9 >= self._spoof_next[key]:
                j = truth.ids.index(target)
                pose = Pose(src=target, seq=self._spoof_seq[key], t=t,
                            x=truth.x[j] + f.offset_m[0], y=truth.y[j] + f.offset_m[1],
                            z=truth.z[j], yaw=truth.yaw[j])
                self._spoof_seq[key] += 1
                self._spoof_next[key] += 1.0 / f.rate_hz
                self.model.send(t, self._spoofers[key], pose.encode())
                self.counts["spoofed_offered"] += 1

    def positions(self, truth: Truth, positions: dict[int, tuple[float, float]]
                  ) -> dict[int, tuple[float, float]]:
        """Ground-truth positions plus those of the active spoofers (where they claim)."""
        out = dict(positions)
        for (fid, target), radio in self._spoofers.items():
            f = next(f for f in self.schedule.faults if f.fault_id == fid)
            if target in truth.ids and isinstance(f, Spoof):
                j = truth.ids.index(target)
                out[radio] = (truth.x[j] + f.offset_m[0], truth.y[j] + f.offset_m[1])
        return out

    def _radio_faults(self, k: int) -> list[Radio]:
        """The radio faults active in frame ``k``, in schedule order."""
        key = (k, len(self.schedule.faults))
        if key != self._radio_key:
            self._radio_key = key
            self._radio_now = [f for f in self.schedule.active(k, ("radio",))
                               if isinstance(f, Radio)]
            self._radio_of = {}
        return self._radio_now

    def _radio(self, agent: int, k: int) -> list[Radio]:
        """The radio faults on ``agent`` in frame ``k``, in schedule order (not to mutate)."""
        now = self._radio_faults(k)
        if not now:
            return now
        mine = self._radio_of.get(agent)
        if mine is None:
            mine = self._radio_of[agent] = [f for f in now if agent in f.targets]
        return mine

    def _plugin_deliveries(self, deliveries: Sequence[Delivery], t: float, k: int
                           ) -> list[Delivery]:
        """What the active faults of plugin kinds (:meth:`Fault.netem_delivery`) leave of
        ``deliveries``: dropped ones counted as ``fault_lost``, delayed ones held (counted
        as ``fault_delayed``) and delivered when due, as a radio fault's."""
        active = self.schedule.active(k, self._delivery_kinds)
        if not active:
            return list(deliveries)
        kept = []
        for d in deliveries:
            extra: float | None = 0.0
            for f in active:
                if f.TARGETED and d.src not in f.targets and d.dst not in f.targets:
                    continue
                more = f.netem_delivery(d.src, d.dst, self.rng)
                if more is None:
                    extra = None
                    break
                extra += max(0.0, float(more))
            if extra is None:
                self.counts["fault_lost"] += 1
                self.model.lost_after(d)
            elif extra > 0:
                self.counts["fault_delayed"] += 1
                self.model.held_after(d)
                heapq.heappush(self._held, (t + extra, self._order, d))
                self._order += 1
            else:
                kept.append(d)
        return kept

    def _take_live(self) -> None:
        """Live faults the world announced, into the schedule."""
        while True:
            try:
                spec = self.live.get_nowait()
            except queue.Empty:
                break
            if all(f.fault_id != spec.fault_id for f in self.schedule.faults):
                self.schedule.add(spec)

    def may_send(self, agent: int, k: int) -> bool:
        """False when the agent's transmitter is muted in frame ``k`` (the frame its ref
        answers)."""
        if not self.live.empty():
            # the world's start event comes before the frame's odometry, so before the
            # ref it answers; the truth of that frame may not (realtime drops a truth under
            # load): a review saw a live mute=tx let frame k's pose through
            self._take_live()
        if any(f.mute in ("tx", "both") for f in self._radio(agent, k)):
            self.counts["fault_muted_tx"] += 1
            return False
        return True

    def deliver(self, deliveries: Sequence[Delivery], t: float, k: int,
                to: set[int] | None = None) -> dict[int, tuple[list[bytes], list[float]]]:
        """Deliveries due by ``t`` (for the rx of frame ``k``) after the radio faults,
        per receiver in delivery order (delayed copies join when due): (payloads, the
        time each went on the air). ``to``: the receivers the bundle goes to (None: all);
        a copy for another (silent in frame k: frozen, restarting) is lost on its link,
        not counted delivered (a review)."""
        out: dict[int, tuple[list[bytes], list[float]]] = {}
        if self._delivery_kinds:
            deliveries = self._plugin_deliveries(deliveries, t, k)

        def put(d: Delivery) -> None:
            if to is not None and d.dst not in to:
                self.model.lost_after(d)
                return
            payloads, times = out.setdefault(d.dst, ([], []))
            payloads.append(d.payload)
            times.append(d.release_s)

        if not self._radio_faults(k):  # no radio fault in this frame: every copy as it came
            for d in deliveries:  # (none is to a spoofer: its radio only sends)
                put(d)
        for d in deliveries if self._radio_faults(k) else ():
            src_f, dst_f = self._radio(d.src, k), self._radio(d.dst, k)
            if any(f.mute in ("rx", "both") for f in dst_f):
                self.counts["fault_muted_rx"] += 1
                self.model.lost_after(d)
                continue
            lost = False
            for f in src_f + dst_f:
                if f.loss > 0 and self.rng.random() < f.loss:
                    lost = True
            if lost:
                self.counts["fault_lost"] += 1
                self.model.lost_after(d)
                continue
            extra = sum(f.delay_s for f in src_f + dst_f)
            if extra > 0:
                self.counts["fault_delayed"] += 1
                self.model.held_after(d)
                heapq.heappush(self._held, (t + extra, self._order, d))
                self._order += 1
                continue
            put(d)
        while self._held and self._held[0][0] <= t + 1e-9:
            _, _, d = heapq.heappop(self._held)
            self.model.released_after(d)
            put(d)
        return dict(sorted(out.items()))
