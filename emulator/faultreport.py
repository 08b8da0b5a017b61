"""``report.json`` ``faults``: one entry per fault, from the log alone (pure).

Inputs are what the report builder collects from the truth stream and the events:
the 1 Hz order series, new collisions by time, groups at 1 Hz, ``lost`` events and the
world's ``fault`` events (whose ``data`` carry fault id, phase, kind, targets, t).

Definitions (docs/faults.md):
- ``order_before``: mean psi over the samples in [start - 10 s, start) (how many:
  ``order_before_samples``);
- ``order_min``: min psi over [start, end + 30 s] (end = the run's end for a fault
  that does not end);
- ``recovered``: psi back to >= 0.9 x order_before and held for 10 s, counted from
  the fault's end (its start for a crash or a fault without end); ``recovery_s`` is
  the time from that reference to the first sample of the held stretch; None (not
  judged) when the run ends before one hold fits after the reference;
- ``order_after``: mean psi over the 10 s up to ``t_after`` = reference + 30 s (or the
  run's last sample);
- ``groups_after``: connected groups (links within D_p) at ``t_after``;
- ``collisions_during``: new UAV-UAV contacts between start and end;
- ``lost_agents``: agents lost from start to end + 30 s, whatever the cause (a window,
  not an attribution: with overlapping faults a loss may be another's).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

BEFORE_S = 10.0
AFTER_S = 30.0
HOLD_S = 10.0
RECOVER_FRACTION = 0.9


def _mean(values: Sequence[float]) -> float | None:
    return sum(values) / len(values) if values else None


def fault_entries(fault_events: Sequence[Mapping[str, Any]],
                  order: Sequence[tuple[float, float | None]],
                  collisions: Sequence[tuple[float, int]], groups: Sequence[tuple[float, int]],
                  lost: Sequence[tuple[float, int]], last_t: float) -> list[dict[str, Any]]:
    """``order``: (absolute sim time, psi or None: missing) at 1 Hz; ``collisions``: (t, new contacts);
    ``groups``: (t, groups); ``lost``: (t, agent id); ``last_t``: the run's last frame."""
    starts: dict[int, Mapping[str, Any]] = {}
    ends: dict[int, float] = {}
    for d in fault_events:
        fid = d.get("fault")
        if not isinstance(fid, int):
            continue
        if d.get("phase") == "start":
            starts.setdefault(fid, d)
        elif d.get("phase") == "end":
            ends.setdefault(fid, float(d["t"]))
    out = []
    for fid in sorted(starts):
        d = starts[fid]
        start = float(d["t"])
        end = ends.get(fid)
        stop = end if end is not None else last_t
        ref = start if (d["kind"] == "crash" or end is None) else end
        t_after = min(ref + AFTER_S, last_t)
        before_samples = [p for t, p in order if start - BEFORE_S - 1e-9 <= t < start - 1e-9
                          and p is not None]
        before = _mean(before_samples)
        during = [p for t, p in order if start - 1e-9 <= t <= stop + AFTER_S + 1e-9
                  and p is not None]
        recovered: bool | None = None
        recovery_s: float | None = None
        series = [(t, p) for t, p in order if t >= ref - 1e-9]
        # the run ends before one hold could fit after the reference time: not judged,
        # null (a review: "did not recover" of a run that ended 5 s after the fault)
        if before is not None and series and series[-1][0] >= ref + HOLD_S - 1e-9:
            recovered = False
            level = RECOVER_FRACTION * before
            for i, (t0, _) in enumerate(series):
                held = [p for t, p in series[i:] if t <= t0 + HOLD_S + 1e-9]
                if series[-1][0] < t0 + HOLD_S - 1e-9:
                    break  # not enough run left to hold
                # (a missing sample, None, holds nothing: the log lost its frames)
                if all(p is not None and p >= level for p in held):
                    # to 1 ns as the frame times (a review: 2.0999999999999996)
                    recovered, recovery_s = True, round(t0 - ref, 9)
                    break
        g_after = [g for t, g in groups if t <= t_after + 1e-9]
        out.append({
            "fault": fid, "kind": d["kind"], "targets": list(d.get("targets", [])),
            # the targets gone before it started (lost, or fallen out of the world): it
            # acted on none of them (a review: a gust "on" a crashed UAV read as any fault)
            "targets_gone": list(d.get("gone", [])),
            "live": bool(d.get("live", False)), "params": dict(d.get("params", {})),
            # frame times to 1 ns: 8.2, not 8.200000000000001 (a review)
            "start_s": round(start, 9), "end_s": None if end is None else round(end, 9),
            # 0: until the end by design; end_s null with duration_s > 0: it outlasted the run
            "duration_s": d.get("duration_s"),
            "order_before": before,
            # fewer than 10 when swarming began less than 10 s before the fault (a review)
            "order_before_samples": len(before_samples),
            "order_min": min(during) if during else None,
            "order_after": _mean([p for t, p in order if p is not None
                                  and t_after - HOLD_S - 1e-9 <= t <= t_after + 1e-9]),
            "recovered": recovered, "recovery_s": recovery_s,
            "groups_after": g_after[-1] if g_after else None,
            "collisions_during": sum(c for t, c in collisions if start - 1e-9 <= t <= stop + 1e-9),
            "lost_agents": sorted({a for t, a in lost
                                   if start - 1e-9 <= t <= stop + AFTER_S + 1e-9}),
        })
    return out
