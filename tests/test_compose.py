"""docker-compose.yml, exercised without Docker: run each service's exact command and
environment natively (router on a loopback port), agents without --id (join queryable)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import ROOT, kill_all, wait_gone

from emulator.report import report_from_mcap

pytestmark = pytest.mark.integration
_VAR = re.compile(r"\$\{(\w+):([-+])([^}]*)\}")


def _interpolate(text: str, env: dict[str, str]) -> str:
    """compose's ${VAR:-default} and ${VAR:+set} (the only forms the file uses)."""
    def one(m: re.Match[str]) -> str:
        value = env.get(m.group(1), "")
        if m.group(2) == "-":
            return value or m.group(3)
        return m.group(3) if value else ""
    return _VAR.sub(one, text)


def load_compose(env: dict[str, str]) -> dict:
    return yaml.safe_load(_interpolate((ROOT / "docker-compose.yml").read_text(), env))


def test_compose_file_shape() -> None:
    compose = load_compose({})
    services = compose["services"]
    assert set(services) >= {"router", "world", "netem", "recorder", "agent", "dashboard"}
    assert int(services["agent"]["deploy"]["replicas"]) == 4
    for name in ("world", "netem", "recorder", "agent"):
        env = services[name]["environment"]
        assert env["SWARMEMU_CONNECT"] == "tcp/router:7447"
        assert env["SWARMEMU_SCENARIO"] == "/app/scenarios/thesis_exchange.toml"
        assert (ROOT / "scenarios" / "thesis_exchange.toml").exists()
        assert "--id" not in services[name]["command"]
    assert services["router"]["build"]["args"]["BASE_IMAGE"] == "python:3.11-slim"
    assert "healthcheck" in services["router"]
    for name in ("world", "netem", "recorder", "agent"):
        assert services[name]["depends_on"] == {"router": {"condition": "service_healthy"}}
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert dockerfile.count("FROM ${BASE_IMAGE}") == 2  # multi-stage, same base
    assert "--no-index" in dockerfile and "COPY scenarios ./scenarios" in dockerfile
    assert 'ENTRYPOINT ["swarmemu"]' in dockerfile


@pytest.mark.parametrize("swarm_n", ["4", "6"])
def test_every_compose_command_parses_with_the_real_cli(monkeypatch: pytest.MonkeyPatch,
                                                         swarm_n: str) -> None:
    """Each service's command and environment, as compose hands them over, are accepted by
    `swarmemu`'s own parser and scenario loader, and agree on the swarm."""
    from emulator.cli import build_parser, load_scenario

    services = load_compose({"SWARM_N": swarm_n})["services"]
    router = build_parser().parse_args(services["router"]["command"])
    router_port = router.listen[0].rsplit(":", 1)[1]
    for name, svc in services.items():
        for key, value in svc.get("environment", {}).items():
            monkeypatch.setenv(key, str(value).replace("/app/", f"{ROOT}/"))
        args = build_parser().parse_args(svc["command"])  # exits (SystemExit) if rejected
        if name in ("router", "dashboard", "secrets"):
            continue
        assert args.run == "compose" and args.connect.endswith(f":{router_port}"), name
        scenario = load_scenario(args)  # raises ConfigError on a bad key or value
        assert scenario.swarm.n == int(swarm_n), name
        assert scenario.run.clock == "realtime", name  # no launcher: nothing paces lockstep
    assert build_parser().parse_args(services["agent"]["command"]).id is None  # join queryable
    assert int(services["agent"]["deploy"]["replicas"]) == int(swarm_n)


def test_compose_commands_run_a_swarm_natively(tmp_path: Path, run_id: str) -> None:
    from emulator.launcher import free_port

    port = free_port()
    compose = load_compose({"SWARMEMU_RUN": run_id, "SWARM_N": "3"})
    services = compose["services"]
    short = ["--set", "run.duration_s=4", "--set", "run.hover_s=1"]  # the test's only change
    procs: list[subprocess.Popen[bytes]] = []

    def start(name: str) -> subprocess.Popen[bytes]:
        svc = services[name]
        env = {k: str(v).replace("tcp/router:7447", f"tcp/127.0.0.1:{port}")
               .replace("/app/scenarios", str(ROOT / "scenarios"))
               for k, v in svc["environment"].items()}
        args = [a.replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{port}")
                .replace("/out/", f"{tmp_path}/") for a in svc["command"]]
        if name != "router":
            args += short
        # the run id is in argv too, so leftovers can be found and cleaned up
        p = subprocess.Popen([sys.executable, "-m", "emulator.cli", *args, "--run", run_id]
                             if name != "router" else
                             [sys.executable, "-m", "emulator.cli", *args],
                             cwd=ROOT, env={**os.environ, **env}, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE)
        procs.append(p)
        return p

    try:
        # every client first, the router 2 s later: they retry for run.connect_timeout_s
        # (compose's healthcheck orders them too, but a client must not depend on it)
        start("recorder")
        start("netem")
        world = start("world")
        for _ in range(int(services["agent"]["deploy"]["replicas"])):
            start("agent")
        time.sleep(2.0)
        assert all(p.poll() is None for p in procs), "a client gave up before the router came"
        router = start("router")
        assert world.wait(timeout=60) == 0, world.stderr.read().decode()[-2000:]
        for p in procs:
            if p is not router:  # the recorder also writes the report and figures
                assert p.wait(timeout=90) == 0, p.stderr.read().decode()[-2000:]
        # the router leaves by itself once the run is over (--until-done)
        assert router.wait(timeout=15) == 0, router.stderr.read().decode()[-2000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
        kill_all(run_id)
    assert wait_gone(run_id, 5.0) == []
    report, _ = report_from_mcap(tmp_path / "run.mcap")
    assert report["n_agents"] == 3
    assert report["clock"] == "realtime"
    assert report["completed"] is True
    assert report["lost_agents"] == []
    assert sorted(e["id"] for e in report["events"] if e["kind"] == "join") == [0, 1, 2]
    assert report["messages"]["ref"] > 3 * 40


def test_a_client_gives_up_after_connect_timeout_with_a_clear_message(run_id: str) -> None:
    from emulator.launcher import free_port

    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "emulator.cli", "agent", "--run", run_id,
                           "--connect", f"tcp/127.0.0.1:{free_port()}", "--set",
                           "run.connect_timeout_s=1.5"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2
    assert time.monotonic() - t0 < 30
    last = proc.stderr.strip().splitlines()[-1]
    assert "no Zenoh router accepted a connection at tcp/127.0.0.1:" in last
    assert "run.connect_timeout_s=1.5 s" in last
    assert "Traceback" not in proc.stderr


def test_router_check_is_a_real_readiness_probe(router_endpoint: str) -> None:
    from emulator.launcher import free_port

    ok = subprocess.run([sys.executable, "-m", "emulator.cli", "router", "--check",
                         router_endpoint], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and "answers at" in ok.stdout
    # a port that accepts TCP but speaks no Zenoh is not a router
    import socket

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        fake = f"tcp/127.0.0.1:{srv.getsockname()[1]}"
        t0 = time.monotonic()
        bad = subprocess.run([sys.executable, "-m", "emulator.cli", "router", "--check", fake,
                              "--timeout", "1"], cwd=ROOT, capture_output=True, text=True,
                             timeout=60)
        took = time.monotonic() - t0
    assert bad.returncode == 1 and "within --timeout=1 s" in bad.stderr, bad.stderr
    assert took < 8.0  # one attempt is cut at the timeout (Zenoh's own default: 10 s)
    negative = subprocess.run([sys.executable, "-m", "emulator.cli", "router", "--check", fake,
                               "--timeout", "-1"], cwd=ROOT, capture_output=True, text=True,
                              timeout=60)
    assert negative.returncode == 2 and "--timeout" in negative.stderr
    none = subprocess.run([sys.executable, "-m", "emulator.cli", "router", "--check",
                           f"tcp/127.0.0.1:{free_port()}", "--timeout", "1"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert none.returncode == 1 and "no Zenoh router accepted" in none.stderr


def test_swarmemu_set_reaches_every_process() -> None:
    import argparse

    from emulator.cli import load_scenario

    args = argparse.Namespace(scenario=None, overrides=["run.hover_s=3"], seed=None, clock=None,
                              duration=None)
    old = os.environ.get("SWARMEMU_SET")
    os.environ["SWARMEMU_SET"] = "run.duration_s=30 run.hover_s=5 'network.loss=0.25'"
    try:
        sc = load_scenario(args)
    finally:
        if old is None:
            del os.environ["SWARMEMU_SET"]
        else:
            os.environ["SWARMEMU_SET"] = old
    assert sc.run.duration_s == 30.0
    assert sc.network.loss == 0.25
    assert sc.run.hover_s == 3.0  # --set on the command line wins
