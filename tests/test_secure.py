"""`swarmemu run --secure`: per-process credentials and the router ACL, with real
processes (a real `swarmemu router` with the generated config; real swarms)."""

from __future__ import annotations

import json
import stat
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import ROOT, SCENARIOS, kill_all, run_swarm, swarmemu_cmd

from emulator import bus, secure
from emulator.errors import ProcessError
from emulator.keys import Keys
from emulator.launcher import free_port
from emulator.report import report_from_mcap

pytestmark = pytest.mark.integration
N = 3
ROLES = {"agent0", "agent1", "agent2", "world", "netem", "recorder", "dashboard", "launcher",
         "joiner"}


def test_secret_files_are_private_and_loadable(tmp_path: Path) -> None:
    s = secure.write(tmp_path / "secrets", "r1", N, "tcp/127.0.0.1:7447")
    assert set(s.roles) == ROLES
    assert stat.S_IMODE(s.folder.stat().st_mode) == 0o700
    names = {p.name for p in s.folder.iterdir()}
    assert names == {f"{r}.json5" for r in ROLES} | {"router.json5", "credentials.txt"}
    passwords = set()
    for p in s.folder.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
        if p.suffix == ".json5":
            conf = zenoh.Config.from_file(str(p))  # what every process loads
            if p.name != "router.json5":
                auth = json.loads(conf.get_json("transport/auth/usrpwd"))
                assert auth["user"] == p.stem
                assert len(auth["password"]) >= 24
                passwords.add(auth["password"])
                assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert len(passwords) == len(ROLES)  # one secret per process
    with pytest.raises(KeyError, match="roles: agent0"):
        s.client("agent7")


def test_pointing_the_configs_at_the_router_never_shows_a_reader_half_a_file(
        tmp_path: Path) -> None:
    """A fresh-clone run: the world read its config as the launcher rewrote it in place
    ("Empty config file", the run refused). Each file is replaced whole, stays 0600 with
    its secret, and one that already names the endpoint is not touched."""
    s = secure.write(tmp_path / "secrets", "r1", N, "tcp/127.0.0.1:7447")
    before = {r: json.loads(s.client(r).read_text()) for r in s.roles}
    bad: list[str] = []
    reads = [0]
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            for role in s.roles:
                text = s.client(role).read_text()
                reads[0] += 1
                try:
                    json.loads(text)
                except ValueError:
                    bad.append(repr(text[:40]))

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for k in range(300):
            secure.set_endpoint(s, f"tcp/127.0.0.1:{7000 + k % 2}")
    finally:
        done.set()
        reader.join()
    assert reads[0] > 300 and bad == [], (reads[0], bad[:5])
    inodes = {r: s.client(r).stat().st_ino for r in s.roles}
    secure.set_endpoint(s, "tcp/127.0.0.1:7001")  # the endpoint they name already
    assert {r: s.client(r).stat().st_ino for r in s.roles} == inodes
    assert {p.name for p in s.folder.iterdir()} == {f"{r}.json5" for r in ROLES} | {
        "router.json5", "credentials.txt"}  # no temporary left
    for role in s.roles:
        assert stat.S_IMODE(s.client(role).stat().st_mode) == 0o600
        conf = json.loads(s.client(role).read_text())
        assert conf["connect"]["endpoints"] == ["tcp/127.0.0.1:7001"]
        assert conf["transport"] == before[role]["transport"]  # its secret kept


def test_agent_policy_is_its_own_keys_only() -> None:
    uses = secure.role_uses(Keys("r1"), N)
    assert uses["agent1"]["pub"] == ["swarm/r1/agent/1/ref"]
    assert uses["agent1"]["sub"] == ["swarm/r1/agent/1/*", "swarm/r1/summary",
                                     "swarm/r1/event", "swarm/r1/agent/1/hello"]
    assert uses["agent1"]["token"] == ["swarm/r1/alive/agent/1"]
    assert "pub" not in uses["dashboard"] and "token" not in uses["dashboard"]
    assert uses["joiner"] == {"query": ["swarm/r1/join"]}
    acl = secure.acl(Keys("r1"), N)
    assert acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == ROLES


@pytest.fixture
def secure_router(tmp_path: Path):
    """A real `swarmemu router` with the ACL and credentials of run ``sec``."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    s = secure.write(tmp_path / "secrets", "sec", N, endpoint)
    router = subprocess.Popen(swarmemu_cmd("router", "--listen", endpoint, "--zenoh-config",
                                           str(s.router)), cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT)
    try:
        bus.check_router(endpoint, timeout_s=20.0, config_file=s.client("dashboard")).strip()
        yield endpoint, s
    finally:
        router.terminate()
        router.wait(timeout=10)


class Inbox:
    def __init__(self, session: zenoh.Session, expr: str) -> None:
        self.keys: list[str] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.keys.append(str(sample.key_expr))

    def got(self) -> list[str]:
        with self.lock:
            return list(self.keys)


def test_without_credentials_a_client_cannot_connect(secure_router) -> None:
    endpoint, s = secure_router
    with pytest.raises(ProcessError, match="no Zenoh router accepted"):
        bus.open_client(endpoint, timeout_s=1.0)
    wrong = s.folder / "wrong.json5"
    conf = json.loads(s.client("agent1").read_text())
    conf["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    wrong.write_text(json.dumps(conf))
    with pytest.raises(ProcessError):
        bus.open_client(endpoint, timeout_s=1.0, config_file=wrong)
    # the probe with valid credentials works
    assert bus.check_router(endpoint, 5.0, s.client("dashboard"))


def test_agent1_cannot_speak_for_agent2_or_the_world(secure_router) -> None:
    endpoint, s = secure_router
    keys = Keys("sec")
    world = bus.open_client(endpoint, 10.0, config_file=s.client("world"))
    recorder = bus.open_client(endpoint, 10.0, config_file=s.client("recorder"))
    agent2 = bus.open_client(endpoint, 10.0, config_file=s.client("agent2"))
    agent1 = bus.open_client(endpoint, 10.0, config_file=s.client("agent1"))
    # a second session with agent 1's credentials (a session hears its own puts locally)
    agent1b = bus.open_client(endpoint, 10.0, config_file=s.client("agent1"))
    try:
        at_world = Inbox(world, keys.agents("ref"))
        at_recorder = Inbox(recorder, keys.all())
        at_agent2 = Inbox(agent2, keys.agent(2, "odom"))
        # agent 1 may not even subscribe to another agent's inputs
        snoop = Inbox(agent1b, keys.agent(2, "odom"))
        time.sleep(1.0)
        payload, odom = b"own", b"spoof"  # the ACL never looks inside
        pubs = {key: agent1.declare_publisher(key) for key in (
            keys.agent(1, "ref"),                      # its own: passes
            keys.agent(2, "ref"),                      # another UAV's answer
            keys.agent(1, "odom"), keys.agent(2, "odom"),  # the world's odometry
            keys.truth, keys.clock, keys.summary, keys.join)}
        time.sleep(0.5)
        for _ in range(5):
            for key, pub in pubs.items():
                pub.put(payload if key.endswith("ref") else odom)
            agent1.put(keys.agent(2, "ref"), payload)  # session.put too, not only publishers
            time.sleep(0.1)
        world.put(keys.agent(2, "odom"), odom)  # the real world's odometry does reach agent 2
        time.sleep(1.0)
        assert at_world.got() == [keys.agent(1, "ref")] * 5
        assert at_recorder.got() == [keys.agent(1, "ref")] * 5 + [keys.agent(2, "odom")]
        assert at_agent2.got() == [keys.agent(2, "odom")]
        assert snoop.got() == []
    finally:
        for session in (agent1b, agent1, agent2, recorder, world):
            session.close()


def test_dashboard_credentials_are_read_only(secure_router) -> None:
    endpoint, s = secure_router
    keys = Keys("sec")
    recorder = bus.open_client(endpoint, 10.0, config_file=s.client("recorder"))
    dash = bus.open_client(endpoint, 10.0, config_file=s.client("dashboard"))
    try:
        at_recorder = Inbox(recorder, keys.all())
        at_dash = Inbox(dash, keys.all())
        time.sleep(1.0)
        for key in (keys.netem_set, keys.agent(0, "ref"), keys.clock, keys.mission):
            dash.put(key, b"{}")
        bus_world = bus.open_client(endpoint, 10.0, config_file=s.client("world"))
        try:
            bus_world.put(keys.clock, b"tick")
            time.sleep(1.0)
        finally:
            bus_world.close()
        assert at_recorder.got() == [keys.clock]
        # it still hears the run (after its own puts, which a session hears locally)
        assert at_dash.got()[-1] == keys.clock
    finally:
        dash.close()
        recorder.close()


def test_agents_and_netem_see_the_world_and_the_recorder_come_and_go(secure_router) -> None:
    """A review: the run's ACL let netem and the agents watch nothing but the agents'
    tokens, so in a secure run they never saw the recorder's (they close their sessions
    only once it has gone: bus.DRAIN_S) nor the world's (a world that died without
    its summary). They see both now, and still no other agent's but netem."""
    endpoint, s = secure_router
    keys = Keys("sec")
    world = bus.open_client(endpoint, 10.0, config_file=s.client("world"))
    recorder = bus.open_client(endpoint, 10.0, config_file=s.client("recorder"))
    agent2 = bus.open_client(endpoint, 10.0, config_file=s.client("agent2"))
    seen: dict[str, list[str]] = {"agent1": [], "netem": []}
    watchers = {role: bus.open_client(endpoint, 10.0, config_file=s.client(role))
                for role in seen}
    try:
        for role, session in watchers.items():  # as the processes watch them
            for expr in (keys.alive("world"), keys.alive("recorder"), keys.alive_agents()):
                session.liveliness().declare_subscriber(
                    expr, lambda sample, role=role: seen[role].append(
                        ("PUT " if sample.kind == zenoh.SampleKind.PUT else "DELETE ")
                        + str(sample.key_expr).split("/alive/")[1]))
        time.sleep(0.5)
        tokens = [world.liveliness().declare_token(keys.alive("world")),
                  recorder.liveliness().declare_token(keys.alive("recorder")),
                  agent2.liveliness().declare_token(keys.alive("agent", 2))]
        time.sleep(1.0)
        tokens[1].undeclare()
        time.sleep(1.0)
        assert sorted(seen["agent1"]) == ["DELETE recorder", "PUT recorder", "PUT world"]
        assert sorted(seen["netem"]) == ["DELETE recorder", "PUT agent/2", "PUT recorder",
                                         "PUT world"]
    finally:
        for session in (*watchers.values(), agent2, recorder, world):
            session.close()


def test_only_the_world_answers_the_standing_events_and_only_views_ask(secure_router) -> None:
    """A view attached mid-run asks the world for its standing events (active faults,
    lost agents: docs/protocol.md). With the run's ACL the dashboard's credentials may
    ask, an agent's may not, and no one but the world may answer (a rogue queryable on
    the events key with the dashboard's credentials is never heard)."""
    endpoint, s = secure_router
    keys = Keys("sec")
    world = bus.open_client(endpoint, 10.0, config_file=s.client("world"))
    rogue = bus.open_client(endpoint, 10.0, config_file=s.client("dashboard"))
    dash = bus.open_client(endpoint, 10.0, config_file=s.client("dashboard"))
    agent1 = bus.open_client(endpoint, 10.0, config_file=s.client("agent1"))
    try:
        world.declare_queryable(keys.events, lambda q: q.reply(keys.events, b"world"))
        rogue.declare_queryable(keys.events, lambda q: q.reply(keys.events, b"rogue"))
        time.sleep(1.0)

        def ask(session: zenoh.Session) -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in session.get(
                keys.events, consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0)
                if r.ok is not None]

        assert ask(dash) == [b"world"]
        assert ask(agent1) == []
    finally:
        for session in (agent1, dash, rogue, world):
            session.close()


def test_secure_run_flocks_exactly_as_a_normal_one(tmp_path: Path, run_id: str) -> None:
    """Lockstep: same digest and report with --secure; the secrets stay in OUT/secrets
    (nothing secret in the logs or on stdout); agent 1's credentials injected mid-run
    change nothing."""
    short = ["--set", "run.duration_s=12", "--set", "run.hover_s=1", "--set", f"swarm.n={N}"]
    normal = run_swarm(tmp_path / "normal", "thesis_exchange.toml", *short, run_id=run_id + "-n")

    out = tmp_path / "secure"
    rid = run_id + "-s"
    cmd = swarmemu_cmd("run", str(SCENARIOS / "thesis_exchange.toml"), "--out", str(out),
                       "--run-id", rid, "--quiet", "--json", "--secure", *short)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    injected = 0
    try:
        creds = out / "secrets" / "agent1.json5"
        deadline = time.monotonic() + 60
        while not creds.is_file() and time.monotonic() < deadline:
            time.sleep(0.05)
        keys = Keys(rid)
        # the launcher points the files at the router once it listens (tests: a fresh port)
        endpoint = bus.DEFAULT_ENDPOINT
        while endpoint == bus.DEFAULT_ENDPOINT and time.monotonic() < deadline:
            time.sleep(0.1)
            try:
                endpoint = json.loads(creds.read_text())["connect"]["endpoints"][0]
            except (ValueError, OSError):
                pass
        with bus.open_client(endpoint, 30.0, config_file=creds) as spoofer:
            while proc.poll() is None and injected < 400:
                for key in (keys.agent(2, "ref"), keys.agent(0, "odom"), keys.agent(1, "odom"),
                            keys.truth, keys.summary, keys.clock):
                    spoofer.put(key, b"SPOOF")
                injected += 1
                time.sleep(0.01)
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(rid)
    assert proc.returncode == 0, stderr[-3000:]
    assert injected > 20
    live = json.loads(stdout)
    assert live["truth_digest"] == normal["truth_digest"]
    assert live["completed"] is True and live["lost_agents"] == []
    assert live["invalid_dropped"] == 0  # no spoofed byte reached a process
    offline, _ = report_from_mcap(out / "run.mcap")
    assert offline["invalid_logged"] == 0  # nor the recorder
    assert offline["messages"] == report_from_mcap(tmp_path / "normal" / "run.mcap")[0]["messages"]
    passwords = [line.split(":", 1)[1].strip()
                 for line in (out / "secrets" / "credentials.txt").read_text().splitlines()]
    assert len(passwords) == N + 6
    seen = stdout + stderr + "".join(p.read_text(errors="replace")
                                     for p in (out / "logs").glob("*.log"))
    seen += (out / "report.json").read_text()
    for pw in passwords:
        assert pw not in seen


def test_the_attach_hint_of_a_secure_run_attaches(tmp_path: Path, run_id: str) -> None:
    """The `swarmemu dashboard ...` line a secure run prints works as printed: it names
    the dashboard's credentials (without them the router refuses the dashboard)."""
    out = tmp_path / "run"
    cmd = swarmemu_cmd("run", str(SCENARIOS / "thesis_exchange.toml"), "--out", str(out),
                       "--run-id", run_id, "--secure", "--clock", "realtime", "--duration",
                       "12", "--set", "run.hover_s=1", "--set", f"swarm.n={N}",
                       "--no-dashboard", "--no-figures")
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None
        hint = proc.stdout.readline()
        printed = hint.split("`")[1].split()
        assert printed[0] == "swarmemu" and "--zenoh-config" in printed, hint
        assert printed[printed.index("--zenoh-config") + 1] == str(
            (out / "secrets" / "dashboard.json5").resolve())  # absolute: from any folder
        assert printed[printed.index("--scenario") + 1] == str((out / "scenario.json").resolve())
        attached = subprocess.run(swarmemu_cmd(*printed[1:], "--max-wall", "3"), cwd=ROOT,
                                  capture_output=True, text=True, timeout=60)
        # a live fault with the launcher's credentials (review B6: `fault` had no
        # --zenoh-config, so a secure run took none); without them the router refuses it
        endpoint = printed[printed.index("--connect") + 1]
        fault = ["fault", "gnss", "--target", "0", "--for", "1", "bias_m=[1.0, 0.0]",
                 "--run", run_id, "--connect", endpoint]
        refused = subprocess.run(swarmemu_cmd(*fault), cwd=ROOT, capture_output=True,
                                 text=True, timeout=60)
        took = subprocess.run(swarmemu_cmd(*fault, "--zenoh-config",
                                           str(out / "secrets" / "launcher.json5")),
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
        stdout, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_all(run_id)
    assert attached.returncode == 0, attached.stderr[-2000:]
    assert f"agents={N}/{N}" in attached.stdout, attached.stdout[-2000:]
    assert proc.returncode == 0
    assert refused.returncode == 2 and "no Zenoh router answered" in refused.stderr, refused
    assert took.returncode == 0 and f"run {run_id} took" in took.stdout, took
    report = json.loads((out / "report.json").read_text())
    assert [(f["kind"], f["live"], f["targets"]) for f in report["faults"]] == [
        ("gnss", True, [0])], report["faults"]


def test_the_foxglove_bridge_attaches_to_a_secure_run_with_the_dashboards_credentials(
        secure_router) -> None:
    """A review: `swarmemu foxglove` had no --zenoh-config (and ignored
    SWARMEMU_ZENOH_CONFIG, which compose's foxglove service sets), so against a secure
    router it said it could not reach one. With the dashboard's credentials it connects
    and waits for the run; without them it is refused."""
    import os
    import time

    endpoint, s = secure_router
    base = ["foxglove", "--connect", endpoint, "--run", "sec", "--port", str(free_port())]
    refused = subprocess.run(swarmemu_cmd(*base), cwd=ROOT, capture_output=True, text=True,
                             timeout=60, env={**os.environ, "SWARMEMU_ZENOH_CONFIG": ""})
    assert refused.returncode == 2 and "cannot reach" in refused.stderr, refused.stderr
    bridge = subprocess.Popen(swarmemu_cmd(*base), cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True,
                              env={**os.environ, "SWARMEMU_ZENOH_CONFIG": str(s.client("dashboard"))})
    try:
        time.sleep(4.0)  # it would have given up on the router by now
        assert bridge.poll() is None, bridge.communicate()[1][-2000:]
    finally:
        bridge.terminate()
        _, err = bridge.communicate(timeout=20)
    assert "cannot reach" not in err, err[-2000:]


def test_a_router_until_done_ends_only_on_the_worlds_own_summary(tmp_path: Path) -> None:
    """A review: `router --until-done RUN` (compose's router) took any sample on the run's
    summary key for the world's summary: one unsigned byte put there by any local client
    ended a live compose run ("swarmemu router: run ... is over"), with the run's secret
    set too. It now takes only a valid Summary, signed when the run has a secret."""
    import os
    import signal

    from emulator.protocol import Summary

    secret = "rvd-secret-xyz"
    run_id = f"t-until-done-{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, bus.ENV_RUN_SECRET: secret}
    router = subprocess.Popen(swarmemu_cmd("router", "--listen", endpoint, "--until-done", run_id),
                              cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True, start_new_session=True)
    summary = Summary(t=1.0, wall_s=1.0, frames=11, lost=(), lost_why=(), invalid=0,
                      contacts=0, completed=True).encode()
    try:
        # retried until the router listens (a fixed 1.5 s was short on a loaded machine)
        with bus.open_client(endpoint, timeout_s=30.0) as session:
            key = Keys(run_id).summary
            session.put(key, b"x")  # garbage
            session.put(key, summary)  # well formed, not signed by the run
            bus.SignedPublisher(session.declare_publisher(key), key,
                                bus.RunSigner("another run's secret")).put(summary)
            time.sleep(3.0)
            assert router.poll() is None, router.stdout.read() if router.stdout else ""
            bus.SignedPublisher(session.declare_publisher(key), key,
                                bus.RunSigner(secret)).put(summary)  # the world's own
            out, _ = router.communicate(timeout=20)
    finally:
        if router.poll() is None:
            os.killpg(router.pid, signal.SIGKILL)
            router.wait(10)
        kill_all(run_id)
    assert router.returncode == 0, out
    assert out.count("is over") == 1 and f"run {run_id} is over" in out, out


def test_bad_zenoh_configs_and_a_secure_router_with_peers_are_one_line_errors(
        tmp_path: Path) -> None:
    """A review: a router given a missing or malformed --zenoh-config died with a
    traceback, a client with a malformed one retried for run.connect_timeout_s and then
    blamed the router, two routers started with a run's router.json5 and --peer linked and
    passed nothing, and `secrets --secure=0` (SWARMEMU_SECURE=0 in compose, which takes any
    value for on) wrote nothing for a router told to load it. Each is now refused at once,
    in one line that says why."""
    bad = tmp_path / "bad.json5"
    bad.write_text("{ bad")
    secrets = tmp_path / "secrets"
    made = subprocess.run(swarmemu_cmd("secrets", "--out", str(secrets), "--run", "rvx"),
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    port = free_port()
    cases = [
        (("router", "--listen", f"tcp/127.0.0.1:{port}", "--zenoh-config", str(tmp_path / "no")),
         "swarmemu router: error: --zenoh-config", "no such file"),
        (("router", "--listen", f"tcp/127.0.0.1:{port}", "--zenoh-config", str(bad)),
         "swarmemu router: error: --zenoh-config", "not a Zenoh configuration (--> 1:1"),
        (("router", "--check", f"tcp/127.0.0.1:{port}", "--zenoh-config", str(bad)),
         "swarmemu router: error: --zenoh-config", "not a Zenoh configuration"),
        (("world", "--run", "rvx", "--zenoh-config", str(bad)),
         "swarmemu world: error: --zenoh-config", "not a Zenoh configuration"),
        (("router", "--listen", f"tcp/127.0.0.1:{port}", "--peer", "tcp/127.0.0.1:1",
          "--zenoh-config", str(secrets / "router.json5")),
         "swarmemu router: error: --zenoh-config", "a secure run is served by one router"),
        (("secrets", "--out", str(secrets), "--run", "rvx", "--secure=0"),
         "swarmemu secrets: error: --secure=0", "leave SWARMEMU_SECURE unset"),
    ]
    for argv, head, why in cases:
        got = subprocess.run(swarmemu_cmd(*argv), cwd=ROOT, capture_output=True, text=True,
                             timeout=60)
        assert got.returncode == 2, (argv, got.stdout, got.stderr)
        [line] = got.stderr.strip().splitlines()  # one line, no traceback
        assert line.startswith(head) and why in line, (argv, line)
    assert (secrets / "router.json5").is_file()  # --secure=0 removed nothing either
