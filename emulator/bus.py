"""Thin Zenoh shell: session configs for the router and its clients.

Only I/O lives here; nothing in the pure cores imports it. Tests and processes open
sessions on explicit loopback endpoints with multicast scouting off, so nothing joins
another run's router by discovery (docs/architecture.md "Keys").
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import queue
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from emulator.errors import ConfigError, ProcessError, ProtocolError, Stopped
from emulator.keys import Keys
from emulator.protocol import DropCounter, Message, try_decode

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_CONNECT_TIMEOUT_S = 30.0  # run.connect_timeout_s's default, for processes without a scenario
_LOG = logging.getLogger("swarmemu.bus")

#: base Zenoh config file of this process (credentials of `swarmemu run --secure`), set once
#: by the CLI from --zenoh-config / SWARMEMU_ZENOH_CONFIG; None: Zenoh's defaults
_config_file: Path | None = None
#: the per-run secret `swarmemu run` gives every process it starts (docs/reliability.md)
ENV_RUN_SECRET = "SWARMEMU_RUN_SECRET"
#: set by `swarmemu run` for the processes it starts while its router starts up
ENV_ROUTER_STARTING = "SWARMEMU_ROUTER_STARTING"
#: how long such a process retries before it warns that no router answers (s)
ROUTER_STARTING_QUIET_S = 10.0
#: Zenoh lease (ms): a peer silent this long is disconnected. Long, so that a stalled
#: (SIGSTOPped, swapped-out) process keeps its session and its liveliness tokens: a dead
#: process still leaves at once (its socket closes), a frozen agent is dropped by the
#: barrier's own timeout, and an infrastructure stall just pauses a lockstep run.
LEASE_MS = 60_000
MAC_BYTES = 16
#: keys operators write from outside a run (validated on their own): never signed
UNSIGNED_SUFFIXES = ("/netem/set",)
UNSIGNED_PARTS = ("/fault/",)


_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})"
                       r"(#.*)?$|^unixsock-stream/.+$")


def check_endpoint(value: str, option: str = "--connect") -> str:
    """A Zenoh endpoint such as tcp/127.0.0.1:7447 (ConfigError naming ``option``)."""
    m = _ENDPOINT.match(value)
    if not m or (m.group(3) is not None and not 1 <= int(m.group(3)) <= 65535):
        raise ConfigError(f"{option} {value!r}: expected a Zenoh endpoint like "
                          "tcp/127.0.0.1:7447 (tcp|udp|tls|quic|ws/<host>:<port 1-65535>)")
    return value


def use_config_file(path: Path | str | None) -> None:
    """Every session this process opens starts from the Zenoh config in ``path``."""
    global _config_file
    _config_file = Path(path) if path else None


_secrets_dir: Path | None = None


def use_secrets_dir(path: Path | str | None) -> None:
    """Where this process finds role configs it may switch to (compose --secure agents)."""
    global _secrets_dir
    _secrets_dir = Path(path) if path else None


def role_config_file(role: str) -> Path | None:
    """``<secrets dir>/<role>.json5`` when a secrets folder was given, else None."""
    if _secrets_dir is None:
        return None
    path = _secrets_dir / f"{role}.json5"
    if not path.is_file():
        raise ProcessError(f"no credentials for {role} in {_secrets_dir} (SWARMEMU_SECRETS); "
                           "are SWARM_N and the agent count equal?")
    return path


#: batches of Zenoh's data-priority tx queue per link (Zenoh's default: 2)
TX_QUEUE_BATCHES = 16


def _base_config(mode: str, config_file: Path | None = None) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false" if mode == "client" else "true")
    conf.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    # a link whose blocking (lockstep) messages cannot be pushed is closed after this long:
    # Zenoh's 5 s default closed a starved recorder's link under load, and the frames
    # published until it reconnected were lost from the log; wait a full lease instead
    conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                      str(LEASE_MS * 1000))  # us
    # no shared-memory transport: Zenoh would put every message over 3 KB (a truth, an rx
    # bundle or a UVDAR frame of a large swarm) into a 16 MB pool of the publisher that
    # every receiver maps, which made an agent's RSS 70-90 MB at N = 100 instead of 50
    # (docs/performance.md, "Memory per agent"); our messages are small, the copies cheap
    conf.insert_json5("transport/shared_memory/enabled", "false")
    # room for a frame's burst: a realtime world publishes a frame's truth, odometry and
    # UVDAR at once (~300 KB at 50 UAVs, UVDAR) and a subscriber (the launcher, the
    # recorder) takes every message of the run; with Zenoh's 2 batches of 64 KB, what did
    # not fit within 1 ms was dropped (realtime publishers drop rather than block): at 50
    # UAVs the launcher heard 19 273-19 470 of 20 000 odometries and agents missed frames
    # (skipped control steps). 16 dropped none. Batches are allocated when used
    # (allocation lazy), so an idle queue costs nothing.
    conf.insert_json5("transport/link/tx/queue/size/data", str(TX_QUEUE_BATCHES))
    return conf


def client_config(connect: str = DEFAULT_ENDPOINT, config_file: Path | None = None,
                  open_timeout_s: float | None = None) -> zenoh.Config:
    """A client that talks only to the router at ``connect`` (credentials, if any, from
    ``config_file`` or the process's --zenoh-config). ``open_timeout_s``: how long one
    attempt may take (Zenoh's default is 10 s: an address that takes the TCP connection
    but speaks no Zenoh held a 2 s readiness check for 10 s)."""
    conf = _base_config("client", config_file or _config_file)
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("listen/endpoints", "[]")
    if open_timeout_s is not None:
        conf.insert_json5("transport/unicast/open_timeout",
                          str(max(100, round(open_timeout_s * 1000))))
    return conf


def router_config(listen: str | list[str] = DEFAULT_ENDPOINT, extra: dict[str, Any] | None = None,
                  peers: list[str] | None = None, config_file: Path | None = None) -> zenoh.Config:
    """An embedded router listening on ``listen`` (loopback by default), linked to the
    routers at ``peers`` (router-to-router: a swarm across hosts; each side retries until
    the other is up). ``config_file``: a base config (the ACL and credentials of
    ``--secure``)."""
    conf = _base_config("router", config_file)
    listens = [listen] if isinstance(listen, str) else list(listen)
    conf.insert_json5("listen/endpoints", json.dumps(listens))
    conf.insert_json5("connect/endpoints", json.dumps(list(peers or [])))
    conf.insert_json5("adminspace/enabled", "false")
    # open returns at once, not after Zenoh's default 0.5 s "scouting delay" (time for
    # scouting that is off here: peer routers are connected, and retried, in the
    # background either way); half of a router's start-up was this wait
    conf.insert_json5("scouting/delay", "0")
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_client(connect: str = DEFAULT_ENDPOINT, timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
                stop: threading.Event | None = None, config_file: Path | None = None,
                retry_s: float = 0.5, warn: bool = True,
                timeout_name: str = "run.connect_timeout_s",
                attempt_s: float | None = None) -> zenoh.Session:
    """A client session to the router at ``connect``, retrying for ``timeout_s``
    (run.connect_timeout_s) while the router is not up yet (compose starts containers in
    any order); then a ProcessError that says where and how long it tried. A process that
    `swarmemu run` starts beside its router (ENV_ROUTER_STARTING) retries after 20 ms,
    then twice as long each time up to 0.2 s, and warns only after
    ROUTER_STARTING_QUIET_S. ``timeout_name`` is what the messages call the timeout (""
    for a single try); ``attempt_s`` caps one attempt (``client_config``)."""
    now = time.monotonic()
    deadline = now + timeout_s
    warned = not warn
    quiet_until, wait_s = 0.0, retry_s
    if os.environ.get(ENV_ROUTER_STARTING) == "1":
        quiet_until, wait_s, retry_s = now + ROUTER_STARTING_QUIET_S, 0.02, min(0.2, retry_s)
    while True:
        try:
            return zenoh.open(client_config(connect, config_file, attempt_s))
        except zenoh.ZError as e:
            left = deadline - time.monotonic()
            if stop is not None and stop.is_set():  # SIGINT/SIGTERM while it waited
                tried = timeout_s - max(0.0, left)
                raise Stopped(f"stopped while waiting for the Zenoh router at {connect} "
                                   f"({tried:.1f} s of {timeout_name}={timeout_s:g} s)"
                                   ) from e
            if left <= 0:
                within = (f"within {timeout_name}={timeout_s:g} s"
                          + (" (accepted range [0, 3600])" if timeout_name.startswith("run.")
                             else "") if timeout_name else "on its one try")
                raise ProcessError(
                    f"no Zenoh router accepted a connection at {connect} {within}; start "
                    "`swarmemu router` there, check the address, or (with --secure) this "
                    f"process's credentials. Last error: {str(e).split(' at ')[0]}") from e
            if not warned and time.monotonic() >= quiet_until:
                _LOG.warning("waiting for the Zenoh router at %s (retrying for up to %g s, "
                             "%s)", connect, timeout_s, timeout_name or "one try")
                warned = True
            if stop is not None:
                stop.wait(min(wait_s, left))
            else:
                time.sleep(min(wait_s, left))
            wait_s = min(2 * wait_s, retry_s)


def check_router(connect: str, timeout_s: float = 2.0, config_file: Path | None = None) -> str:
    """Readiness probe: open a client session to ``connect`` and see a router there.
    Returns the router's id; ProcessError when none answers within ``timeout_s``."""
    with open_client(connect, timeout_s=timeout_s, config_file=config_file, retry_s=0.2,
                     warn=False, timeout_name="--timeout",
                     attempt_s=max(0.1, timeout_s)) as session:
        routers = [str(z) for z in session.info.routers_zid()]
    if not routers:
        raise ProcessError(f"{connect} answered but no Zenoh router is behind it")
    return routers[0]


class RunSigner:
    """Signs and checks the samples of one run: a keyed BLAKE2b MAC (16 bytes) of key and
    payload with the run's secret, carried as the sample's attachment (BLAKE2b's own keyed
    mode, RFC 7693: a MAC as strong as HMAC-SHA256 at a quarter of its cost per sample;
    a secret over 64 bytes is hashed to 64 first).

    Every process of a run holds the secret (`swarmemu run` passes it in the environment,
    never on a command line or the wire); an outside client does not, so nothing it puts
    on a run's keys -- garbage or a well-formed lie -- is taken for a run's own message.
    Without a secret (processes started by hand or by compose without one) nothing is
    signed or checked. Operator keys (``netem/set``, ``fault/...``) are never signed."""

    def __init__(self, secret: str | None) -> None:
        raw = secret.encode() if secret else None
        if raw is not None and len(raw) > 64:  # BLAKE2b takes a key of 64 bytes at most
            raw = hashlib.blake2b(raw).digest()
        self.secret = raw
        self._exempt: dict[str, bool] = {}  # per key: a run has a few hundred

    @classmethod
    def from_env(cls) -> RunSigner:
        return cls(os.environ.get(ENV_RUN_SECRET) or None)

    @property
    def enabled(self) -> bool:
        return self.secret is not None

    @staticmethod
    def exempt(key: str) -> bool:
        return key.endswith(UNSIGNED_SUFFIXES) or any(p in key for p in UNSIGNED_PARTS)

    def mac(self, key: str, payload: bytes) -> bytes | None:
        if self.secret is None:
            return None
        exempt = self._exempt.get(key)
        if exempt is None:
            if len(self._exempt) >= 4096:  # keys an outside client made up: stay bounded
                self._exempt.clear()
            exempt = self._exempt[key] = self.exempt(key)
        if exempt:
            return None
        return hashlib.blake2b(key.encode() + b"\0" + payload, key=self.secret,
                               digest_size=MAC_BYTES).digest()

    def check(self, key: str, payload: bytes, attachment: bytes | None) -> bool:
        """True when the sample is the run's own (or nothing is checked)."""
        want = self.mac(key, payload)
        return want is None or (attachment is not None and hmac.compare_digest(want, attachment))

    def check_sample(self, sample: zenoh.Sample) -> bool:
        if self.secret is None:
            return True
        att = sample.attachment
        return self.check(str(sample.key_expr), sample.payload.to_bytes(),
                          att.to_bytes() if att is not None else None)


_SIGNER: RunSigner | None = None


def signer() -> RunSigner:
    """This process's signer (from SWARMEMU_RUN_SECRET, read once)."""
    global _SIGNER
    if _SIGNER is None:
        _SIGNER = RunSigner.from_env()
    return _SIGNER


class SignedPublisher:
    """A Zenoh publisher whose ``put`` signs each payload (when the run has a secret)."""

    def __init__(self, pub: zenoh.Publisher, key: str, run_signer: RunSigner) -> None:
        self._pub = pub
        self.key = key
        self._signer = run_signer

    def put(self, payload: bytes) -> None:
        mac = self._signer.mac(self.key, payload)
        if mac is None:
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=mac)

    def undeclare(self) -> None:
        self._pub.undeclare()


REQUEST_ID_MAX = 64


def request_id(sample: zenoh.Sample) -> str | None:
    """An operator request's id, carried as its sample's attachment (``swarmemu fault``,
    ``netem set``; the payload, which the log keeps, is unchanged): the world and netem
    echo it in the event that answers the request. None when absent or not a short text."""
    att = sample.attachment
    if att is None:
        return None
    try:
        text = att.to_bytes().decode("ascii")
    except UnicodeDecodeError:
        return None
    return text if 0 < len(text) <= REQUEST_ID_MAX and text.isprintable() else None


def send_request(session: zenoh.Session, run_id: str, key: str, text: str,
                 wait_s: float, answers: Callable[[Any], bool] = lambda ev: True) -> Any:
    """Put an operator request ``text`` on ``key`` with a fresh id as its attachment, and
    wait up to ``wait_s`` for the run's event that answers it (its data carries the id;
    ``answers`` filters). Returns that Event, or None (no answer in time, or ``wait_s``
    is 0: not waited for)."""
    import secrets as _secrets

    from emulator.protocol import Event

    rid = _secrets.token_hex(8)
    got: queue.Queue[Any] = queue.Queue()
    drops = DropCounter()

    def on_event(sample: zenoh.Sample) -> None:
        ev = decode_sample(sample, Event, drops)
        if (ev is not None and isinstance(ev.data, dict) and ev.data.get("request_id") == rid
                and answers(ev)):
            got.put(ev)

    sub = session.declare_subscriber(Keys(run_id).events, on_event) if wait_s > 0 else None
    try:
        session.put(key, text, attachment=rid.encode("ascii"))
        if sub is None:
            return None
        try:
            return got.get(timeout=wait_s)
        except queue.Empty:
            return None
    finally:
        if sub is not None:
            sub.undeclare()


def require_alive(session: zenoh.Session, run_id: str, role: str, connect: str,
                  timeout_s: float = 3.0) -> None:
    """A ProcessError unless run ``run_id``'s ``role`` holds its liveliness token on this
    router: an operator's request to a run that is not there (a typo in ``--run``, a run
    that ended) would otherwise go out to nobody and say it was sent."""
    key = Keys(run_id).alive(role)
    for reply in session.liveliness().get(key, timeout=timeout_s):
        if reply.ok is not None:
            return
    raise ProcessError(f"--run {run_id}: no such run on {connect} (no {role} of that run "
                       f"is alive there within {timeout_s:g} s); nothing was sent")


def declare_publisher(session: zenoh.Session, key: str, lockstep: bool) -> SignedPublisher:
    """Lockstep publishers block when a queue is full (Zenoh's default for puts is to
    drop): a lost frame input would stall the barrier or leave a hole in the log.
    Realtime keeps the default: late data is worth less than a stalled swarm."""
    if lockstep:
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    else:
        pub = session.declare_publisher(key)
    return SignedPublisher(pub, key, signer())


class Unsigned(ProtocolError):
    """A sample on a run's key without that run's signature (an outside client)."""


def decode_sample(sample: zenoh.Sample, cls: type[Message], drops: DropCounter,
                  owner_in_key: bool = False) -> Any:
    """The message in a sample, or None after counting the drop (``try_decode``): not
    signed by this run, not decodable, or (``owner_in_key``) its ``id`` is not the agent
    id in ``.../agent/<id>/...``."""
    key = str(sample.key_expr)
    if not signer().check_sample(sample):
        drops.drop(key, Unsigned(f"{cls.TYPE} on {key} is not signed by this run"))
        return None
    msg = try_decode(cls, sample.payload.to_bytes(), key, drops)
    why = Keys.foreign(key, msg) if msg is not None and owner_in_key else None
    if why is not None:
        drops.drop(key, ProtocolError(why))
        return None
    return msg


RUN_END_GRACE_S = 30.0


#: how long the world's liveliness token may be gone before the run counts as ended
#: without its summary (a native launcher has stopped everyone well before)
WORLD_LEFT_GRACE_S = 3.0


#: set once this process's session lost its router: every remote token went with it, so
#: "the world left" (or "the recorder left") would blame a role that may be running still
_ROUTER_LOST = threading.Event()


def router_gone(session: zenoh.Session) -> bool:
    """This client session has no router any more (it died, or the link to it broke)."""
    try:
        return not list(session.info.routers_zid())
    except Exception:  # noqa: BLE001 - a closed session: it cannot tell, blame nobody
        return False


def note_router_lost(session: zenoh.Session) -> bool:
    """Remember (for :func:`world_left_text`) whether ``session`` has lost its router."""
    if router_gone(session):
        _ROUTER_LOST.set()
    return _ROUTER_LOST.is_set()


def router_was_lost() -> bool:
    """This process's session lost its router (:func:`note_router_lost`)."""
    return _ROUTER_LOST.is_set()


def world_left_text(run_id: str) -> str:
    """Why this process ended without the world's summary, as it can tell (a review: when
    the router died, every process said the world had left, and the world that the
    recorder had)."""
    if _ROUTER_LOST.is_set():
        return (f"lost its Zenoh router during run {run_id} (every other process's token "
                "went with it; the world may still be running)")
    return f"the world of run {run_id} left without its summary"


def watch_world_left(session: zenoh.Session, keys: Keys, on_left: Any,
                     grace_s: float = WORLD_LEFT_GRACE_S, client: bool = True) -> Any:
    """Call ``on_left()`` once, ``grace_s`` after the world's liveliness token went, if it
    had been seen and did not come back: the world is gone, with or without its summary
    (the caller knows whether it heard one). Without a launcher (compose, several hosts)
    this is how the other roles learn that a run's world died. Returns the subscriber."""
    lock = threading.Lock()
    state: dict[str, Any] = {"seen": False, "timer": None, "called": False}

    def fire() -> None:
        with lock:
            if state["called"] or state["timer"] is None:
                return
            state["called"] = True
        if client:  # (a router's own session has no router above it)
            note_router_lost(session)
        on_left()

    def on_alive(sample: zenoh.Sample) -> None:
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                state["seen"] = True
                if state["timer"] is not None:
                    state["timer"].cancel()
                    state["timer"] = None
            elif state["seen"] and state["timer"] is None and not state["called"]:
                state["timer"] = threading.Timer(grace_s, fire)
                state["timer"].daemon = True
                state["timer"].start()

    return session.liveliness().declare_subscriber(keys.alive("world"), on_alive, history=True)


#: wall seconds, at most, a producer (world, netem, agent) keeps its session open after the
#: run's end, until the recorder has left: a session closed right after its last put can
#: lose it (netem's final statistics were lost so, 1 realtime run in 8 at 20 UAVs beside
#: two busy cores). The recorder leaves 0.004-0.16 s after the summary here, once past 2 s
#: in a fresh-clone suite; only a stopped or hung one reaches the bound
DRAIN_S = 5.0


class RecorderWatch:
    """Whether run's recorder is up, from its liveliness token: ``present`` while it is,
    ``gone`` set once a recorder that was seen has left (it leaves once its log holds the
    world's summary and netem's final statistics)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.present = False
        self.gone = threading.Event()
        self._sub = session.liveliness().declare_subscriber(keys.alive("recorder"),
                                                            self._on_alive, history=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.present = True
            self.gone.clear()
        elif self.present:
            self.present = False
            self.gone.set()

    def wait_gone(self, timeout_s: float, stop: threading.Event) -> bool:
        """Until the recorder has left (True; at once when none is up), at most
        ``timeout_s``, or until ``stop``."""
        end_by = time.monotonic() + timeout_s
        while self.present and not stop.is_set():
            left = end_by - time.monotonic()
            if left <= 0:
                return False
            self.gone.wait(min(0.05, left))
        return not self.present

    def undeclare(self) -> None:
        self._sub.undeclare()


def watch_run_end(session: zenoh.Session, run_id: str,
                  grace_s: float = RUN_END_GRACE_S) -> tuple[threading.Event, dict[str, bool]]:
    """An event set once run ``run_id``'s summary has been published, or its world has
    left without one (``watch_world_left``), and its recorder's liveliness token is gone
    (the recorder has written the log); at most ``grace_s`` after that (a hung recorder).
    Also the state: ``summary`` (heard) and ``world_left``. Only the world's summary
    counts: a sample on its key that is not a valid Summary signed by the run (when the
    run's secret is known) is dropped and counted (a review: one unsigned byte put there
    ended a compose run's router, which said the run was over).
    The subscribers live as long as ``session``."""
    from emulator.protocol import Summary

    keys = Keys(run_id)
    done = threading.Event()
    lock = threading.Lock()
    state = {"summary": False, "world_left": False, "recorder": False}
    drops = DropCounter(_LOG)

    def settle() -> None:
        if (state["summary"] or state["world_left"]) and not state["recorder"]:
            done.set()

    def ended(what: str) -> None:
        with lock:
            state[what] = True
            settle()
        timer = threading.Timer(grace_s, done.set)
        timer.daemon = True
        timer.start()

    def on_alive(sample: zenoh.Sample) -> None:
        with lock:
            state["recorder"] = sample.kind == zenoh.SampleKind.PUT
            settle()

    def on_summary(sample: zenoh.Sample) -> None:
        if decode_sample(sample, Summary, drops) is not None:
            ended("summary")

    session.declare_subscriber(keys.summary, on_summary)
    session.liveliness().declare_subscriber(keys.alive("recorder"), on_alive, history=True)
    watch_world_left(session, keys, lambda: ended("world_left"), client=False)
    return done, state
