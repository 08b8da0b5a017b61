"""Deployment costs on the lockstep frame (docs/deploy.md quotes the numbers):

    python scripts/bench_deploy.py secure [--repeat 3]   # --secure (usrpwd + ACL) vs plain
    python scripts/bench_deploy.py hops   [--repeat 3]   # two routers (netns) vs one; root

Each repetition alternates the two variants (so load drifts hit both alike) and prints the
world's wall time per frame and its mean wait for the agents' answers per frame
(``frame_timing.wait_agents_per_frame_s``: agents' compute + the Zenoh round trips).
4 agents, thesis_exchange, 60 s of sim time (620 frames) per run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
SET = ["--set", "run.duration_s=60", "--set", "run.hover_s=2", "--set", "swarm.n=4"]


def _per_frame(report: dict) -> tuple[float, float]:
    frames = round(report["sim_duration_s"] / 0.1)
    return report["wall_duration_s"] / frames, report["frame_timing"]["wait_agents_per_frame_s"]


def _run(out: Path, run_id: str, *extra: str) -> dict:
    cmd = [sys.executable, "-m", "emulator.cli", "run", str(ROOT / "scenarios" / "thesis_exchange.toml"),
           "--out", str(out), "--run-id", run_id, "--quiet", "--json", *SET, *extra]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "SWARMEMU_FRESH_PORT": "1"})
    if proc.returncode != 0:
        raise SystemExit(proc.stderr[-2000:])
    return json.loads(proc.stdout)


def secure(repeat: int, tmp: Path) -> dict[str, list[tuple[float, float]]]:
    res: dict[str, list[tuple[float, float]]] = {"plain": [], "secure": []}
    for i in range(repeat):
        for name, extra in (("plain", ()), ("secure", ("--secure",))):
            res[name].append(_per_frame(_run(tmp / f"{name}{i}", f"bench-{name}-{i}", *extra)))
    return res


def hops(repeat: int, tmp: Path) -> dict[str, list[tuple[float, float]]]:
    from test_hosts import netns_pair, two_host_run

    from emulator.report import report_from_mcap

    res: dict[str, list[tuple[float, float]]] = {"one router": [], "two routers": []}
    with netns_pair(f"b{os.getpid() % 10000}") as (ns_a, ns_b):
        for i in range(repeat):
            for name, on_b in (("one router", ()), ("two routers", (2, 3))):
                mcap = two_host_run(ns_a, ns_b, tmp / f"h{i}{len(on_b)}", f"bench-hops-{i}-{len(on_b)}",
                                    SET, on_b=on_b)
                res[name].append(_per_frame(report_from_mcap(mcap)[0]))
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=("secure", "hops"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        res = (secure if args.what == "secure" else hops)(args.repeat, Path(tmp))
    print(f"{args.what}: 4 agents, 60 s sim, {args.repeat} alternating runs each; load "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for name, rows in res.items():
        frame = [r[0] * 1e3 for r in rows]
        wait = [r[1] * 1e3 for r in rows]
        print(f"  {name:12s} wall/frame median {statistics.median(frame):6.2f} ms "
              f"(min {min(frame):.2f}), wait for agents/frame median {statistics.median(wait):6.2f} ms "
              f"(min {min(wait):.2f})")


if __name__ == "__main__":
    main()
