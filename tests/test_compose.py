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
_VAR = re.compile(r"\$\{(\w+):-([^}]*)\}")


def _interpolate(text: str, env: dict[str, str]) -> str:
    return _VAR.sub(lambda m: env.get(m.group(1), m.group(2)), text)


def load_compose(env: dict[str, str]) -> dict:
    return yaml.safe_load(_interpolate((ROOT / "docker-compose.yml").read_text(), env))


@pytest.mark.parametrize("swarm_n", ["4", "6"])
def test_every_compose_command_parses_with_the_real_cli(monkeypatch: pytest.MonkeyPatch,
                                                         swarm_n: str) -> None:
    """Each service's command and environment, as compose hands them over, are accepted by
    `swarmemu`'s own parser and scenario loader, and agree on the swarm."""
    from emulator.cli import build_parser, load_scenario

    services = load_compose({"SWARM_N": swarm_n})["services"]
    router = build_parser().parse_args(services["router"]["command"])
    router_port = router.listen.rsplit(":", 1)[1]
    for name, svc in services.items():
        for key, value in svc.get("environment", {}).items():
            monkeypatch.setenv(key, str(value).replace("/app/", f"{ROOT}/"))
        args = build_parser().parse_args(svc["command"])  # exits (SystemExit) if rejected
        if name in ("router", "dashboard"):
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
                             [sys.executable, "-m", "emulator.cli", *args, "--listen",
                              f"tcp/127.0.0.1:{port}"],
                             cwd=ROOT, env={**os.environ, **env}, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE)
        procs.append(p)
        return p

    try:
        start("router")
        time.sleep(1.0)
        start("recorder")
        start("netem")
        world = start("world")
        for _ in range(int(services["agent"]["deploy"]["replicas"])):
            start("agent")
        assert world.wait(timeout=60) == 0, world.stderr.read().decode()[-2000:]
        for p in procs[1:]:
            assert p.wait(timeout=15) == 0, p.stderr.read().decode()[-2000:]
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
