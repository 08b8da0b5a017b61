#!/usr/bin/env python3
"""The flock's response to single faults over many seeds (docs/experiments.md, "Faults").

Example: .venv/bin/python scripts/fault_sweep.py --seeds 1-10 --jobs 2
Runs scenarios/thesis_exchange.toml with swarm.n = 6 and one fault per run (crash,
10 s freeze, 20 s radio mute, 30 s partition into halves, 30 s spoofer) at t = 160 s
(150 s into swarming), the target drawn from the run seed; a fault-free baseline too.
Writes OUT/fault_sweep.json and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
AT_S = 160.0
FAULTS = {
    "none": "",
    "crash": 'kind = "crash"\ntarget = "random"\n',
    "freeze": 'kind = "freeze"\ntarget = "random"\nduration_s = 10.0\n',
    "radio_mute": 'kind = "radio"\ntarget = "random"\nduration_s = 20.0\nmute = "both"\n',
    "partition": 'kind = "partition"\nduration_s = 30.0\ngroups = [[0, 1, 2], [3, 4, 5]]\n',
    "spoof": 'kind = "spoof"\ntarget = "random"\nduration_s = 30.0\noffset_m = [5.0, 0.0]\n',
}


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def scenario_text(kind: str, duration_s: float) -> str:
    base = (ROOT / "scenarios" / "thesis_exchange.toml").read_text()
    base = base.replace("n = 4", "n = 6").replace("duration_s = 240.0",
                                                  f"duration_s = {duration_s}")
    base = base.replace('name = "thesis_exchange"', f'name = "fault_{kind}"')
    if FAULTS[kind]:
        base += f"\n[[faults]]\nat_s = {AT_S}\n" + FAULTS[kind]
    return base


def one(kind: str, seed: int, out: Path, duration_s: float) -> dict | None:
    run_dir = out / f"{kind}-{seed}"
    run_dir.mkdir(parents=True, exist_ok=True)
    sc = run_dir / "input.toml"
    sc.write_text(scenario_text(kind, duration_s))
    cmd = [sys.executable, "-m", "emulator.cli", "run", str(sc), "--seed", str(seed), "--out",
           str(run_dir), "--quiet", "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        print(f"{kind} seed {seed}: failed: {proc.stderr[-500:]}", file=sys.stderr)
        return None
    r = json.loads(proc.stdout)
    row = {"kind": kind, "seed": seed, "mu": r["order_steady_state"],
           "groups_final": r["groups_final"], "collisions": r["collisions"],
           "lost": r["lost_agents"], "wall_s": r["wall_duration_s"],
           "fault": r["faults"][0] if r["faults"] else None,
           # psi at 1 Hz from 10 s before the fault to 70 s after (the baseline's too)
           "psi": [p for t, p in r["order_series"] if AT_S - 20 <= t + 10.0 <= AT_S + 70]}
    print(json.dumps(row), flush=True)
    return row


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for kind in FAULTS:
        series = [r["psi"] for r in rows if r["kind"] == kind]
        if not series:
            continue
        n = min(len(x) for x in series)
        med = np.median(np.array([x[:n] for x in series]), axis=0)
        t = np.arange(n) - 20.0  # the slice starts 20 s before the fault
        ax.plot(t, med, label=f"{kind} ({len(series)} seeds)")
    ax.axvline(0.0, color="k", lw=0.8, ls=":")
    ax.set_xlabel("time from the fault's start (s)")
    ax.set_ylabel("median order psi over seeds")
    ax.set_title("thesis_exchange, 6 UAVs: the flock around one fault at t = 160 s")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", default="1-10")
    p.add_argument("--kinds", default=",".join(FAULTS))
    p.add_argument("--duration", type=float, default=240.0, help="swarming time (s)")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("runs/fault_sweep"))
    p.add_argument("--analyse", type=Path, metavar="JSON",
                   help="only tabulate (and plot, with --plot) an earlier fault_sweep.json")
    p.add_argument("--plot", type=Path, metavar="PNG", help="median psi around the fault")
    args = p.parse_args()
    if args.analyse:
        rows = json.loads(args.analyse.read_text())
    else:
        jobs = [(k, s) for k in args.kinds.split(",") for s in parse_seeds(args.seeds)]
        with ThreadPoolExecutor(args.jobs) as pool:
            rows = [r for r in pool.map(lambda ks: one(ks[0], ks[1], args.out, args.duration),
                                        jobs) if r is not None]
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "fault_sweep.json").write_text(json.dumps(rows, indent=1))
    if args.plot:
        plot(rows, args.plot)

    def med(v: list) -> str:
        v = [x for x in v if x is not None]
        return f"{statistics.median(v):.2f}" if v else "-"
    print("\n| fault | runs | order before | order min | order after | recovered | "
          "median recovery (s) | groups after (1/2/3+) | collisions | lost |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind in args.kinds.split(","):
        rs = [r for r in rows if r["kind"] == kind and r["fault"]]
        if not rs:
            continue
        f = [r["fault"] for r in rs]
        g = [sum(1 for x in f if x["groups_after"] == k) for k in (1, 2)]
        g.append(sum(1 for x in f if (x["groups_after"] or 0) >= 3))
        print(f"| {kind} | {len(rs)} | {med([x['order_before'] for x in f])} | "
              f"{med([x['order_min'] for x in f])} | {med([x['order_after'] for x in f])} | "
              f"{sum(1 for x in f if x['recovered'])}/{len(f)} | "
              f"{med([x['recovery_s'] for x in f])} | {g[0]}/{g[1]}/{g[2]} | "
              f"{sum(x['collisions_during'] for x in f)} | "
              f"{sum(len(x['lost_agents']) for x in f)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
