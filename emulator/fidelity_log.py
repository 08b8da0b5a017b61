"""Adapter: today's log messages -> the plain records of :mod:`emulator.fidelity`.

Kept apart from the science so that a change of how deliveries are logged changes only
this file. Today an agent's ``ref`` lists the poses its step received (sender, sequence
number, on-air time: netem's ``rx.tx_s``), so the ref alone gives each delivery's
transmission and use; ``clock`` / ``summary`` give the world's pacing and the last
``netem_stats`` the relay's lateness (realtime) and each link's delivery ratio.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from emulator.config import Scenario
from emulator.fidelity import FidelityAccumulator, Promise, Relay, Step, World
from emulator.protocol import Clock, NetemStats, Ref, Summary


def promise_of(sc: Scenario) -> Promise:
    net = sc.network
    start = sc.run.hover_s
    return Promise(clock=sc.run.clock, sensing=sc.sensing.mode, frame_s=sc.run.frame_s,
                   control_hz=sc.flocking.control_hz, rate_hz=net.rate_hz,
                   delay_s=net.delay_s, jitter_s=net.jitter_s, jitter_dist=net.jitter_dist,
                   bandwidth_limited=net.bandwidth_Bps > 0 or net.medium_bandwidth_Bps > 0,
                   window_s=(start, start + sc.run.duration_s), n_agents=sc.swarm.n)


class FidelityLog:
    """Feed it the messages of a run (live or from the MCAP file) in log order."""

    def __init__(self, scenario: Scenario) -> None:
        self.acc = FidelityAccumulator(promise_of(scenario))
        self.lists_rx = False  # some ref listed its receptions (logs before issue 8 do not)
        #: the log may predate refs that list their receptions (formats 2 and 3; format 4,
        #: 17 Dec on, always has them): only then is "no ref lists any" taken for that (a
        #: review: a 0.1 s window whose poses came after the last step read `degraded`
        #: with that reason, or `unknown`, by the seed). A live run's own builder: False
        self.refs_may_omit_rx = False
        self.changed_live: set[str] = set()  # [network] keys a live `netem set` changed

    def netem_changed(self, keys: Any) -> None:
        """A live `netem set` changed these [network] keys (netem's ``netem`` event)."""
        self.changed_live.update(str(k).removeprefix("network.") for k in keys)

    def silence(self, agents: Any, since_s: float) -> None:
        """A fault that silences or delays ``agents`` started at sim time ``since_s``."""
        self.acc.silence(agents, since_s)

    def add_ref(self, ref: Ref) -> None:
        acc = self.acc
        self.lists_rx = self.lists_rx or bool(ref.rx_src)
        acc.add_deliveries(ref.id, ref.rx_src, ref.rx_seq, ref.rx_tx_s, ref.t)
        acc.add_step(Step(agent=ref.id, k=ref.k, t=ref.t, input_age_max_s=ref.input_age_max_s,
                          late_steps=ref.late_steps, skipped_steps=ref.skipped_steps))

    def result(self, last_t: float, clock: Clock | None, summary: Summary | None,
               netem: NetemStats | None, rtf: float | None,
               late_answers_logged: bool = True, answers_due_logged: bool = True,
               faulted: frozenset[int] = frozenset(),
               lost: frozenset[int] | None = None) -> dict[str, Any]:
        """``late_answers_logged``: False for a log whose clocks predate the world's count
        of late answers (then null in the report, and not judged); no clock at all counts
        nothing either. ``answers_due_logged``: False for one whose clocks count them but
        not the answers they were among (then the refs in the log stand for those).
        ``lost``: the agents lost (default: the summary's)."""
        p = self.acc.promise
        t0, t1 = p.window_s
        if lost is None:  # the summary's word; without it, the caller's (its lost events)
            lost = frozenset(summary.lost) if summary else frozenset()
        # ``faulted``: agents a fault silenced on purpose (emulator.faults.silenced_agents):
        # what they did not send or step is the experiment, not the emulator failing it
        self.acc.promise = dataclasses.replace(
            p, window_s=(t0, max(t0, min(t1, last_t + p.frame_s))), excluded=lost,
            faulted=frozenset(faulted), changed_live=frozenset(self.changed_live))
        frames = summary.frames if summary else (clock.k + 1 if clock else 0)
        world = World(frames=frames, overruns=clock.overruns if clock else 0, rtf=rtf,
                      nice=summary.nice if summary else None,
                      late_answers=clock.late_answers
                      if clock is not None and late_answers_logged else None,
                      answers_due=clock.answers_due
                      if clock is not None and late_answers_logged and answers_due_logged
                      else None)
        relay = None
        ratios = None
        if netem is not None:
            tot = netem.totals
            if "relay_late_p99_s" in tot:
                relay = Relay(late_p50_s=tot.get("relay_late_p50_s"),
                              late_p99_s=tot.get("relay_late_p99_s"),
                              late_max_s=tot.get("relay_late_max_s"),
                              deliveries=int(tot.get("relay_deliveries", 0)),
                              nice=_int_or_none(tot.get("nice")))
            ratios = {}
            for key, link in netem.links.items():
                src, _, dst = key.partition("->")
                # the swarming window's own (a log from before it: the whole run's)
                ratios[(int(src), int(dst))] = link.get("window_delivery_ratio",
                                                        link.get("delivery_ratio"))
        try:
            out = self.acc.result(world, relay, ratios)
        finally:
            self.acc.promise = p
        delivered = int(netem.totals.get("delivered", 0)) if netem is not None else 0
        if (out["exchange"] is not None and self.refs_may_omit_rx and not self.lists_rx
                and delivered > 0):
            # netem delivered poses but no ref lists any: a log from before refs did
            out["exchange"] = None
            out["reasons"] = [r for r in out["reasons"] if not r.startswith(("exchange", "latency"))]
            out["reasons"].append("exchange not measurable: the refs in this log do not list "
                                  "their receptions")
            out["verdict"] = "unknown" if len(out["reasons"]) == 1 else "degraded"
        return out


def _int_or_none(x: Any) -> int | None:
    return x if type(x) is int else None
