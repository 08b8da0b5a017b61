"""A swarm across two hosts: two network namespaces joined by a veth pair, a router in
each (`swarmemu router --peer`), world/netem/recorder and agents 0-1 on host A, agents 2-3
on host B against their local router (docs/deploy.md, "Across hosts"). The lockstep run is
the same run as on one host: same truth digest, same report.

Needs root and `ip netns` (it runs in CI as root); skips elsewhere with the reason. The
addresses exist only inside the two namespaces this test makes; nothing else is reached.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import ROOT, SCENARIOS, kill_all, run_swarm, swarmemu_cmd, wait_gone

from emulator.report import VOLATILE, report_from_mcap

pytestmark = [pytest.mark.integration, pytest.mark.netns]

ADDR_A, ADDR_B = "10.213.7.1", "10.213.7.2"  # the test's own hosts, inside its namespaces
PORT = 7447
SHORT = ["--set", "run.duration_s=8", "--set", "run.hover_s=1", "--set", "swarm.n=4",
         "--seed", "5"]
SCENARIO = str(SCENARIOS / "thesis_exchange.toml")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


@contextlib.contextmanager
def netns_pair(tag: str) -> Iterator[tuple[str, str]]:
    """Two network namespaces (hosts A and B) joined by a veth pair, ADDR_A <-> ADDR_B."""
    ns_a, ns_b = f"swe-a-{tag}", f"swe-b-{tag}"
    veth_a, veth_b = f"swa{tag}", f"swb{tag}"
    _ip("netns", "add", ns_a)
    try:
        _ip("netns", "add", ns_b)
        _ip("link", "add", veth_a, "type", "veth", "peer", "name", veth_b)
        _ip("link", "set", veth_a, "netns", ns_a)
        _ip("link", "set", veth_b, "netns", ns_b)
        for ns, dev, addr in ((ns_a, veth_a, ADDR_A), (ns_b, veth_b, ADDR_B)):
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield ns_a, ns_b
    finally:
        for ns in (ns_a, ns_b):
            _ip("netns", "del", ns, check=False)  # deletes the veth pair with it


@pytest.fixture
def two_hosts() -> Iterator[tuple[str, str]]:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("two-host test needs root and iproute2 (ip netns)")
    try:
        with netns_pair(f"{os.getpid() % 100000}") as pair:
            yield pair
    except subprocess.CalledProcessError as e:
        if "netns" in " ".join(e.cmd[:3]) and "add" in e.cmd:
            pytest.skip(f"cannot create a network namespace: {e.stderr.strip()}")
        raise


def _in(ns: str, *args: str, log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as fh:
        return subprocess.Popen(["ip", "netns", "exec", ns, *swarmemu_cmd(*args)], cwd=ROOT,
                                stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)


def two_host_run(ns_a: str, ns_b: str, out: Path, run_id: str, extra: list[str],
                 on_b: tuple[int, ...] = (2, 3)) -> Path:
    """The documented per-host commands; agents ``on_b`` run on host B, the others on A
    (``on_b=()``: everything on host A, one router hop). Returns the MCAP."""
    out.mkdir(parents=True, exist_ok=True)
    local = f"tcp/127.0.0.1:{PORT}"
    common = ["--scenario", SCENARIO, "--run", run_id, "--connect", local, *SHORT, *extra]
    procs: list[subprocess.Popen[bytes]] = []

    def start(ns: str, name: str, *args: str) -> subprocess.Popen[bytes]:
        p = _in(ns, *args, log=out / f"{name}.log")
        procs.append(p)
        return p

    try:
        # host A: router on its LAN address and loopback; host B: its router links to A's
        start(ns_a, "router-a", "router", "--listen", f"tcp/{ADDR_A}:{PORT}", "--listen", local)
        start(ns_b, "router-b", "router", "--listen", local, "--peer", f"tcp/{ADDR_A}:{PORT}")
        start(ns_a, "recorder", "record", *common, "--out", str(out / "run.mcap"))
        start(ns_a, "netem", "netem", *common)
        world = start(ns_a, "world", "world", *common, "--wait", "recorder,netem")
        for k in range(4):
            start(ns_b if k in on_b else ns_a, f"agent{k}", "agent", *common, "--id", str(k))
        assert world.wait(timeout=180) == 0, (out / "world.log").read_text()[-3000:]
        for p, name in zip(procs[2:], ["recorder", "netem", "world", "agent0", "agent1",
                                        "agent2", "agent3"], strict=True):
            assert p.wait(timeout=20) == 0, (out / f"{name}.log").read_text()[-3000:]
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        kill_all(run_id)
    assert wait_gone(run_id, 5.0) == []
    return out / "run.mcap"


def _same(report: dict) -> dict:
    drop = set(VOLATILE) | {"run_id", "wall_duration_s", "rtf", "frame_timing", "events",
                            "messages", "netem"}
    same = {k: v for k, v in report.items() if k not in drop}
    if isinstance(same.get("fidelity"), dict):  # its world part holds the wall-clock rtf
        same["fidelity"] = {k: v for k, v in same["fidelity"].items() if k != "world"}
    return same


def test_two_hosts_lockstep_equals_one_host(two_hosts: tuple[str, str], tmp_path: Path,
                                            run_id: str) -> None:
    ns_a, ns_b = two_hosts
    mcap = two_host_run(ns_a, ns_b, tmp_path / "two", run_id + "-2h", [])
    two, _ = report_from_mcap(mcap)
    one_live = run_swarm(tmp_path / "one", "thesis_exchange.toml", *SHORT, run_id=run_id + "-1h")
    one, _ = report_from_mcap(tmp_path / "one" / "run.mcap")

    lost = [(e["id"], e["text"]) for e in two["events"] if e["kind"] == "lost"]
    assert two["completed"] is True and two["lost_agents"] == [], lost
    assert two["n_agents"] == 4
    assert sorted(e["id"] for e in two["events"] if e["kind"] == "join") == [0, 1, 2, 3]
    assert two["truth_digest"] == one["truth_digest"] == one_live["truth_digest"]
    assert _same(two) == _same(one)
    # every frame's inputs crossed to host B and its answers came back
    assert two["messages"]["ref"] == one["messages"]["ref"]
    assert two["messages"]["truth"] == one["messages"]["truth"]
    w1 = one["frame_timing"]["wait_agents_per_frame_s"]
    w2 = two["frame_timing"]["wait_agents_per_frame_s"]
    print(f"\nwait for agents per frame: one host {w1 * 1e3:.2f} ms, two hosts {w2 * 1e3:.2f} ms "
          f"(second router hop: {(w2 - w1) * 1e3:+.2f} ms); wall {one['wall_duration_s']:.1f} s "
          f"vs {two['wall_duration_s']:.1f} s")


def test_router_check_sees_a_router_across_the_link(two_hosts: tuple[str, str],
                                                    tmp_path: Path) -> None:
    """The readiness probe from host B reaches host A's router over the veth; without a
    router there it fails (exit 1) within its timeout."""
    ns_a, ns_b = two_hosts
    probe = ["ip", "netns", "exec", ns_b,
             *swarmemu_cmd("router", "--check", f"tcp/{ADDR_A}:{PORT}", "--timeout", "1")]
    t0 = time.monotonic()
    miss = subprocess.run(probe, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert miss.returncode == 1 and "no Zenoh router accepted" in miss.stderr
    assert time.monotonic() - t0 < 20
    router = _in(ns_a, "router", "--listen", f"tcp/{ADDR_A}:{PORT}", log=tmp_path / "r.log")
    try:
        hit = subprocess.run([*probe[:-1], "10"], cwd=ROOT, capture_output=True, text=True,
                             timeout=60)
        assert hit.returncode == 0, hit.stderr
        assert "answers at" in hit.stdout
    finally:
        os.killpg(router.pid, signal.SIGTERM)
        router.wait(timeout=10)
