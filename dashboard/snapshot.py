"""What the dashboard knows about a swarm at one instant, and how it is built from messages.

:class:`SnapshotBuilder` is fed decoded wire messages (``emulator.protocol``) in the
order they arrived and hands out immutable :class:`Snapshot` values. It does no I/O,
reads no clock and imports no Zenoh: the app (``dashboard/app.py``) owns the
subscriptions and passes every message in; the renderer (``dashboard/render.py``) is
a pure function of a snapshot. Times in a snapshot are sim seconds unless a name
says ``wall``.

Sources of each field (docs/dashboard.md repeats this for users):

- time, mode, RTF, agents alive/expected: the world's ``clock``;
- positions, headings, speeds, mission phase, the psi series: the world's ``truth``;
- mission state, neighbours perceived, age of the newest neighbour input, invalid
  messages an agent dropped: each agent's latest ``ref``;
- who perceives whom: each observer's latest ``uvdar`` detections (UVDAR mode); in
  pose-exchange mode the agents publish only how many neighbours they used (the
  ``neighbours`` column), not which, so a link ``dst <- src`` is drawn when netem
  delivered a pose on it between its last two stats messages, and only if the two are
  within D_p of each other when the builder is given ``d_p_m`` (the flocking law ignores
  farther ones); with ``d_p_m`` but no netem stats yet, every pair within D_p;
- dead agents: a liveliness DELETE of ``alive/agent/<id>`` while the run goes on, a
  world ``lost`` event, or an id that the truth lists but its ``alive`` field no longer
  does (unless a fault of its own is active: a frozen or restarting agent is silent, not
  dead). The agents leave when the run is over: a token that goes once the world's last
  frame (phase ``stopped``) or its summary is in is an agent leaving, not a death, and
  the summary's ``lost`` list has the last word on a death known only from a token;
- network totals and the worst links (lowest delivery ratio): netem's ``netem_stats``;
- active faults: ``fault`` events naming an agent, each by its fault id (``data.fault``,
  ``data.phase`` start or end: the end of one leaves the others); an event without an
  id whose text starts with ``end``, ``clear`` or ``restore`` clears that agent's faults.
  A fault on the whole swarm (a partition: its events have id -1) is listed on every
  agent's row while it is active.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from emulator.faults import silenced_agents
from emulator.fidelity import live_reasons
from emulator.metrics import OrderSampler, headings, order_parameter
from emulator.mission import PHASE_OF, SWARMING_PHASE
from emulator.protocol import Clock, Event, NetemStats, Ref, Summary, Truth, Uvdar, carry_links
from emulator.scene import Obstacle  # noqa: F401  (re-exported: the dashboard API names it)
from emulator.standing import StandingFilter

EVENTS_KEPT = 200
"""Events kept (newest first); older ones fall off."""
PSI_KEPT = 86_400
"""psi samples kept (one per sim second, a day); t* stays right after trimming."""

UVDAR_LINK_TTL_S = 1.0
"""An observer's detections older than this (sim s) no longer count as links."""

STALE_REF_S = 1.0
"""An agent whose latest ref is this much older than the clock is shown as stale."""

_CLEARS_FAULT = ("end", "clear", "restore")

_ENDED_PHASES = (PHASE_OF["stop"], PHASE_OF["land"])
"""Mission phases of the world's last frame and after: it asks no agent for an answer
any more (emulator/mission.py: ``stop`` takes effect on the last frame)."""


@dataclass(frozen=True, slots=True)
class AgentView:
    """One UAV as the dashboard sees it. ``None`` means not heard yet."""

    id: int
    alive: bool
    """False once the agent is known dead (liveliness gone, world dropped it)."""
    state: str | None
    """Mission state from its latest ref (idle, takeoff, hover, swarming, ...)."""
    x_m: float | None
    y_m: float | None
    z_m: float | None
    """Ground-truth position (world ENU)."""
    yaw_rad: float | None
    """Ground-truth heading, counter-clockwise from +x."""
    speed_mps: float | None
    """Ground-truth horizontal speed."""
    neighbours: int | None
    """Neighbours its flocking law used in its last control step (from its ref)."""
    input_age_s: float | None
    """Age, at the snapshot's time, of its newest neighbour input; None = it has none."""
    ref_age_s: float | None
    """Sim seconds since its latest ref; large means frozen or cut off."""
    invalid: int
    """Invalid messages the agent reports having dropped."""
    faults: tuple[str, ...]
    """Active faults (texts of fault events naming it)."""

    @property
    def stale(self) -> bool:
        """Alive but its ref is older than :data:`STALE_REF_S`."""
        return self.alive and self.ref_age_s is not None and self.ref_age_s > STALE_REF_S


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counters of one directed netem link ``src -> dst``."""

    src: int
    dst: int
    sent: int
    delivered: int
    """Copies handed to the receiver (duplicates included)."""
    lost: int
    latency_s: float | None
    """Mean one-way latency of its deliveries."""
    delivery_ratio: float
    """netem's ``delivery_ratio`` (unique deliveries / sent) when it reports one, else
    delivered / sent capped at 1; 1.0 when nothing was sent."""


@dataclass(frozen=True, slots=True)
class NetworkView:
    """netem's latest totals and its worst links."""

    t_s: float
    sent: int
    delivered: int
    lost: int
    lost_by_cause: tuple[tuple[str, int], ...]
    """(cause, count) for each ``lost_<cause>`` counter, largest first."""
    duplicated: int
    corrupted: int
    latency_s: float | None
    """Mean one-way latency of delivered messages, if netem reports it."""
    latency_p95_s: float | None
    delivery_ratio: float
    """As :attr:`LinkStats.delivery_ratio`, over all links."""
    links: int
    """Links netem reports."""
    worst_links: tuple[LinkStats, ...]
    """Links with the lowest delivery ratio, worst first (only links that sent)."""


@dataclass(frozen=True, slots=True)
class EventView:
    """One event (from the swarm, or noticed by the dashboard itself when ``local``)."""

    t_s: float
    kind: str
    id: int
    text: str
    local: bool = False


@dataclass(frozen=True, slots=True)
class Snapshot:
    """Everything the dashboard shows, at one instant. Immutable; safe to hand to a thread."""

    run: str | None
    """Run id, None while no run has been seen."""
    mode: str | None
    """Clock mode: lockstep or realtime."""
    sensing: str | None
    """Relative sensing: exchange or uvdar (configured, or inferred: ``sensing_inferred``)."""
    sensing_inferred: bool
    t_s: float
    """Sim time of the latest clock (or truth)."""
    duration_s: float
    frame: int
    rtf: float
    overruns: int
    expected: int
    alive: int
    """Agents alive: the world's clock count, lowered by deaths the dashboard already saw."""
    phase: str | None
    """Mission phase from the truth."""
    finished: bool
    """The world published its summary: the run is over."""
    agents: tuple[AgentView, ...]
    """Sorted by id."""
    links: tuple[tuple[int, int], ...]
    """Who perceives whom: (observer, observed) for ``uvdar`` and ``radio`` links, (i, j)
    with i < j for ``range`` links."""
    links_source: str
    """``uvdar`` (fresh detections), ``radio`` (netem delivered src -> dst since its previous
    stats, within D_p when ``d_p_m`` is known), ``range`` (pairs within ``d_p_m``, before
    netem stats) or ``none``."""
    d_p_m: float | None
    obstacles: tuple[Obstacle, ...]
    psi_series: tuple[float | None, ...]  # None: a sample whose frames never came
    """Order psi sampled at 1 Hz of sim time since swarming started (the tail kept)."""
    psi_now: float | None
    """Order of the latest truth while swarming; None before."""
    mu: float | None
    """Mean of the last :data:`emulator.metrics.MU_WINDOW` psi samples (of those that exist)."""
    t_star_s: float | None
    """Settling time t* (emulator.metrics.settling_time) of the series so far."""
    network: NetworkView | None
    events: tuple[EventView, ...]
    """Newest first, at most :data:`EVENTS_KEPT`."""
    invalid_agents: int
    """Invalid messages dropped by the agents (sum of their latest refs)."""
    invalid_world: int
    """Invalid messages the world dropped (from its summary, at the end)."""
    invalid_dashboard: int
    """Messages the dashboard itself could not decode."""
    messages: int
    """Messages ingested so far."""
    fidelity_reasons: tuple[str, ...] | None = None
    """Why the run is not keeping its timing promises, as far as the newest clock, refs
    and netem statistics tell (emulator.fidelity.live_reasons); () = keeping them,
    None = no clock yet."""
    log_flags: tuple[str, ...] = ()
    """A replay's word on its log: ``damaged`` (chunks lost or cut), ``ends_early`` (it
    ends before the run did). Empty live and for an intact log."""
    order_since_s: float | None = None
    """None: psi, mu and t* are the run's from the start of swarming, as its report's.
    Else the sim time of the first swarming frame this view took (it attached while the
    UAVs swarmed): they are of what it saw from then on, and differ from the report's."""
    completed: bool | None = None
    """The world's summary: whether the run reached its end (None before the summary).
    A finished run that did not complete is never "timing ok" (the report's verdict is
    ``incomplete``)."""

    @property
    def dead(self) -> tuple[AgentView, ...]:
        return tuple(a for a in self.agents if not a.alive)

    @property
    def invalid_total(self) -> int:
        return self.invalid_agents + self.invalid_world + self.invalid_dashboard


@dataclass
class _AgentState:
    ref: Ref | None = None
    uvdar: Uvdar | None = None
    alive: bool = True
    lost_reported: bool = False
    own_lost: EventView | None = None
    """The dashboard's own ``lost`` event of its death, while the world has not reported
    it (a ``lost`` event of the world's replaces it)."""
    token_only: bool = False
    """Dead only because its liveliness token went: the summary may yet call it an agent
    leaving."""
    faults: list[str] = field(default_factory=list)
    fault_texts: dict[int, str] = field(default_factory=dict)  # active, by fault id
    join_reported: bool = False
    """The world's ``join`` event for it is in."""
    own_join: EventView | None = None
    """The dashboard's own ``join`` event (its liveliness token appeared), while the
    world's has not come: a view started after the joins were told still shows them."""
    last_pos: tuple[float, float, float, float, float] | None = None
    """(x, y, z, yaw, speed) in the newest truth that listed it among those every reader
    takes (a psi sample or a phase change: a replay takes the same): where a dead UAV is
    drawn once the world's truth no longer lists it."""


class SnapshotBuilder:
    """Accumulates decoded messages of one run; :meth:`snapshot` freezes the current view.

    ``sensing``, ``d_p_m`` and ``obstacles`` come from the scenario when the caller knows
    it (the launcher does; a dashboard attached to a foreign swarm may not): without
    ``sensing`` it is inferred (uvdar once a detection message arrives, else exchange
    once refs arrive); without ``d_p_m`` there are no range links in exchange mode.
    ``duration_s`` is the scenario's swarming time (``run.duration_s``); without it, it is
    read from the world's ``clock`` (the run's end minus the start of swarming).
    ``order_of_motion``: psi over the directions of motion, as the report's with
    ``flocking.virtual_heading`` (emulator.metrics.headings).
    """

    def __init__(self, run: str | None = None, *, sensing: str | None = None,
                 d_p_m: float | None = None, obstacles: Iterable[Obstacle] = (),
                 duration_s: float | None = None, max_events: int = EVENTS_KEPT,
                 order_of_motion: bool = False) -> None:
        self.run = run
        self._order_of_motion = order_of_motion
        self._sensing = sensing
        self._d_p_m = d_p_m
        self._obstacles = tuple(obstacles)
        self._clock: Clock | None = None
        self._truth: Truth | None = None
        self._netem: NetemStats | None = None  # the latest, its links carried when omitted
        # per link, its delivered count at its last two reports (t, delivered) each: a
        # large swarm's messages carry a share of the links each (docs/netem.md)
        self._delivered: dict[str, tuple[tuple[float, int] | None, tuple[float, int]]] = {}
        self._link_reports = 0  # messages with links so far
        self._summary: Summary | None = None
        self._agents: dict[int, _AgentState] = {}
        self._events: deque[EventView] = deque(maxlen=max_events)
        self._log_flags: list[str] = []
        # the report's order series, sampled by the report's code
        self._order = OrderSampler(duration_s, keep=PSI_KEPT)
        self._saw_before_swarming = False  # a frame before swarming: the series is whole
        #: the data of every fault start heard: whose steps the timing line leaves out
        self._fault_starts: list[dict[str, Any]] = []
        #: the world's events taken so far and the faults whose end was: a standing event
        #: (:meth:`ingest_standing`) heard live too, or over by now, is not taken again
        self._standing = StandingFilter()
        #: the active faults on the whole swarm (a partition: its events name no agent),
        #: fault id -> text, shown on every agent's row (a review: never shown at all).
        #: Kept apart from each agent's own: they do not make a silent agent look held
        self._swarm_faults: dict[int, str] = {}
        self._order_since_s: float | None = None
        self._duration_known = duration_s is not None
        self._truth_alive: set[int] = set()
        self._seen_uvdar = False
        self._messages = 0
        # the world's late answers and the answers they were among when the first clock
        # came: a view attached mid-run judges the ones since (the world counts both; the
        # refs a view hears are fewer, newest-wins between its polls)
        self._late_answers_before: tuple[int, int] | None = None
        self.invalid_dashboard = 0

    # -- ingestion -------------------------------------------------------------------

    def ingest(self, msg: Any) -> None:
        """Take one decoded message of any type the dashboard uses (others are ignored)."""
        handler = self._HANDLERS.get(type(msg))
        if handler is not None:
            self._messages += 1
            handler(self, msg)

    def ingest_clock(self, msg: Clock) -> None:
        self._clock = msg
        if self._late_answers_before is None:
            self._late_answers_before = (msg.late_answers, msg.answers_due)
        if not self._duration_known and self._order.start_t is not None:
            self._order.duration_s = max(0.0, msg.duration_s - self._order.start_t)

    def ingest_truth(self, msg: Truth) -> None:
        if self._truth is not None and msg.t < self._truth.t:
            return  # a late frame never overrides a newer one
        # a frame every reader takes (wants_truth: a psi sample or a phase change) keeps
        # where each listed UAV was: a live view and its replay take different other frames
        kept = self.wants_truth(msg.t, msg.phase)
        self._truth = msg
        for n, i in enumerate(msg.ids):
            a = self._agent(i)
            if kept:
                a.last_pos = (msg.x[n], msg.y[n], msg.z[n], msg.yaw[n],
                              math.hypot(msg.vx[n], msg.vy[n]))
        if msg.alive:
            # "alive" lists who is still in the world's barrier; an id in the truth but
            # not in it was dropped (an empty list means the world does not say).
            now_alive = set(msg.alive)
            for i in msg.ids:
                if i not in now_alive:
                    if not self._agents[i].faults:  # else silent by a fault (frozen, ...)
                        self._mark_dead(i, msg.t, "no longer alive in the world's truth")
                elif i not in self._truth_alive and self._truth_alive:
                    self._revive(self._agents[i])  # back in the barrier: restarted
            self._truth_alive = now_alive
        self._sample_order(msg)

    def wants_truth(self, t: float, phase: str) -> bool:
        """Whether a truth frame stamped ``t`` in ``phase`` would change more than the
        positions (a psi sample or a phase change), so a reader that keeps only the
        newest frame of a burst knows which older ones to decode as well."""
        last = self._truth
        if last is None or phase != last.phase:
            return True
        return self._order.in_series(t, phase) and self._order.due(t)

    def needs_skipped_before(self, t: float, phase: str) -> bool:
        """Whether a reader that skipped truth frames must hand in the newest one it
        skipped before the frame stamped ``t`` (the psi series may hold it)."""
        return self._order.needs_previous(t, phase)

    def ingest_ref(self, msg: Ref) -> None:
        a = self._agent(msg.id)
        if a.ref is None or msg.t >= a.ref.t:
            a.ref = msg

    def ingest_uvdar(self, msg: Uvdar) -> None:
        self._seen_uvdar = True
        a = self._agent(msg.id)
        if a.uvdar is None or msg.t >= a.uvdar.t:
            a.uvdar = msg

    def ingest_event(self, msg: Event) -> None:
        self._push(EventView(msg.t, msg.kind, msg.id, msg.text))
        self._standing.heard(msg)
        data = msg.data if isinstance(msg.data, dict) else {}
        if msg.id < 0:
            if msg.kind == "fault" and isinstance(data.get("fault"), int):
                if data.get("phase") == "start":
                    self._swarm_faults.setdefault(data["fault"], msg.text)
                elif data.get("phase") == "end":
                    self._swarm_faults.pop(data["fault"], None)
            return
        if msg.kind == "lost":
            a = self._agent(msg.id)
            if a.own_lost is not None:  # the world's word replaces the dashboard's own
                self._forget_event(a.own_lost)
            a.alive, a.lost_reported, a.own_lost, a.token_only = False, True, None, False
        elif msg.kind == "join":
            a = self._agent(msg.id)
            if a.own_join is not None:  # the world's word replaces the dashboard's own
                self._forget_event(a.own_join)
                a.own_join = None
            a.join_reported = True
            self._revive(a)
        elif msg.kind == "fault":
            a = self._agent(msg.id)
            data = msg.data if isinstance(msg.data, dict) else {}
            fid, phase = data.get("fault"), data.get("phase")
            if phase == "start":
                self._fault_starts.append(data)
                if a.own_lost is not None and msg.id in silenced_agents(
                        [data], max(self._agents, default=-1) + 1):
                    # the dashboard's own guess, from a truth it took before this event
                    # (a fault silences on purpose: the UAV is not lost)
                    self._revive(a)
            if isinstance(fid, int) and phase in ("start", "end"):
                # each fault by its id: the end of one leaves the agent's others active
                # (overlapping faults; a review: any end cleared them all)
                if phase == "end":
                    a.fault_texts.pop(fid, None)
                else:
                    a.fault_texts.setdefault(fid, msg.text)
                a.faults[:] = list(a.fault_texts.values())
            elif msg.text.strip().lower().startswith(_CLEARS_FAULT):
                a.faults.clear()  # an event without a fault id: by its text, as before
                a.fault_texts.clear()
            elif msg.text not in a.faults:
                a.faults.append(msg.text)

    def ingest_standing(self, msg: Event) -> None:
        """An event the world gave a view attached mid-run (a fault still active, an
        agent lost before; docs/protocol.md, "Standing events"): taken as the live one
        would have been, unless it was heard live too or its fault has ended since, and
        listed among the events at its own time."""
        if not self._standing.news(msg):
            return
        self.ingest_event(msg)  # listed at its own time, as every event (``_push``)

    def ingest_netem_stats(self, msg: NetemStats) -> None:
        if self._netem is None or msg.t >= self._netem.t:
            self._netem = carry_links(msg, self._netem)
        if msg.links:
            self._link_reports += 1
        seen = self._delivered
        for name, counters in msg.links.items():
            if not isinstance(counters, Mapping):
                continue
            now = (msg.t, _int(counters.get("delivered")))
            old = seen.get(name)
            if old is None:
                seen[name] = (None, now)
            elif msg.t == old[1][0]:  # the same time again (the final message): the newer
                seen[name] = (old[0], now)
            elif msg.t > old[1][0]:
                seen[name] = (old[1], now)

    def ingest_summary(self, msg: Summary) -> None:
        self._summary = msg
        # the world's word on who was lost (it drops an agent whose token goes mid-run):
        # an agent whose token went as the run ended (its DELETE came before the summary,
        # or was taken first from the same poll) left, it did not die
        lost = set(msg.lost)
        for i, a in self._agents.items():
            if a.token_only and i not in lost:
                if a.own_lost is not None:
                    self._forget_event(a.own_lost)
                self._revive(a)
        # and those it lost that this view never saw die (attached late, or a death it
        # did not hear): lost, with the world's reason
        why = dict(zip(msg.lost, msg.lost_why, strict=False))
        for i in msg.lost:
            a = self._agents.get(i)
            if a is None or a.alive:
                self._mark_dead(i, msg.t, why.get(i) or "lost", world=True)

    def ingest_liveliness(self, agent_id: int, alive: bool) -> None:
        """A liveliness token ``alive/agent/<id>`` appeared (True) or vanished (False).

        A token that vanishes once the run is over (:meth:`run_over`) is the agent leaving,
        not a death: the world asks nobody for an answer any more."""
        a = self._agent(agent_id)
        if alive:
            if not a.join_reported and a.own_join is None:
                a.own_join = EventView(self._now(), "join", agent_id,
                                       f"agent {agent_id} up (its liveliness token)", local=True)
                self._push(a.own_join)
            self._revive(a)
        elif not self.run_over() and not a.faults:  # else a fault's (a restart's) doing
            self._mark_dead(agent_id, self._now(), "liveliness token gone", world=False)

    def note(self, t: float | None, text: str, flag: str = "") -> None:
        """An event of the view's own (``log``), e.g. a replay's word on its damaged log;
        ``t`` None: now. ``flag``: added to the snapshot's ``log_flags``."""
        self._push(EventView(self._now() if t is None else t, "log", -1, text, local=True))
        if flag and flag not in self._log_flags:
            self._log_flags.append(flag)

    def run_over(self) -> bool:
        """The world ended the run: its summary, or its last frame (phase ``stopped``), is in."""
        return self._summary is not None or (self._truth is not None
                                             and self._truth.phase in _ENDED_PHASES)

    def count_invalid(self, n: int = 1) -> None:
        """The app dropped ``n`` messages it could not decode."""
        self.invalid_dashboard += n

    _HANDLERS: dict[type, Any] = {
        Clock: ingest_clock, Truth: ingest_truth, Ref: ingest_ref, Uvdar: ingest_uvdar,
        Event: ingest_event, NetemStats: ingest_netem_stats, Summary: ingest_summary,
    }

    # -- helpers ---------------------------------------------------------------------

    def _agent(self, agent_id: int) -> _AgentState:
        a = self._agents.get(agent_id)
        if a is None:
            a = self._agents[agent_id] = _AgentState()
        return a

    def _now(self) -> float:
        t = self._clock.t if self._clock is not None else 0.0
        return max(t, self._truth.t) if self._truth is not None else t

    def _mark_dead(self, agent_id: int, t: float, why: str, world: bool = True) -> None:
        """Mark it dead, with a ``lost`` event of the dashboard's own unless one was
        reported. ``world``: the world said so (its truth), not only a vanished token."""
        a = self._agent(agent_id)
        if world:
            a.token_only = False
        elif a.alive:
            a.token_only = True
        a.alive = False
        if not a.lost_reported:
            a.lost_reported = True
            a.own_lost = EventView(t, "lost", agent_id, why, local=True)
            self._push(a.own_lost)

    def _revive(self, a: _AgentState) -> None:
        """Alive again: its ``lost`` event of the dashboard's own guess goes too (a
        review: a restarted or unfrozen UAV's "lost" stayed in the list to the end, where
        the report has no such loss); the world's own ``lost`` events stay."""
        if a.own_lost is not None:
            self._forget_event(a.own_lost)
        a.alive, a.lost_reported, a.own_lost, a.token_only = True, False, None, False

    def _push(self, ev: EventView) -> None:
        """List ``ev`` newest first by its sim time, before any of the same time. Mostly
        the front; not always: a standing event the world answered with (its own, earlier
        time), or a token's join heard before the view knew the time (0 s), can come after
        newer ones (a fresh-clone run: three joins at 0 s above a fault at 3 s)."""
        events = self._events
        i = 0
        while i < len(events) and events[i].t_s > ev.t_s:
            i += 1
        if events.maxlen is not None and len(events) >= events.maxlen:
            if i >= len(events):
                return  # older than every event kept: it would be the one dropped
            events.pop()
        events.insert(i, ev)

    def _forget_event(self, ev: EventView) -> None:
        kept = [e for e in self._events if e is not ev]
        self._events = deque(kept, maxlen=self._events.maxlen)

    def _sample_order(self, f: Truth) -> None:
        if self._order.start_t is None and (f.phase != SWARMING_PHASE or f.k == 0):
            self._saw_before_swarming = True  # the run's first frames: the series is whole
        self._order.add(f.t, f.phase, headings(f, self._order_of_motion))
        if (self._order_since_s is None and self._order.start_t is not None
                and not self._saw_before_swarming):
            self._order_since_s = self._order.start_t

    def _links(self, now: float,
               views: dict[int, AgentView]) -> tuple[tuple[tuple[int, int], ...], str]:
        if self._seen_uvdar:
            pairs = []
            for i, a in sorted(self._agents.items()):
                if a.alive and a.uvdar is not None and now - a.uvdar.t <= UVDAR_LINK_TTL_S:
                    pairs.extend((i, int(d["id"])) for d in a.uvdar.detections
                                 if d["id"] != i)
            return tuple(sorted(set(pairs))), "uvdar"
        within = self._within_d_p(views)
        heard = self._heard()
        if heard is not None:
            alive = {i for i, v in views.items() if v.alive}
            pairs = {(obs, src) for obs, src in heard if obs in alive and src in alive}
            if within is not None:
                pairs = {p for p in pairs if (min(p), max(p)) in within}
            return tuple(sorted(pairs)), "radio"
        if within is not None:
            return tuple(sorted(within)), "range"
        return (), "none"

    def _within_d_p(self, views: dict[int, AgentView]) -> set[tuple[int, int]] | None:
        """Pairs (i < j) of live UAVs within D_p in the truth; None without ``d_p_m``."""
        if self._d_p_m is None:
            return None
        placed = [v for v in views.values() if v.alive and v.x_m is not None]
        if len(placed) < 2:
            return set()
        ids = [v.id for v in placed]
        xy = np.array([[v.x_m, v.y_m] for v in placed], dtype=float)
        diff = xy[:, None, :] - xy[None, :, :]
        close = np.hypot(diff[..., 0], diff[..., 1]) <= self._d_p_m
        iu, ju = np.nonzero(np.triu(close, 1))
        return {(ids[i], ids[j]) for i, j in zip(iu, ju, strict=True)}

    def _heard(self) -> set[tuple[int, int]] | None:
        """(receiver, sender) of every netem link that delivered between its last two
        reports (a link first reported counts from 0); None before two stats messages
        with links have arrived."""
        if self._link_reports < 2:
            return None
        out = set()
        for name, (before, now) in self._delivered.items():
            link = _parse_link(name)
            if link is not None and now[1] > (before[1] if before is not None else 0):
                out.add((link[1], link[0]))
        return out

    def _network(self) -> NetworkView | None:
        s = self._netem
        if s is None:
            return None
        sent, delivered, lost, causes, dup, cor, lat = _counters(s.totals)
        links = []
        for name, counters in s.links.items():
            src_dst = _parse_link(name)
            if src_dst is None or not isinstance(counters, Mapping):
                continue
            l_sent, l_deliv, l_lost, _, _, _, l_lat = _counters(counters)
            if l_sent > 0:
                links.append(LinkStats(src_dst[0], src_dst[1], l_sent, l_deliv, l_lost, l_lat,
                                       _ratio(counters, l_sent, l_deliv)))
        links.sort(key=lambda k: (k.delivery_ratio, -k.sent, k.src, k.dst))
        p95 = s.totals.get("latency_p95_s")
        return NetworkView(t_s=s.t, sent=sent, delivered=delivered, lost=lost,
                           lost_by_cause=causes, duplicated=dup, corrupted=cor, latency_s=lat,
                           latency_p95_s=float(p95) if _is_number(p95) else None,
                           delivery_ratio=_ratio(s.totals, sent, delivered),
                           links=len(s.links), worst_links=tuple(links[:8]))

    # -- output ----------------------------------------------------------------------

    def snapshot(self) -> Snapshot:
        """The current view, frozen."""
        now = self._now()
        truth = self._truth
        pos: dict[int, tuple[float, float, float, float, float]] = {}
        if truth is not None:
            for n, i in enumerate(truth.ids):
                pos[i] = (truth.x[n], truth.y[n], truth.z[n], truth.yaw[n],
                          math.hypot(truth.vx[n], truth.vy[n]))
        views: dict[int, AgentView] = {}
        for i, a in sorted(self._agents.items()):
            p = pos.get(i)
            if p is None and not a.alive:  # dropped from the truth: drawn where it was last
                p = a.last_pos
            ref = a.ref
            age = None
            if ref is not None and ref.input_age_s >= 0:
                age = ref.input_age_s + max(0.0, now - ref.t)
            views[i] = AgentView(
                id=i, alive=a.alive, state=ref.state if ref is not None else None,
                x_m=p[0] if p else None, y_m=p[1] if p else None, z_m=p[2] if p else None,
                yaw_rad=p[3] if p else None, speed_mps=p[4] if p else None,
                neighbours=ref.neighbours if ref is not None else None,
                input_age_s=age, ref_age_s=max(0.0, now - ref.t) if ref is not None else None,
                invalid=ref.invalid if ref is not None else 0,
                faults=(*a.faults, *self._swarm_faults.values()))
        links, links_source = self._links(now, views)
        psi = tuple(self._order.samples)
        mu = self._order.steady_state()
        t_star = self._order.settling_time_s()
        swarming = truth is not None and truth.phase == SWARMING_PHASE
        sensing, inferred = self._sensing, False
        if sensing is None:
            inferred = True
            if self._seen_uvdar:
                sensing = "uvdar"
            elif any(a.ref is not None for a in self._agents.values()):
                sensing = "exchange"
        c = self._clock
        n_alive = sum(1 for v in views.values() if v.alive)
        return Snapshot(
            run=self.run, mode=c.mode if c else None, sensing=sensing, sensing_inferred=inferred,
            t_s=now, duration_s=c.duration_s if c else 0.0, frame=c.k if c else 0,
            rtf=c.rtf if c else 0.0, overruns=c.overruns if c else 0,
            expected=c.expected if c else len(views),
            alive=min(c.alive, n_alive) if c else n_alive,
            phase=truth.phase if truth else None, finished=self._summary is not None,
            agents=tuple(views.values()), links=links, links_source=links_source,
            d_p_m=self._d_p_m, obstacles=self._obstacles, psi_series=psi,
            psi_now=(order_parameter(headings(truth, self._order_of_motion))
                     if swarming and truth else None),
            mu=mu, t_star_s=t_star, network=self._network(), events=tuple(self._events),
            log_flags=tuple(self._log_flags),
            invalid_agents=sum(v.invalid for v in views.values()),
            invalid_world=self._summary.invalid if self._summary else 0,
            invalid_dashboard=self.invalid_dashboard, messages=self._messages,
            fidelity_reasons=self._fidelity(c), order_since_s=self._order_since_s,
            completed=self._summary.completed if self._summary is not None else None)

    def _fidelity(self, c: Clock | None) -> tuple[str, ...] | None:
        if c is None:
            return None
        # the steps a fault skipped on purpose are not the emulator's (as in the report's
        # verdict: a review saw "DEGRADED ... 20 skipped" of a 4 s freeze in an `ok` run)
        silenced = silenced_agents(self._fault_starts, max(self._agents, default=-1) + 1)
        refs = [a.ref for i, a in self._agents.items() if a.ref is not None
                and i not in silenced]
        before = self._late_answers_before or (0, 0)
        totals = self._netem.totals if self._netem is not None else {}
        late = totals.get("relay_late_p99_s")
        return tuple(live_reasons(c.mode, c.k, c.overruns, c.rtf,
                                  sum(r.late_steps for r in refs),
                                  sum(r.skipped_steps for r in refs),
                                  float(late) if _is_number(late) else None,
                                  late_answers=c.late_answers - before[0],
                                  answers=c.answers_due - before[1]))


def _parse_link(name: str) -> tuple[int, int] | None:
    src, sep, dst = name.partition("->")
    if not sep:
        return None
    try:
        return int(src), int(dst)
    except ValueError:
        return None


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _int(v: Any) -> int:
    return int(v) if _is_number(v) else 0


def _ratio(c: Mapping[str, Any], sent: int, delivered: int) -> float:
    """netem's own ``delivery_ratio`` (unique copies / sent) if given, else delivered / sent."""
    r = c.get("delivery_ratio")
    if _is_number(r):
        return float(r)
    return min(delivered / sent, 1.0) if sent > 0 else 1.0


def _latency(c: Mapping[str, Any]) -> float | None:
    """netem reports latency as ``latency_mean_s``/``latency_s`` or ``latency: {mean_s}``."""
    for key in ("latency_mean_s", "latency_s", "mean_latency_s"):
        v = c.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    v = c.get("latency")
    if isinstance(v, Mapping):
        for key in ("mean_s", "mean", "avg_s"):
            m = v.get(key)
            if isinstance(m, (int, float)) and not isinstance(m, bool):
                return float(m)
    elif isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    return None


def _counters(c: Mapping[str, Any]) -> tuple[int, int, int, tuple[tuple[str, int], ...], int, int,
                                             float | None]:
    """(sent, delivered, lost, lost by cause, duplicated, corrupted, latency) of a counter map.

    ``lost`` is the ``lost`` counter when present, else the sum of the ``lost_<cause>`` ones."""
    causes = tuple(sorted(((k[5:], _int(v)) for k, v in c.items()
                           if k.startswith("lost_") and _int(v) > 0),
                          key=lambda kv: (-kv[1], kv[0])))
    lost = _int(c["lost"]) if "lost" in c else sum(n for _, n in causes)
    return (_int(c.get("sent")), _int(c.get("delivered")), lost, causes,
            _int(c.get("duplicated")), _int(c.get("corrupted")), _latency(c))
