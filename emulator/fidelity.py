"""Fidelity: what a run promised (its scenario) against what it did (its log). Pure.

Works on plain records, whatever log they came from (``emulator.fidelity_log`` pulls
them out of today's MCAP / live stream):

- :class:`Delivery`: one pose a receiver got (src, receiver, seq, the time it went on
  the air, the time it was handed over, the time the receiver's stack used it);
- :class:`Step`: one stepped frame of one agent (the age of the oldest input its control
  step used, its cumulative late / skipped control steps);
- :class:`World` and :class:`Relay`: the world's pacing (overruns, RTF) and the relay's
  lateness behind its own due times (realtime).

:class:`FidelityAccumulator` takes the records one at a time (memory: one counter per
link and a histogram of latencies, not the records) and :meth:`FidelityAccumulator.result`
returns the ``fidelity`` section of ``report.json`` (docs/decisions.md, "Fidelity").
Lockstep values are exact; in realtime a run that cannot keep up says ``degraded``.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

#: pose-exchange rate per link below this fraction of the promise (at its 5th
#: percentile over links; median: RATE_MEDIAN_MIN) is degraded
RATE_P5_MIN = 0.9
RATE_MEDIAN_MIN = 0.95
# (a link's count in a window can be off by one pose from where the window's ends fall,
# and a run stopped soon after hover has a short one: each link is allowed one pose of
# its own promised count, window * rate * its netem ratio; ``rate_edge_allowance`` is
# that pose's share on a link netem delivers whole, 1 / (window * rate))
#: realtime: the relay may hand a packet over this late (s) beyond its due time (p99)
RELAY_LATE_P99_MAX_S = 0.020
#: realtime: overruns above this fraction of the frames is degraded
OVERRUN_FRACTION_MAX = 0.01
#: realtime: answers the world began the next frame's physics without, above this
#: fraction of the answers it needed then (the clock's ``answers_due``), is degraded
LATE_ANSWER_FRACTION_MAX = 0.01
#: realtime: real-time factor below this is degraded (a 1x run that fell behind)
RTF_MIN = 0.98
#: jitter's largest offset in units of jitter_s, per distribution (netem's tables clip
#: at 32767 / 8192 ~ 4 sigma)
JITTER_SPAN = {"uniform": 1.0, "normal": 4.0, "pareto": 4.0, "paretonormal": 4.0}
#: time resolution of the latency and age histograms (s): 1 us
RESOLUTION_S = 1e-6
PERCENTILES = (5, 50, 95, 99)
#: duplicate filter: transmissions (seq, on-air time) remembered per (receiver, source)
SEEN_KEEP = 256


def _prune(seen: set[tuple[int, float]]) -> None:
    """Keep the :data:`SEEN_KEEP` latest transmissions (by on-air time): copies of one
    pose arrive close together."""
    if len(seen) > 2 * SEEN_KEEP:
        keep = sorted(seen, key=lambda q: q[1])[-SEEN_KEEP:]
        seen.clear()
        seen.update(keep)


@dataclass(frozen=True)
class Promise:
    """What the scenario promised (times in s, rates in Hz)."""

    clock: str  # lockstep | realtime
    sensing: str  # exchange | uvdar
    frame_s: float
    control_hz: float
    rate_hz: float  # network.rate_hz; 0 = unthrottled (every control step's pose)
    delay_s: float
    jitter_s: float
    jitter_dist: str = "uniform"
    bandwidth_limited: bool = False  # bandwidth or shared medium on: queueing adds latency
    window_s: tuple[float, float] = (0.0, math.inf)  # [t0, t1): where rates are counted
    excluded: frozenset[int] = frozenset()  # agents lost during the run
    #: agents a fault silenced on purpose (freeze, restart, crash, radio, spoof, gnss
    #: dropout, a partition: every agent): their links' rate and their steps are not judged
    faulted: frozenset[int] = frozenset()
    #: [network] keys a live `netem set` changed during the run: the promise they make
    #: changed mid-run, so what they promise (rate_hz: the rate; delay, jitter and
    #: bandwidth: the latency) is reported, not judged
    changed_live: frozenset[str] = frozenset()
    #: the swarm's size: a pose whose ``src`` is not an agent id (a corrupted copy that
    #: still decoded) makes no link to judge (a review: a ghost UAV 66, "0.00 Hz"); 0 =
    #: not known (every id seen)
    n_agents: int = 0

    @property
    def exchange_hz(self) -> float:
        """Poses per second a source puts on the air (the throttle, or every control step)."""
        return min(self.rate_hz, self.control_hz) if self.rate_hz > 0 else self.control_hz

    @property
    def latency_bound_s(self) -> float | None:
        """Largest transmission-to-use latency the promise allows: the delay, the jitter's
        span, up to one frame until the receiver's next step and, in realtime, the relay's
        allowed lateness. None when a bandwidth limit makes it depend on the load
        (reported, not judged)."""
        if self.bandwidth_limited:
            return None
        slack = RELAY_LATE_P99_MAX_S if self.clock == "realtime" else 0.0
        return (self.delay_s + JITTER_SPAN.get(self.jitter_dist, 4.0) * self.jitter_s
                + self.frame_s + slack)


@dataclass(frozen=True)
class Delivery:
    src: int
    receiver: int
    seq: int
    t_sent: float  # the time it went on the air (the throttle's tick), sim s
    t_used: float  # the receiver's step that used it, sim s
    t_delivered: float | None = None  # handed to the receiver, sim s (None: unknown)


@dataclass(frozen=True)
class Step:
    agent: int
    k: int
    t: float
    input_age_max_s: float  # oldest input the control step used (s); < 0: none / no control
    late_steps: int  # cumulative: frames stepped without inputs they announced
    skipped_steps: int  # cumulative: control frames never stepped (a newer frame came)


@dataclass(frozen=True)
class World:
    frames: int = 0
    overruns: int = 0
    rtf: float | None = None
    nice: int | None = None  # the world's scheduling nice (None: not in the log)
    #: realtime: answers that came after the next frame's physics began (None: the log
    #: predates the count, or has no clock)
    late_answers: int | None = 0
    #: realtime: the answers the world needed when it began a frame's physics, the late
    #: ones among them (None: a log from before the world counted them, 24 Dec: then the
    #: refs in the log stand for them, as they did)
    answers_due: int | None = None


@dataclass(frozen=True)
class Relay:
    """Realtime relay lateness: how long after its deadline (netem.pacing.deadline_s: the
    start of the frame whose bundle carries it) a delivery went out (s)."""

    late_p50_s: float | None = None
    late_p99_s: float | None = None
    late_max_s: float | None = None
    deliveries: int = 0
    nice: int | None = None  # the relay's scheduling nice (None: not in the log)


def _key(x: float) -> int:
    return int(round(x / RESOLUTION_S))


def percentiles(hist: Mapping[int, int], qs: Iterable[int] = PERCENTILES) -> dict[str, float]:
    """Nearest-rank percentiles (``p5``, ``p50`` ...) and ``max`` of a histogram
    {value / RESOLUTION_S: count}; {} when empty."""
    n = sum(hist.values())
    if n == 0:
        return {}
    keys = sorted(hist)
    out: dict[str, float] = {}
    for q in qs:
        rank = max(1, math.ceil(q / 100 * n))
        seen = 0
        for key in keys:
            seen += hist[key]
            if seen >= rank:
                out[f"p{q}"] = round(key * RESOLUTION_S, 6)
                break
    out["max"] = round(keys[-1] * RESOLUTION_S, 6)
    return out


#: [network] keys whose live change changes the promised exchange rate / latency bound
RATE_KEYS = frozenset({"rate_hz"})
LATENCY_KEYS = frozenset({"delay_s", "jitter_s", "jitter_dist", "bandwidth_Bps",
                          "medium_bandwidth_Bps", "queue_limit", "rate_hz"})


def _values_percentiles(values: list[float]) -> dict[str, float]:
    return percentiles(Counter(_key(v) for v in values))


@dataclass
class FidelityAccumulator:
    promise: Promise
    _pair_counts: Counter[tuple[int, int]] = field(default_factory=Counter)
    # receiver -> src -> the recent transmissions it had, as (seq, on-air time): a
    # restarted sender numbers from 0 again, so a seq alone names a transmission only
    # within one process (a review: the new process's poses were dropped as duplicates)
    _seen: dict[int, dict[int, set[tuple[int, float]]]] = field(default_factory=dict)
    _latency: Counter[int] = field(default_factory=Counter)
    _ages: Counter[int] = field(default_factory=Counter)
    _late: dict[int, int] = field(default_factory=dict)
    _skipped: dict[int, int] = field(default_factory=dict)
    _sources: set[int] = field(default_factory=set)
    _receivers: set[int] = field(default_factory=set)
    _answers: int = 0  # refs seen: one per answer
    deliveries: int = 0
    #: agents a fault has silenced (or delayed) -> the sim time it started: the latency of
    #: a delivery from or to one of them sent since is the experiment's, not the emulator's
    _silenced: dict[int, float] = field(default_factory=dict)
    _latency_not_judged: Counter[int] = field(default_factory=Counter)
    _nothing_judged: str | None = None  # why no link was left to judge (result's reasons)

    def silence(self, agents: Iterable[int], since_s: float = 0.0) -> None:
        """Deliveries from or to ``agents`` used at or after ``since_s`` (a fault's start:
        emulator.faults.silenced_agents) count apart from the judged latency. By when each
        was used, not by when this is called: the live view and the log hear the fault's
        event and the refs around it in their own orders."""
        for a in agents:
            self._silenced[a] = min(since_s, self._silenced.get(a, since_s))

    def _judged(self, src: int, receiver: int, t_used: float) -> bool:
        """By when the copy was used, not sent: a radio fault acts on copies as they
        arrive, so one in flight at a ``delay_s`` fault's start is delayed by it (a
        review: its 0.5 s made a run `degraded` that only faulted an unjudged agent)."""
        silenced = self._silenced
        return not ((src in silenced and t_used >= silenced[src] - 1e-9)
                    or (receiver in silenced and t_used >= silenced[receiver] - 1e-9))

    def add_delivery(self, d: Delivery) -> None:
        seen = self._seen.setdefault(d.receiver, {}).setdefault(d.src, set())
        key = (d.seq, d.t_sent)
        if key in seen:  # a duplicate copy: the pose was already had
            return
        seen.add(key)
        _prune(seen)
        self.deliveries += 1
        judged = not self._silenced or self._judged(d.src, d.receiver, d.t_used)
        (self._latency if judged else self._latency_not_judged)[_key(d.t_used - d.t_sent)] += 1
        t = d.t_delivered if d.t_delivered is not None else d.t_used
        t0, t1 = self.promise.window_s
        if t0 <= t < t1:
            self._pair_counts[(d.src, d.receiver)] += 1

    def add_deliveries(self, receiver: int, srcs: Iterable[int], seqs: Iterable[int],
                       sent: Iterable[float], t_used: float) -> None:
        """:meth:`add_delivery` of each (src, seq, t_sent) that ``receiver`` used at
        ``t_used`` (delivered then too), in order: one call per control step, without a
        Delivery object per pose (a 100-UAV step lists ~20 of them, every frame)."""
        seen_of = self._seen.get(receiver)
        fresh = seen_of is None
        if seen_of is None:
            seen_of = {}  # kept once it holds something (as add_delivery would)
        silenced = self._silenced  # usually empty: one dict test per delivery then
        latency, apart = self._latency, self._latency_not_judged
        pairs = self._pair_counts
        t0, t1 = self.promise.window_s
        in_window = t0 <= t_used < t1
        new = 0
        for src, seq, tx in zip(srcs, seqs, sent, strict=False):
            seen = seen_of.get(src)
            key = (seq, tx)
            if seen is None:
                seen = seen_of[src] = {key}
            elif key in seen:  # a duplicate copy: the pose was already had
                continue
            else:
                seen.add(key)
                if len(seen) > 2 * SEEN_KEEP:
                    _prune(seen)
            new += 1
            # round() of a float: an int
            (latency if not silenced or self._judged(src, receiver, t_used) else apart)[
                round((t_used - tx) / RESOLUTION_S)] += 1
            if in_window:
                pairs[(src, receiver)] += 1
        self.deliveries += new
        if fresh and seen_of:
            self._seen[receiver] = seen_of

    def add_step(self, s: Step) -> None:
        if s.input_age_max_s >= 0.0:
            self._ages[_key(s.input_age_max_s)] += 1
        self._late[s.agent] = max(self._late.get(s.agent, 0), s.late_steps)
        self._skipped[s.agent] = max(self._skipped.get(s.agent, 0), s.skipped_steps)
        self._receivers.add(s.agent)
        self._answers += 1

    def result(self, world: World = World(), relay: Relay | None = None,
               link_ratio: Mapping[tuple[int, int], float | None] | None = None
               ) -> dict[str, Any]:
        """The ``fidelity`` section. ``link_ratio``: netem's delivery ratio per (src, dst)
        (the losses the network model itself promised); None = every link 1.0."""
        p = self.promise
        reasons: list[str] = []
        out: dict[str, Any] = {"clock": p.clock}
        out["exchange"] = (self._exchange(link_ratio, reasons) if p.sensing == "exchange"
                           else None)
        judged = [a for a in self._late.keys() | self._skipped.keys() if a not in p.faulted]
        late = sum(self._late.get(a, 0) for a in judged)
        skipped = sum(self._skipped.get(a, 0) for a in judged)
        out["control"] = {"late_steps": late, "skipped_steps": skipped,
                          "input_age_max_s": percentiles(self._ages) or None}
        out["not_judged"] = sorted(p.faulted)
        if late or skipped:
            reasons.append(f"control steps: {late} late, {skipped} skipped")
        answers = world.answers_due if world.answers_due is not None else self._answers
        if p.clock == "lockstep":  # the world counts no answers_due there (it waits for
            answers = self._answers  # every answer): the refs heard, not a false 0
        out["world"] = {"frames": world.frames, "overruns": world.overruns, "rtf": world.rtf,
                        "nice": world.nice, "late_answers": world.late_answers,
                        "answers": answers if world.late_answers is not None else None}
        if p.clock == "realtime":
            if world.frames and world.overruns > OVERRUN_FRACTION_MAX * world.frames:
                reasons.append(f"world overran {world.overruns} of {world.frames} frames")
            if (world.late_answers is not None
                    and world.late_answers > LATE_ANSWER_FRACTION_MAX * answers):
                reasons.append(f"{world.late_answers} of {answers} answers came after the "
                               "next frame's physics began")
            if world.rtf is not None and world.rtf < RTF_MIN:
                reasons.append(f"world RTF {world.rtf:.3f} < {RTF_MIN}")
        elif world.overruns:
            reasons.append(f"world overran {world.overruns} frames")
        if relay is not None and p.clock == "realtime":
            out["relay"] = {"late_p50_s": relay.late_p50_s, "late_p99_s": relay.late_p99_s,
                            "late_max_s": relay.late_max_s, "deliveries": relay.deliveries,
                            "nice": relay.nice,
                            "promised_p99_max_s": RELAY_LATE_P99_MAX_S}
            if relay.late_p99_s is not None and relay.late_p99_s > RELAY_LATE_P99_MAX_S:
                reasons.append(f"relay late by {1e3 * relay.late_p99_s:.1f} ms at p99 "
                               f"(> {1e3 * RELAY_LATE_P99_MAX_S:.0f} ms)")
        else:
            out["relay"] = None
        out["verdict"] = "degraded" if reasons else "ok"
        out["reasons"] = reasons
        why = self._nothing_judged if out["exchange"] is not None else None
        seen = self._late.keys() | self._skipped.keys()
        if out["exchange"] is None and seen and not seen - p.excluded:
            # no radio (UVDAR): the same when no UAV that stepped is left (a review)
            why = f"no UAV left to judge: {len(seen)} of {len(seen)} UAVs were lost"
        if why is not None:
            # a review: every UAV lost at 13 s of 40, no link judged, and the verdict `ok`
            if out["verdict"] == "ok":
                out["verdict"] = "unknown"
            reasons.append(why)
        return out

    def _exchange(self, link_ratio: Mapping[tuple[int, int], float | None] | None,
                  reasons: list[str]) -> dict[str, Any]:
        p = self.promise
        t0, t1 = p.window_s
        span = t1 - t0
        had = self._receivers | {s for s, _ in self._pair_counts}  # the UAVs that exchanged
        if p.n_agents:
            had = {i for i in had if 0 <= i < p.n_agents}
        ids = sorted(had - p.excluded - p.faulted)
        rates: list[float] = []
        ratios: list[float] = []
        promised_ratios: list[float] = []
        credited: list[float] = []  # each link's ratio with one pose more (the edge allowance)
        if span <= 0:  # a run stopped before swarming: no window, no rate (not 0 Hz)
            ids = []
        nothing_judged = None
        if span > 0 and len(had) >= 2 and len(had - p.excluded) < 2:
            # (a fault's silence leaves its agents out on purpose: the run did what it was
            # asked; a swarm lost leaves nothing whose timing could vouch for the run)
            nothing_judged = (f"no link left to judge: {len(had & p.excluded)} of "
                              f"{len(had)} UAVs were lost")
        for src in ids:
            for dst in ids:
                if src == dst:
                    continue
                ratio = 1.0 if link_ratio is None else link_ratio.get((src, dst), 1.0)
                if ratio is not None:  # (None: nothing offered, so no ratio to show)
                    promised_ratios.append(ratio)
                else:
                    ratio = 1.0
                count = self._pair_counts.get((src, dst), 0)
                rate = count / span if span > 0 else 0.0
                rates.append(rate)
                expected = p.exchange_hz * ratio
                if expected > 0.0:
                    ratios.append(rate / expected)
                    # one pose of the link's own promised count allowed (a review: a link
                    # promised 7 poses by its range whose 7th came in the last, unanswered
                    # frame read 6/7 of the promise, under the threshold less one pose at
                    # the full 2 Hz, and a run netem did exactly read `degraded`)
                    credited.append((count + 1) / (span * expected))
        rate_pct = _values_percentiles(rates)
        ratio_pct = _values_percentiles(ratios)
        latency = percentiles(self._latency)
        bound = p.latency_bound_s
        out = {
            "rate_hz_promised": p.exchange_hz,
            # netem's delivery ratio per link in the window, which the promise is times
            "delivery_ratio": _values_percentiles(promised_ratios) or None,
            "window_s": [t0, t1],
            "links": len(rates),
            "rate_hz": rate_pct or None,
            "rate_vs_promised": ratio_pct or None,
            "latency_s": latency or None,
            # the deliveries from or to an agent a fault silenced or delayed, from its start
            "latency_s_not_judged": percentiles(self._latency_not_judged) or None,
            "delay_s_promised": p.delay_s,
            "latency_bound_s": bound,
            "poses_used": self.deliveries,
        }
        if nothing_judged is None and span > 0 and len(ids) < 2 and not (had & p.faulted):
            # one UAV (or none) exchanging: no link, nothing to vouch for (a review: a
            # 1-UAV run read `ok` over 0 links); a fault's silence is the experiment's
            nothing_judged = (f"no link to judge: {len(ids)} UAV(s) exchanged poses in the "
                              "swarming window")
        promised = span * p.exchange_hz
        if nothing_judged is None and ids and 0 < promised < 1.0:
            # a review: a 0.1 s window (no pose could be due on a link) read `ok` at 0 Hz
            nothing_judged = (f"the swarming window ({span:g} s) is too short for a pose on "
                              f"a link at {p.exchange_hz:g} Hz: the exchange is not judged")
        self._nothing_judged = nothing_judged
        edge = 1.0 / promised if promised > 0 else 1.0
        out["rate_edge_allowance"] = edge
        out["changed_live"] = sorted(p.changed_live) or None
        rate_judged = not p.changed_live & RATE_KEYS
        latency_judged = not p.changed_live & LATENCY_KEYS
        if ratio_pct and rate_judged:
            allowed = _values_percentiles(credited)
            if allowed["p5"] < RATE_P5_MIN or allowed["p50"] < RATE_MEDIAN_MIN:
                dr = _values_percentiles(promised_ratios)
                reasons.append(
                    f"exchange rate {rate_pct['p50']:.2f} Hz median, {rate_pct['p5']:.2f} Hz "
                    f"p5 per link, {100 * ratio_pct['p50']:.0f}% (median), "
                    f"{100 * ratio_pct['p5']:.0f}% (p5) of the promise: {p.exchange_hz:g} Hz "
                    "times each link's netem delivery ratio ("
                    + (f"median {dr['p50']:.2f})" if dr else "none: nothing offered)"))
        if latency_judged and bound is not None and latency and latency["p99"] > bound + 1e-9:
            reasons.append(f"latency to use {latency['p99']:.3f} s at p99 > "
                           f"{bound:.3f} s (delay {p.delay_s:g} s + jitter + one frame"
                           f"{' + relay allowance' if p.clock == 'realtime' else ''})")
        return out


def assess(promise: Promise, deliveries: Iterable[Delivery], steps: Iterable[Step],
           world: World = World(), relay: Relay | None = None,
           link_ratio: Mapping[tuple[int, int], float | None] | None = None) -> dict[str, Any]:
    """The ``fidelity`` section from whole lists of records."""
    acc = FidelityAccumulator(promise)
    for d in deliveries:
        acc.add_delivery(d)
    for s in steps:
        acc.add_step(s)
    return acc.result(world, relay, link_ratio)


INCOMPLETE_REASON = "the run did not complete"
#: instead, for a damaged log without the run's end: the run may have completed
NO_END_REASON = "the log holds no end of the run"


def degrade(fidelity: dict[str, Any] | None, *reasons: str) -> None:
    """Something the run measured is not whole: an ``ok`` verdict becomes ``degraded``
    (the others stay) and ``reasons`` are added to its reasons."""
    if not fidelity:
        return
    if fidelity.get("verdict") == "ok":
        fidelity["verdict"] = "degraded"
    fidelity.setdefault("reasons", []).extend(reasons)


def mark_incomplete(fidelity: dict[str, Any], sim_s: float, planned_s: float,
                    log_damaged: bool = False) -> None:
    """A run that did not complete: its timing verdict can speak only for the frames that
    ran, so an ``ok`` becomes ``incomplete`` (``degraded`` and ``unknown`` stay) and the
    reasons say how far it got (once per section). ``log_damaged``: a damaged log that
    shows no end, which says the log cannot tell, not that the run stopped."""
    reasons = fidelity.setdefault("reasons", [])
    head = NO_END_REASON if log_damaged else INCOMPLETE_REASON
    if any(r.startswith(head) for r in reasons):
        return
    if fidelity.get("verdict") == "ok":
        fidelity["verdict"] = "incomplete"
    reasons.append(
        f"{NO_END_REASON} (its summary may be in what was lost): whether it completed is "
        f"not in it (the log ends at sim time {sim_s:.1f} of {planned_s:.1f} s)" if log_damaged
        else f"{INCOMPLETE_REASON} (sim time {sim_s:.1f} of {planned_s:.1f} s): the verdict "
        "covers only the frames that ran")


def live_reasons(clock: str, frames: int, overruns: int, rtf: float | None, late_steps: int,
                 skipped_steps: int, relay_late_p99_s: float | None, late_answers: int = 0,
                 answers: int = 0) -> list[str]:
    """The part of the verdict a live view can tell from the newest clock, refs and
    netem statistics (the dashboard header); the report's section has the rest."""
    reasons = []
    if late_steps or skipped_steps:
        reasons.append(f"steps {late_steps} late, {skipped_steps} skipped")
    if clock == "realtime":
        if frames and overruns > OVERRUN_FRACTION_MAX * frames:
            reasons.append(f"{overruns} overruns")
        # (as RTF, after 10 frames: one late answer among a frame's first few is no verdict)
        if frames > 10 and late_answers > LATE_ANSWER_FRACTION_MAX * answers:
            reasons.append(f"{late_answers} late answers")
        if rtf is not None and frames > 10 and rtf < RTF_MIN:
            reasons.append(f"RTF {rtf:.2f}")
        if relay_late_p99_s is not None and relay_late_p99_s > RELAY_LATE_P99_MAX_S:
            reasons.append(f"relay late {1e3 * relay_late_p99_s:.0f} ms p99")
    elif overruns:
        reasons.append(f"{overruns} overruns")
    return reasons


def summary_line(f: Mapping[str, Any] | None) -> str:
    """One line for the printed summary and the dashboard header."""
    if not f:
        return "fidelity: n/a"
    parts = [f"fidelity {f['verdict']}"]
    ex = f.get("exchange")
    changed = set((ex or {}).get("changed_live") or ())
    if ex and ex.get("rate_hz"):
        promise = (f"of {ex['rate_hz_promised']:g} Hz" if not changed & RATE_KEYS else
                   "not judged: rate_hz changed live")
        parts.append(f"exchange {ex['rate_hz']['p50']:.2f} Hz p50 "
                     f"({ex['rate_hz']['p5']:.2f} p5) {promise}")
    elif ex is not None and not ex.get("links") and f.get("not_judged"):
        # every agent silenced by a fault on purpose: `ok` vouches for the rest (a review:
        # the line read plain `ok`, as if the exchange had been checked)
        parts.append("exchange not judged: every agent's links silenced by a fault")
    if ex and ex.get("latency_s"):
        bound = (f"delay {ex['delay_s_promised']:g} s" if not changed & LATENCY_KEYS else
                 "not judged: " + ", ".join(sorted(changed & LATENCY_KEYS)) + " changed live")
        parts.append(f"latency p99 {ex['latency_s']['p99']:.3f} s ({bound})")
    ctl = f.get("control") or {}
    if ctl.get("late_steps") or ctl.get("skipped_steps"):
        parts.append(f"late/skipped steps {ctl['late_steps']}/{ctl['skipped_steps']}")
    relay = f.get("relay")
    if relay and relay.get("late_p99_s") is not None:
        parts.append(f"relay late p99 {1e3 * relay['late_p99_s']:.1f} ms")
    world = f.get("world") or {}
    if world.get("overruns"):
        parts.append(f"overruns {world['overruns']}")
    if f.get("reasons"):
        parts.append("; ".join(f["reasons"]))
    return " | ".join(parts)
