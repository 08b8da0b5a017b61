#!/usr/bin/env python3
"""Tabulate and plot the loss / delay sweep of docs/experiments.md section 2.

Reads DIR/loss-*/ and DIR/delay-*/ as written by scripts/seed_sweep.py (one report.json
per run), writes OUT_JSON (the rows), prints the markdown table and saves the figure.

Example: .venv/bin/python scripts/netem_sweep_report.py runs/netsweep \\
    --json docs/data/netem_sweep_loss_delay.json --png docs/img/netem_mu_vs_loss_delay.png
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def rows_of(root: Path) -> list[dict]:
    rows = []
    for folder in sorted(root.iterdir()):
        kind, _, value = folder.name.partition("-")
        if kind not in ("loss", "delay"):
            continue
        for report_path in sorted(folder.glob("*/report.json")):
            r = json.loads(report_path.read_text())
            tot = (r.get("network") or {}).get("totals") or {}
            fid = (r.get("fidelity") or {}).get("exchange") or {}
            rows.append({
                "kind": kind, "value": float(value), "seed": r["seed"],
                "mu": r["order_steady_state"], "t_star": r["settling_time_s"],
                "groups": r["groups_final"], "min_distance_m": r["min_distance_m"],
                "collisions": r["collisions"], "delivery_ratio": tot.get("delivery_ratio"),
                "latency_p50_s": tot.get("latency_p50_s"),
                # poses per second each source put on the air (the throttle's output)
                "released_hz_per_source": tot.get("released", 0) / (r["n_agents"]
                                                                    * r["sim_duration_s"]),
                "exchange_hz_p50": (fid.get("rate_hz") or {}).get("p50"),
            })
    # no impairment is both loss 0 and delay 0
    rows += [dict(r, kind="delay") for r in rows if r["kind"] == "loss" and r["value"] == 0.0]
    return sorted(rows, key=lambda x: (x["kind"] != "loss", x["value"], x["seed"]))


def table(rows: list[dict]) -> str:
    out = ["| impairment | value | mu per seed | mean mu | mean t* (s) | delivery ratio | "
           "released per source (Hz) | groups at end (1/2+) |", "|---|---|---|---|---|---|---|---|"]
    for kind in ("loss", "delay"):
        for value in sorted({r["value"] for r in rows if r["kind"] == kind}):
            rs = [r for r in rows if r["kind"] == kind and r["value"] == value]
            unit = " s" if kind == "delay" else ""
            out.append(
                f"| {kind} | {value:g}{unit} | {', '.join(format(r['mu'], '.3f') for r in rs)} | "
                f"{statistics.mean(r['mu'] for r in rs):.3f} | "
                f"{statistics.mean(r['t_star'] for r in rs):.0f} | "
                f"{statistics.mean(r['delivery_ratio'] for r in rs):.3f} | "
                f"{statistics.mean(r['released_hz_per_source'] for r in rs):.3f} | "
                f"{sum(r['groups'] == 1 for r in rs)}/{sum(r['groups'] > 1 for r in rs)} |")
    return "\n".join(out)


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, kind, label in ((axes[0], "loss", "Bernoulli loss probability"),
                            (axes[1], "delay", "constant delay (s)")):
        rs = [r for r in rows if r["kind"] == kind]
        values = sorted({r["value"] for r in rs})
        ax.scatter([r["value"] for r in rs], [r["mu"] for r in rs], s=18, alpha=0.6)
        ax.plot(values, [statistics.mean(r["mu"] for r in rs if r["value"] == v)
                         for v in values], label="mean of the seeds")
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(r"steady-state order $\bar\mu$")
    axes[0].set_ylim(min(0.9, min(r["mu"] for r in rows) - 0.01), 1.005)
    axes[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", type=Path)
    p.add_argument("--json", type=Path)
    p.add_argument("--png", type=Path)
    p.add_argument("--title", default="thesis_exchange, 4 UAVs, 2 Hz throttle, seeds 1, 2, 4")
    args = p.parse_args()
    rows = rows_of(args.root)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    if args.png:
        plot(rows, args.png, args.title)
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
