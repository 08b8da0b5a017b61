#!/usr/bin/env python3
"""Median order psi around a fault, per cell of a finished fault experiment.

Example (docs/experiments.md, "Faults"):
    swarmemu experiment experiments/faults.toml --out runs/faults
    .venv/bin/python scripts/fault_plot.py runs/faults docs/img/faults_median_psi.png

Reads OUT/experiment.json and every run's report.json (its 1 Hz ``order_series`` and
its first ``faults`` entry); the time axis is the time from the fault's start. Cells
without a fault (a baseline) are aligned on the start time of the other cells' faults.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

BEFORE_S, AFTER_S = 20.0, 70.0


def series(out: Path) -> dict[str, list[list[float]]]:
    """cell name -> one psi slice per run (1 Hz, from BEFORE_S before the fault)."""
    header = json.loads((out / "experiment.json").read_text())
    runs: dict[str, list[dict]] = {}
    starts: list[float] = []
    for cell in header["cells"]:
        for seed in header["seeds"]:
            path = out / "runs" / cell["name"] / str(seed) / "report.json"
            if not path.is_file():
                continue
            r = json.loads(path.read_text())
            runs.setdefault(cell["name"], []).append(r)
            if r.get("faults"):
                starts.append(float(r["faults"][0]["start_s"]))
    if not starts:
        raise SystemExit(f"{out}: no run with a fault")
    common = min(starts)
    out_series: dict[str, list[list[float]]] = {}
    for name, reports in runs.items():
        for r in reports:
            start = float(r["faults"][0]["start_s"]) if r.get("faults") else common
            offset = float(r.get("swarming_start_s", 0.0))  # order_series: swarming time
            out_series.setdefault(name, []).append(
                [p for t, p in r["order_series"]
                 if start - BEFORE_S - 1e-9 <= t + offset <= start + AFTER_S + 1e-9])
    return out_series


def plot(cells: dict[str, list[list[float]]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, runs in cells.items():
        n = min(len(x) for x in runs)
        med = np.median(np.array([x[:n] for x in runs]), axis=0)
        ax.plot(np.arange(n) - BEFORE_S, med, label=f"{name} ({len(runs)} seeds)")
    ax.axvline(0.0, color="k", lw=0.8, ls=":")
    ax.set_xlabel("time from the fault's start (s)")
    ax.set_ylabel("median order psi over seeds")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="the experiment's output folder")
    p.add_argument("png", type=Path, help="figure to write")
    p.add_argument("--title", default="the flock around one fault (median over seeds)")
    args = p.parse_args()
    plot(series(args.out), args.png, args.title)
    print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
