"""From per-run reports to results.csv, summary.json and summary.md (no I/O but the writers).

A row is one (cell, seed): every grid key, the seed, every metric, status, the run's
fidelity verdict, wall time and the error of a failed run. Metrics come from a run's report.json through the registry
:data:`METRICS` (name -> how to read it), so an unknown metric name lists the valid ones.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from emulator.errors import ConfigError
from emulator.experiment.spec import value_key
from emulator.experiment.stats import describe, rng_for


def _top(key: str) -> Callable[[Mapping[str, Any]], Any]:
    return lambda r: r.get(key)


def _delivery_ratio(r: Mapping[str, Any]) -> Any:
    return ((r.get("network") or {}).get("totals") or {}).get("delivery_ratio")


def _fault(key: str) -> Callable[[Mapping[str, Any]], Any]:
    """A field of the run's first fault entry (report ``faults``, docs/faults.md); None in
    a run without a fault. ``recovered`` reads as 1 (yes) or 0 (no), a number the summary
    can describe."""
    def read(r: Mapping[str, Any]) -> Any:
        faults = r.get("faults") or []
        if not faults:
            return None
        v = faults[0].get(key)
        return int(v) if isinstance(v, bool) else v
    return read


def _fidelity_ok(r: Mapping[str, Any]) -> Any:
    verdict = (r.get("fidelity") or {}).get("verdict")
    return None if verdict is None else int(verdict == "ok")


#: metric name -> (reader of a report, meaning)
METRICS: dict[str, tuple[Callable[[Mapping[str, Any]], Any], str]] = {
    "order_steady_state": (_top("order_steady_state"), "mean order over the last 100 s (mu)"),
    "order_steady_state_thesis_formula": (_top("order_steady_state_thesis_formula"),
                                          "mu by the thesis's printed formula"),
    "order_final": (_top("order_final"), "order at the last sample"),
    "settling_time_s": (_top("settling_time_s"), "t*: order stays above 0.95 mu from then on"),
    "groups_final": (_top("groups_final"), "connected groups at D_p at the end"),
    "collisions": (_top("collisions"), "pair contact onsets"),
    "min_distance_m": (_top("min_distance_m"), "smallest inter-UAV distance while swarming"),
    "flock_speed_mps": (_top("flock_speed_mps"), "mean speed at the end"),
    "blind_spot_fraction": (_top("blind_spot_fraction"), "frames with a neighbour in a blind spot"),
    "delivery_ratio": (_delivery_ratio, "netem delivered / offered"),
    "lost_agents": (lambda r: len(r.get("lost_agents") or []), "UAVs lost during the run"),
    "invalid_dropped": (_top("invalid_dropped"), "malformed messages dropped"),
    "rtf": (_top("rtf"), "real-time factor (wall-clock dependent)"),
    "fidelity_ok": (_fidelity_ok, "the run's fidelity verdict is ok (1) or not (0: degraded, unknown)"),
    "sim_duration_s": (_top("sim_duration_s"), "simulated time"),
    # the run's first fault (report "faults"; docs/faults.md has the windows)
    "fault_order_before": (_fault("order_before"), "first fault: mean psi over the 10 s before it"),
    "fault_order_min": (_fault("order_min"), "first fault: min psi from its start to 30 s after its end"),
    "fault_order_after": (_fault("order_after"), "first fault: mean psi over the 10 s up to 30 s after it"),
    "fault_recovered": (_fault("recovered"), "first fault: psi back to 0.9 x before and held 10 s (1 yes, 0 no, empty: the run ended too soon to tell)"),
    "fault_recovery_s": (_fault("recovery_s"), "first fault: time to that recovery"),
    "fault_groups_after": (_fault("groups_after"), "first fault: groups 30 s after it"),
}
MU = "order_steady_state"
STATUSES = ("ok", "failed", "interrupted", "pending")
#: the verdicts a completed run's report gives (emulator/fidelity.py; `incomplete` is
#: only a run's that did not complete, which the tables count failed)
VERDICTS = ("ok", "degraded", "unknown")


@dataclass(frozen=True)
class Fidelity:
    """A completed run's fidelity verdict and its reasons (report.json ``fidelity``)."""

    verdict: str
    reasons: tuple[str, ...] = ()


def fidelity_of(report: Mapping[str, Any]) -> Fidelity:
    """The verdict of a run's report; ``unknown`` when the report has none (it cannot
    vouch for what it does not say)."""
    f = report.get("fidelity")
    if not isinstance(f, Mapping) or not isinstance(f.get("verdict"), str):
        return Fidelity("unknown", ("report.json has no fidelity verdict",))
    return Fidelity(f["verdict"], tuple(str(r) for r in f.get("reasons") or ()))


def check_metrics(value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(m, str) for m in value):
        raise ConfigError(f"experiment.metrics: expected a non-empty list of metric names, got {value!r}")
    for m in value:
        if m not in METRICS:
            raise ConfigError(f"experiment.metrics: unknown metric {m!r}; accepted: "
                              + ", ".join(METRICS))
    if len(set(value)) != len(value):
        raise ConfigError(f"experiment.metrics: a metric is listed twice: {value!r}")
    # the success rate is read from mu, so mu is always a column
    return tuple(value) if MU in value else (MU, *value)


def metric_values(report: Mapping[str, Any], metrics: Sequence[str]) -> dict[str, Any]:
    out = {}
    for m in metrics:
        v = METRICS[m][0](report)
        out[m] = None if isinstance(v, float) and not math.isfinite(v) else v
    return out


@dataclass(frozen=True)
class Row:
    cell: str
    cell_index: int
    variant: str | None
    grid: tuple[tuple[str, Any], ...]
    seed: int
    status: str
    metrics: Mapping[str, Any]
    wall_s: float | None
    error: str = ""
    #: the grid values this run had, where they differ from the cell's (a fault target
    #: the cell shows as "random", drawn from the run's seed): results.csv's columns
    run_grid: tuple[tuple[str, Any], ...] | None = None
    #: a completed run's fidelity verdict (None for a run that did not complete)
    fidelity: Fidelity | None = None
    n_uavs: int | None = None  # the cell's swarm.n


def fidelity_counts(rows: Sequence[Row]) -> dict[str, int]:
    """Verdicts of the rows that have one: ok, degraded, unknown (and any other seen)."""
    counts = dict.fromkeys(VERDICTS, 0)
    for r in rows:
        if r.fidelity is not None:
            counts[r.fidelity.verdict] = counts.get(r.fidelity.verdict, 0) + 1
    return counts


def cell_label(row: Row) -> str:
    """A cell by its values (variant and grid), not its name: the name starts with the
    cell's index, which a grid value inserted before it changes."""
    return value_key({"variant": row.variant, "grid": dict(row.grid)})


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


def results_csv(rows: Sequence[Row], grid_keys: Sequence[str], metrics: Sequence[str],
                with_variant: bool) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["cell", *(["variant"] if with_variant else []), *grid_keys, "seed", *metrics,
                "status", "fidelity", "wall_s", "error"])
    for r in rows:
        g = dict(r.grid if r.run_grid is None else r.run_grid)
        w.writerow([r.cell, *([r.variant or ""] if with_variant else []),
                    *(_csv_value(g[k]) for k in grid_keys), r.seed,
                    *(_csv_value(r.metrics.get(m)) for m in metrics), r.status,
                    "" if r.fidelity is None else r.fidelity.verdict,
                    "" if r.wall_s is None else f"{r.wall_s:.2f}", r.error.replace("\n", " ")[:500]])
    return buf.getvalue()


def summarize(rows: Sequence[Row], metrics: Sequence[str], success_mu: float,
              bootstrap_seed: int = 0, resamples: int = 10000) -> list[dict[str, Any]]:
    """Per cell, in cell order: runs, outcomes, success rate, the fidelity verdicts of the
    runs that completed, and each metric's distribution. Each (cell, metric) bootstrap is
    seeded from ``bootstrap_seed``, the cell's values and the metric (a review: from the
    cell's name, whose index a grid value inserted before it changes)."""
    cells: dict[int, list[Row]] = {}
    for r in rows:
        cells.setdefault(r.cell_index, []).append(r)
    out = []
    for idx in sorted(cells):
        rs = cells[idx]
        ok = [r for r in rs if r.status == "ok"]
        flock = [r.seed for r in ok if r.metrics.get(MU) is not None and r.metrics[MU] >= success_mu]
        no_flock = [r.seed for r in ok if r.seed not in flock]
        first = rs[0]
        label = cell_label(first)
        out.append({
            "cell": first.cell, "index": idx, "variant": first.variant, "grid": dict(first.grid),
            "runs": len(rs), "ok": len(ok),
            "failed": sum(r.status == "failed" for r in rs),
            "not_run": sum(r.status in ("interrupted", "pending") for r in rs),
            "success": len(flock), "success_rate": (len(flock) / len(ok)) if ok else None,
            "success_mu": success_mu, "seeds_success": flock, "seeds_no_success": no_flock,
            "seeds_failed": [r.seed for r in rs if r.status == "failed"],
            # a run that completed at reduced fidelity ran and is counted above; its verdict
            # says where the emulation fell short (a review: `degraded` runs read plain ok)
            "fidelity": fidelity_counts(ok),
            "fidelity_not_ok": [{"seed": r.seed, "verdict": r.fidelity.verdict,
                                 "reasons": list(r.fidelity.reasons)}
                                for r in ok if r.fidelity is not None and r.fidelity.verdict != "ok"],
            "n_uavs": first.n_uavs,
            "metrics": {m: describe([r.metrics.get(m) for r in ok],
                                    rng_for(bootstrap_seed, label, m), resamples).to_dict()
                        for m in metrics},
        })
    return out


def _num(v: Any, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and abs(v) >= 100:
        return f"{v:.0f}"
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def _fidelity_cell(counts: Mapping[str, int]) -> str:
    """``ok`` when every completed run's verdict is, else the others counted: ``1 degraded``."""
    if not any(counts.values()):
        return "-"
    bad = [f"{n} {v}" for v, n in counts.items() if v != "ok" and n]
    return ", ".join(bad) if bad else "ok"


def _total_fidelity(summary: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    total: dict[str, int] = dict.fromkeys(VERDICTS, 0)
    for c in summary:
        for v, n in (c.get("fidelity") or {}).items():
            total[v] = total.get(v, 0) + n
    return total


def _seed_list(seeds: Sequence[int]) -> str:
    return ", ".join(str(s) for s in seeds) if seeds else "none"


def summary_markdown(summary: Sequence[Mapping[str, Any]], header: Mapping[str, Any],
                     metrics: Sequence[str], grid_keys: Sequence[str], with_variant: bool,
                     plots: Sequence[str] = ()) -> str:
    lines = [f"# Experiment `{header.get('name')}`", "",
             f"- file: `{header.get('file')}`; scenario: `{header.get('scenario')}`",
             f"- seeds: {header.get('seeds_text')}; cells: {len(summary)}; "
             f"runs: {sum(c['runs'] for c in summary)} "
             f"(ok {sum(c['ok'] for c in summary)}, failed {sum(c['failed'] for c in summary)}, "
             f"not run {sum(c['not_run'] for c in summary)}); fidelity of the ok runs (each "
             "report's verdict): " + ", ".join(f"{v} {n}" for v, n in _total_fidelity(summary).items()),
             f"- clock: {header.get('clock')}; swarmemu {header.get('swarmemu_version')}",
             f"- success: mu >= {summary[0]['success_mu'] if summary else 0.9}; each metric: "
             "median [IQR] (bootstrap 95% CI of the median), over the runs that completed", ""]
    cols = ["cell", *(["variant"] if with_variant else []), *grid_keys, "runs", "success",
            "fidelity", *metrics, "seeds without success"]
    lines.append("| " + " | ".join(cols) + " |")
    lines.append("|" + "---|" * len(cols))
    for c in summary:
        rate = "-" if c["success_rate"] is None else f"{c['success']}/{c['ok']} ({c['success_rate']:.0%})"
        if c.get("n_uavs") == 1 and c["success_rate"] is not None:
            rate += " (1 UAV)"
        runs = f"{c['ok']}/{c['runs']}" + (f", {c['failed']} failed" if c["failed"] else "")
        cells = [c["cell"], *([c["variant"] or ""] if with_variant else []),
                 *(_csv_value(c["grid"][k]) for k in grid_keys), runs, rate,
                 _fidelity_cell(c["fidelity"])]
        for m in metrics:
            d = c["metrics"][m]
            if d["n"] == 0:
                cells.append("-")
            else:
                lo, hi = d["ci95"]
                ci = "(one run: no CI)" if lo is None or hi is None else f"({_num(lo)}-{_num(hi)})"
                cells.append(f"{_num(d['median'])} [{_num(d['q1'])}, {_num(d['q3'])}] {ci}")
        # no run completed: no seed to name (a review: "none" read as every seed flocked)
        cells.append(_seed_list(c["seeds_no_success"]) if c["ok"] else "-")
        lines.append("| " + " | ".join(cells) + " |")
    failed = [(c["cell"], s) for c in summary for s in c["seeds_failed"]]
    if failed:
        lines += ["", "Failed runs (error in `runs/<cell>/<seed>/error.txt` and results.csv): "
                  + ", ".join(f"{cell} seed {s}" for cell, s in failed)]
    low = [(c["cell"], f) for c in summary for f in c.get("fidelity_not_ok", ())]
    if low:
        lines += ["", "Runs that completed at reduced fidelity (they are in the tables above; "
                  "`runs/<cell>/<seed>/report.json` `fidelity` has the details): "
                  + "; ".join(f"{cell} seed {f['seed']}: {f['verdict']}"
                              + (f" ({', '.join(f['reasons'])})" if f["reasons"] else "")
                              for cell, f in low)]
    single = [c["cell"] for c in summary if c.get("n_uavs") == 1]
    if single:
        lines += ["", "One UAV: " + ", ".join(single) + " (its order is 1 by definition, one "
                  "heading, so mu >= success_mu there says nothing about flocking)"]
    if plots:
        lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(lines) + "\n"
