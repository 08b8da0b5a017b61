"""`swarmemu bench`: measure, don't assert. Results are copied into docs/performance.md.

lockstep: wall time and RTF of a scenario (default thesis_exchange) run in lockstep, peak
memory (RSS) per process role, and the world's per-frame time budget.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from emulator import config
from emulator.launcher import new_run_id, run


def _rss_by_role(run_id: str, cpu: dict[str, float] | None = None) -> dict[str, int]:
    """Current RSS (bytes) of each process of the run, keyed by role (agent0, world, ...);
    fills ``cpu`` with each one's CPU seconds so far (user + system)."""
    out: dict[str, int] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
            status = (entry / "status").read_text()
        except OSError:
            continue
        args = [c.decode(errors="replace") for c in cmd if c]
        if run_id not in args or "emulator.cli" not in args:
            continue
        role = args[args.index("emulator.cli") + 1]
        if role == "agent" and "--id" in args:
            role = f"agent{args[args.index('--id') + 1]}"
        rss = next((int(line.split()[1]) * 1024 for line in status.splitlines()
                    if line.startswith("VmRSS:")), 0)
        out[role] = max(out.get(role, 0), rss)
        if cpu is not None:
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                cpu[role] = (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError, ValueError):
                pass
    return out


def bench_lockstep(scenario: config.Scenario, repeat: int = 1) -> dict[str, Any]:
    results = []
    for _ in range(repeat):
        run_id = new_run_id("bench")
        peak: dict[str, int] = {}
        cpu: dict[str, float] = {}
        done = threading.Event()

        def sample(rid: str = run_id, done: threading.Event = done,
                   peak: dict[str, int] = peak, cpu: dict[str, float] = cpu) -> None:
            while not done.wait(0.25):
                for role, rss in _rss_by_role(rid, cpu).items():
                    peak[role] = max(peak.get(role, 0), rss)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            report = run(scenario, Path(tmp) / "out", run_id, show="quiet")
            total = time.perf_counter() - t0
        done.set()
        sampler.join()
        results.append((report, total, dict(peak)))
        last_cpu = dict(cpu)
    reports = [r for r, _, _ in results]
    agents = [v for _, _, p in results for k, v in p.items() if k.startswith("agent")]
    return {
        "runs": len(results),
        "sim_s": reports[0]["sim_duration_s"],
        "wall_stepping_s": statistics.median(r["wall_duration_s"] for r in reports),
        "rtf": statistics.median(r["rtf"] for r in reports),
        "wall_total_s": statistics.median(t for _, t, _ in results),
        "agent_rss_mb": statistics.median(agents) / 2**20 if agents else None,
        "rss_mb": {k: v / 2**20 for k, v in sorted(results[-1][2].items())},
        "frame_budget_ms": {k: 1000 * v for k, v in (reports[-1].get("frame_timing") or {}).items()},
        "order_steady_state": [r["order_steady_state"] for r in reports],
        "cpu_s": last_cpu,
    }


def main(what: str, scenario_path: str, repeat: int, overrides: list[str]) -> int:
    sc = config.load(scenario_path, [*overrides, 'run.clock="lockstep"'])
    res = bench_lockstep(sc, repeat)
    print(f"## swarmemu bench lockstep: {scenario_path}, {sc.swarm.n} agents, {res['runs']} run(s)\n")
    print("| metric | value |\n|---|---|")
    print(f"| sim time | {res['sim_s']:.1f} s |")
    print(f"| wall time, frame 0 to the end (median) | {res['wall_stepping_s']:.2f} s |")
    print(f"| RTF (median) | {res['rtf']:.1f}x |")
    print(f"| wall time of `swarmemu run`, start-up and outputs included | {res['wall_total_s']:.2f} s |")
    if res["agent_rss_mb"] is not None:
        print(f"| memory per agent process (peak RSS, median) | {res['agent_rss_mb']:.0f} MB |")
    for role, mb in res["rss_mb"].items():
        if not role.startswith("agent"):
            print(f"| peak RSS {role} | {mb:.0f} MB |")
    for role, sec in sorted(res["cpu_s"].items()):
        print(f"| CPU time {role} (last run, sampled every 0.25 s) | {sec:.1f} s |")
    for k, v in res["frame_budget_ms"].items():
        print(f"| world per frame: {k.replace('_per_frame_s', '')} | {v:.3f} ms |")
    return 0
