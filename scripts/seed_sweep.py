#!/usr/bin/env python3
"""Run a scenario over many seeds (and both smoothing forms) and tabulate the outcomes.

Example: .venv/bin/python scripts/seed_sweep.py scenarios/thesis_exchange.toml --seeds 1-20
Writes OUT/sweep.json and prints a markdown table (docs/experiments.md sections 1-3 used it).

Superseded by `swarmemu experiment` (parallel, resumable, with CIs and plots), e.g.
`swarmemu experiment experiments/smoothing.toml`; kept because
scripts/netem_sweep_report.py reads the folder layout this script writes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("scenario")
    p.add_argument("--seeds", default="1-20")
    p.add_argument("--smoothing", default="thesis,code")
    p.add_argument("--out", type=Path, default=Path("runs/sweep"))
    p.add_argument("--set", dest="overrides", action="append", default=[])
    args = p.parse_args()
    rows = []
    for form in args.smoothing.split(","):
        for seed in parse_seeds(args.seeds):
            out = args.out / f"{form}-{seed}"
            cmd = [sys.executable, "-m", "emulator.cli", "run", args.scenario, "--seed", str(seed),
                   "--set", f'flocking.smoothing="{form}"', "--out", str(out), "--quiet", "--json"]
            for o in args.overrides:
                cmd += ["--set", o]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"seed {seed} {form}: failed: {proc.stderr[-500:]}", file=sys.stderr)
                continue
            r = json.loads(proc.stdout)
            row = {"smoothing": form, "seed": seed, "mu": r["order_steady_state"],
                   "t_star": r["settling_time_s"], "groups": r["groups_final"],
                   "min_distance_m": r["min_distance_m"], "collisions": r["collisions"],
                   "rtf": r["rtf"], "flock_speed_mps": r["flock_speed_mps"],
                   "blind_spot_fraction": r.get("blind_spot_fraction", 0.0),
                   "delivery_ratio": ((r.get("network") or {}).get("totals") or {}).get("delivery_ratio")}
            rows.append(row)
            print(json.dumps(row), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sweep.json").write_text(json.dumps(rows, indent=1))
    print("\n| smoothing | runs | mu >= 0.9 | median mu | mu IQR | median t* (s) | t* IQR | "
          "groups at end (1/2/3+) | collisions |")
    print("|---|---|---|---|---|---|---|---|---|")
    for form in args.smoothing.split(","):
        rs = [r for r in rows if r["smoothing"] == form]
        if not rs:
            continue
        mus = sorted(r["mu"] for r in rs)
        ts = sorted(r["t_star"] for r in rs)
        q = lambda v: statistics.quantiles(v, n=4) if len(v) > 1 else [v[0]] * 3  # noqa: E731
        g = [sum(1 for r in rs if r["groups"] == k) for k in (1, 2)]
        g.append(sum(1 for r in rs if r["groups"] >= 3))
        print(f"| {form} | {len(rs)} | {sum(m >= 0.9 for m in mus)} | {statistics.median(mus):.3f} "
              f"| {q(mus)[0]:.3f}-{q(mus)[2]:.3f} | {statistics.median(ts):.0f} | "
              f"{q(ts)[0]:.0f}-{q(ts)[2]:.0f} | {g[0]}/{g[1]}/{g[2]} | "
              f"{sum(r['collisions'] for r in rs)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
