"""`swarmemu run`: start router, recorder, netem, world and N agents; supervise; report.

Children run in their own process group (so a terminal Ctrl-C reaches only the
launcher, which then stops them in order: world, agents, netem, recorder, router) and
get SIGTERM if the launcher itself dies (PR_SET_PDEATHSIG), so none is orphaned.
Stopping escalates SIGTERM -> SIGKILL after a grace period.
"""

from __future__ import annotations

import ctypes
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from emulator import bus
from emulator.config import Scenario
from emulator.errors import ProcessError
from emulator.keys import Keys
from emulator.procfaults import ProcessFaults
from emulator.protocol import MESSAGE_TYPES, Clock, ProtocolError
from emulator.report import NEEDED, ReportBuilder, write_outputs
from sensing import sensing_mode

GRACE_S = 3.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


ENV_FRESH_PORT = "SWARMEMU_FRESH_PORT"


def local_endpoint() -> str:
    """The embedded router's endpoint: the default 7447 when it is free (so `swarmemu
    dashboard` and `swarmemu netem set` find the swarm without options), else a free
    port; always a fresh port when SWARMEMU_FRESH_PORT=1 (tests)."""
    default_port = int(bus.DEFAULT_ENDPOINT.rsplit(":", 1)[1])
    if os.environ.get(ENV_FRESH_PORT) != "1":
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", default_port))
                return bus.DEFAULT_ENDPOINT
            except OSError:
                pass
    return f"tcp/127.0.0.1:{free_port()}"


def _pdeathsig() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class Child:
    name: str
    popen: subprocess.Popen[bytes]
    log: Path
    expected_exit: bool = False


@dataclass
class Supervisor:
    """Owns every child process; ``stop_all`` is idempotent."""

    log_dir: Path
    children: list[Child] = field(default_factory=list)

    def spawn(self, name: str, args: list[str], env: dict[str, str] | None = None,
              terminal: bool = False) -> Child:
        """Start ``swarmemu ARGS`` logging to logs/NAME.log in its own process group;
        with ``terminal`` it keeps our terminal and process group (the dashboard)."""
        log = self.log_dir / f"{name}.log"
        cmd = [sys.executable, "-m", "emulator.cli", *args]
        full_env = {**os.environ, **(env or {})}
        if terminal:
            popen = subprocess.Popen(cmd, preexec_fn=_pdeathsig, env=full_env)
        else:
            with open(log, "wb") as fh:
                popen = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fh,
                                         stderr=subprocess.STDOUT, start_new_session=True,
                                         preexec_fn=_pdeathsig, env=full_env)
        child = Child(name, popen, log)
        self.children.append(child)
        return child

    def get(self, name: str) -> Child | None:
        return next((c for c in self.children if c.name == name), None)

    def stop(self, names: list[str], grace_s: float = GRACE_S) -> None:
        targets = [c for c in self.children if c.name in names and c.popen.poll() is None]
        for c in targets:
            _signal_group(c.popen, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for c in targets:
            try:
                c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(c.popen, signal.SIGKILL)
                c.popen.wait(timeout=5)

    def stop_all(self) -> None:
        order = [["world"], [c.name for c in self.children if c.name.startswith("agent")],
                 ["netem", "dashboard"], ["recorder"], ["router"]]
        for names in order:
            self.stop(names)

    def wait(self, name: str, timeout_s: float) -> int | None:
        c = self.get(name)
        if c is None:
            return None
        try:
            return c.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None


def _signal_group(p: subprocess.Popen[bytes], sig: int) -> None:
    try:
        if os.getpgid(p.pid) == p.pid:
            os.killpg(p.pid, sig)
        else:  # shares our process group (the dashboard): signal it alone
            os.kill(p.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def new_run_id(name: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{name}-{stamp}-{secrets.token_hex(2)}"


class LiveView:
    """What the launcher hears: the live report and the latest clock (for progress)."""

    def __init__(self, scenario: Scenario, run_id: str) -> None:
        self.keys = Keys(run_id)
        self.builder = ReportBuilder(scenario, run_id=run_id)
        self.lock = threading.Lock()
        self.clock: Clock | None = None
        self.summary_seen = threading.Event()
        self.events: list[str] = []
        self.on_event: Any = None  # process faults (emulator/procfaults.py)

    def on_sample(self, sample: zenoh.Sample) -> None:
        type_name = self.keys.message_type(str(sample.key_expr))
        if type_name is None:
            return
        with self.lock:
            self.builder.count(type_name)
            if type_name not in NEEDED:  # odom, rx, tx, ...: counted, not decoded
                return
            try:
                msg = MESSAGE_TYPES[type_name].decode(sample.payload.to_bytes())
            except ProtocolError:
                return  # the receivers count it; the recorder keeps it on _invalid
            self.builder.ingest(type_name, msg)
            if type_name == "clock":
                self.clock = msg
            elif type_name == "event":
                self.events.append(f"t={msg.t:.1f}s {msg.kind}: {msg.text}")
                if self.on_event is not None:
                    self.on_event(msg)
            elif type_name == "summary":
                self.summary_seen.set()


def _process_args(scenario_file: Path, run_id: str, connect: str) -> list[str]:
    return ["--scenario", str(scenario_file), "--run", run_id, "--connect", connect]


def run(scenario: Scenario, out_dir: Path, run_id: str, connect: str | None = None,
        show: str = "auto", stop: threading.Event | None = None,
        dashboard: bool = False) -> dict[str, Any]:
    """Run one swarm to the end (or until ``stop``); returns the live report. With
    ``dashboard`` the live dashboard takes the terminal (``q`` closes it, the run goes on
    with status lines)."""
    from emulator.progress import Progress

    stop = stop or threading.Event()
    out_dir.mkdir(parents=True, exist_ok=True)
    log_dir = out_dir / "logs"
    log_dir.mkdir(exist_ok=True)
    scenario_file = out_dir / "scenario.json"
    scenario_file.write_text(json.dumps(scenario.to_dict(), indent=2) + "\n")
    sup = Supervisor(log_dir)
    endpoint = connect or local_endpoint()
    view = LiveView(scenario, run_id)
    progress = Progress(scenario, run_id, "quiet" if dashboard else show, endpoint=endpoint)
    interrupted = False
    procfaults: ProcessFaults | None = None
    try:
        if connect is None:
            sup.spawn("router", ["router", "--listen", endpoint])
        session = _open_when_ready(endpoint, sup, timeout_s=20.0)
        with session:
            session.declare_subscriber(view.keys.all(), view.on_sample)
            common = _process_args(scenario_file, run_id, endpoint)
            wait_roles = ["recorder"]
            sup.spawn("recorder", ["record", *common, "--out", str(out_dir / "run.mcap")])
            if sensing_mode(scenario).uses_radio:
                sup.spawn("netem", ["netem", *common])
                wait_roles.append("netem")
            sup.spawn("world", ["world", *common, "--wait", ",".join(wait_roles)])
            agents = {i: sup.spawn(f"agent{i}", ["agent", *common, "--id", str(i)])
                      for i in range(scenario.swarm.n)}
            procfaults = ProcessFaults(agents, lambda i, n: sup.spawn(
                f"agent{i}.r{n}", ["agent", *common, "--id", str(i)]))
            view.on_event = procfaults.on_event
            if dashboard:
                sup.spawn("dashboard", ["dashboard", "--connect", endpoint, "--run", run_id,
                                        "--scenario", str(scenario_file)], terminal=True)
            progress.start()
            world = sup.get("world")
            assert world is not None
            while True:
                dash = sup.get("dashboard")
                if dash is not None and dash.popen.poll() is not None and not dash.expected_exit:
                    dash.expected_exit = True  # closed with q: go on with status lines
                    progress.show = "lines"
                if stop.wait(0.2):
                    interrupted = True
                    break
                with view.lock:
                    clock = view.clock
                    events = list(view.events)
                    view.events.clear()
                progress.update(clock, events)
                procfaults.poll()
                if world.popen.poll() is not None:
                    break
                if clock is None:  # not started yet: an agent that died will never join
                    for c in sup.children:
                        if c.name.startswith("agent") and c.popen.poll() not in (None, 0):
                            raise ProcessError(f"{c.name} exited with status "
                                               f"{c.popen.returncode} before the run started; "
                                               f"see {c.log}:\n" + _tail(c.log))
                for name in ("router", "recorder", "netem"):
                    c = sup.get(name)
                    if c is not None and c.popen.poll() not in (None, 0):
                        raise ProcessError(f"{name} exited with status {c.popen.returncode}; "
                                           f"see {c.log}:\n" + _tail(c.log))
            progress.stop()
            procfaults.release()  # a frozen agent must run to end or be stopped
            sup.stop(["dashboard"])
            if not interrupted:
                view.summary_seen.wait(5.0)
                code = world.popen.returncode
                if code not in (0, None):
                    raise ProcessError(f"world exited with status {code}; see {world.log}:\n"
                                       + _tail(world.log))
                # agents, netem and the recorder end by themselves on the world's summary
                for c in sup.children:
                    if c.name != "router":
                        sup.wait(c.name, 10.0)
            else:
                # the world first: it ends the frame loop and publishes a summary that says
                # the run did not complete (stopping agents first would let it race on alone)
                sup.stop(["world"])
                sup.stop([c.name for c in sup.children if c.name.startswith("agent")] + ["netem"])
            sup.stop(["recorder"], grace_s=10.0)
            time.sleep(0.1)
            with view.lock:
                report = view.builder.result("live")
                builder = view.builder
    finally:
        progress.stop()
        if procfaults is not None:
            procfaults.release()
        sup.stop_all()
    report["interrupted"] = interrupted
    report["out_dir"] = str(out_dir)
    write_outputs(report, builder, out_dir)
    return report


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def _open_when_ready(endpoint: str, sup: Supervisor, timeout_s: float) -> zenoh.Session:
    """Open a client session once the router accepts connections."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.5):
                break
        except OSError as e:
            router = sup.get("router")
            if router is not None and router.popen.poll() is not None:
                raise ProcessError(f"router failed to start: {_tail(router.log)}") from e
            if time.monotonic() > deadline:
                raise ProcessError(f"no Zenoh router answered at {endpoint}") from e
            time.sleep(0.05)
    return bus.open_client(endpoint)
