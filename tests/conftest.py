"""Shared helpers: start real `swarmemu` processes and inspect what they leave behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
# every `swarmemu run` a test starts gets a fresh router port (docs/architecture.md: a
# test never reuses one)
os.environ["SWARMEMU_FRESH_PORT"] = "1"
SCENARIOS = ROOT / "scenarios"


def swarmemu_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "emulator.cli", *args]


def processes_with(text: str) -> list[int]:
    """PIDs whose command line contains ``text`` (excluding this test process)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().split()[2]
        except OSError:
            continue
        if text in cmdline and state != "Z":
            pids.append(int(entry.name))
    return pids


def wait_gone(text: str, timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        left = processes_with(text)
        if not left:
            return []
        time.sleep(0.1)
    return processes_with(text)


def kill_all(text: str) -> None:
    for pid in processes_with(text):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def stop_group(proc: subprocess.Popen[Any], timeout_s: float = 30.0) -> None:
    """Stop a `swarmemu run` started in a session of its own (``start_new_session``) as
    Ctrl-C would (the launcher stops its swarm), then kill the group if it lingers."""
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


def run_swarm(out: Path, scenario: str, *extra: str, run_id: str, timeout_s: float = 240.0
              ) -> dict[str, Any]:
    """`swarmemu run` to the end; returns the printed JSON report."""
    cmd = swarmemu_cmd("run", str(SCENARIOS / scenario), "--out", str(out), "--run-id", run_id,
                       "--quiet", "--json", *extra)
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    finally:
        kill_all(run_id)
    assert proc.returncode == 0, f"swarmemu run failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    return json.loads(proc.stdout)


@pytest.fixture(scope="session")
def thesis_exchange_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """The thesis's pose-exchange run (lockstep, 240 s of swarming, default seed), run once
    for every test that reads it: (its output folder, its printed report). Read-only."""
    out = tmp_path_factory.mktemp("thesis_exchange")
    run_id = f"t-thesis-exchange-{os.getpid()}-{time.monotonic_ns() % 100000}"
    return out, run_swarm(out, "thesis_exchange.toml", run_id=run_id)


@pytest.fixture
def run_id(request: pytest.FixtureRequest) -> str:
    name = request.node.name.replace("[", "-").replace("]", "").replace("_", "-")[:40]
    return f"t-{name}-{os.getpid()}-{time.monotonic_ns() % 100000}"


DATA = Path(__file__).resolve().parent / "data"


def golden(name: str) -> Any:
    """A golden vector file from tests/data (provenance in tests/data/README.md)."""
    return json.loads((DATA / name).read_text())


@pytest.fixture
def router_endpoint() -> Any:
    """A real `swarmemu router` on a fresh loopback port, for tests that talk to a run."""
    from emulator import bus
    from emulator.launcher import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(swarmemu_cmd("router", "--listen", endpoint), cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        bus.check_router(endpoint, timeout_s=20.0)  # `swarmemu router --check`'s probe
        yield endpoint
    finally:
        router.terminate()
        try:
            router.wait(timeout=10)
        except subprocess.TimeoutExpired:
            router.kill()


def batch_frames(mcap_path: Path, type_name: str, frame_s: float = 0.1) -> list[tuple[int, list[int]]]:
    """Each ``batch/<type_name>`` message of a log: (the frame of its log_time, the k of
    its rows)."""
    from mcap.reader import make_reader

    out = []
    with open(mcap_path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith(f"/batch/{type_name}"):
                rows = json.loads(message.data)["cols"]["k"]
                out.append((round(message.log_time / 1e9 / frame_s), rows))
    return out


def may_raise_priority(nice: int) -> bool:
    """Whether this process may lower its nice to ``nice``: CAP_SYS_NICE in its effective
    set (root has it on a host; a container's root may not), or an RLIMIT_NICE that
    allows it (ceiling 20 - limit)."""
    import resource
    for line in open("/proc/self/status"):
        if line.startswith("CapEff:") and int(line.split()[1], 16) >> 23 & 1:
            return True
    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)
    return soft == resource.RLIM_INFINITY or 20 - soft <= nice
