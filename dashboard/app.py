"""The dashboard process: attach read-only to a running swarm, show it live.

Threads and hand-offs (it must never slow the swarm down):

- Zenoh callback threads only copy each sample's bytes into a :class:`MessageBuffer`
  (a short lock around one dict/deque store; they never decode, render or wait on
  the UI): a dict per key for state-like messages (clock, each agent's ref/uvdar,
  netem stats, summary: newest wins) and a bounded deque for the ordered ones (truth
  frames, events, liveliness changes: the oldest fall off when the UI is slow).
- The UI thread, at ``refresh_hz`` (5 Hz), drains the buffer and decodes (validating
  and counting invalid messages, emulator.protocol) only what it will use: the newest
  message of each key, every event, and of the truth frames the newest plus each one a
  1 Hz psi sample needs (found by a cheap msgpack peek at ``t``/``phase``). Decoding
  after the newest-wins step is what keeps the dashboard cheap when a lockstep run
  goes several times faster than real time. It then freezes a
  :class:`~dashboard.snapshot.Snapshot` and renders it with
  :func:`dashboard.render.render` in a rich ``Live`` on the alternate screen.
- A key thread (only when stdin is a terminal) reads stdin in cbreak mode: ``q``
  quits the dashboard (status 0; the swarm keeps running), ``l`` toggles links.

It publishes nothing and declares no liveliness token: attaching or leaving never
changes the run. ``time.monotonic`` paces the screen only; it never feeds the sim.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

import msgpack
import zenoh
from rich.console import Console
from rich.live import Live

from dashboard.render import render
from dashboard.snapshot import Obstacle, Snapshot, SnapshotBuilder
from emulator import bus
from emulator.bus import DEFAULT_ENDPOINT, open_client
from emulator.config import Scenario
from emulator.errors import ConfigError, EmulatorError, ProtocolError
from emulator.keys import Keys, check_run_id
from emulator.protocol import MESSAGE_TYPES, DropCounter, Event, Truth, try_decode
from emulator.standing import ask_standing

_LOG = logging.getLogger("swarmemu.dashboard")
_LOG.addHandler(logging.NullHandler())  # no stderr fallback when propagation is off

REFRESH_HZ = 5.0
ORDERED_KEPT = 256
"""Truth frames, events and liveliness changes buffered between two refreshes."""

_ORDERED_TYPES = ("truth", "event")
"""Kept in arrival order; every other type is newest-wins per key."""


def _valid_run_id(run: str) -> bool:
    try:
        check_run_id(run)
    except ConfigError:
        return False
    return True


class MessageBuffer:
    """Bounded hand-off from Zenoh callback threads to the UI thread (newest wins)."""

    def __init__(self, ordered_kept: int = ORDERED_KEPT) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, Any] = {}
        self._ordered: deque[Any] = deque(maxlen=ordered_kept)
        self.overflowed = 0
        """Ordered items that fell off because the UI did not drain in time."""

    def put_latest(self, key: str, item: Any) -> None:
        with self._lock:
            self._latest[key] = item

    def put_ordered(self, item: Any) -> None:
        with self._lock:
            if len(self._ordered) == self._ordered.maxlen:
                self.overflowed += 1
            self._ordered.append(item)

    def drain(self) -> tuple[list[Any], dict[str, Any]]:
        """(ordered items in arrival order, newest item per key); empties the buffer."""
        with self._lock:
            ordered, self._ordered = list(self._ordered), deque(maxlen=self._ordered.maxlen)
            latest, self._latest = self._latest, {}
        return ordered, latest


class _Liveliness:
    """A liveliness change of ``alive/agent/<id>``, as queued for the builder."""

    __slots__ = ("agent_id", "alive")

    def __init__(self, agent_id: int, alive: bool) -> None:
        self.agent_id, self.alive = agent_id, alive


class _Standing:
    """An event the world answered the attach query with (a fault active, an agent lost
    before the dashboard attached), as queued for the builder."""

    __slots__ = ("key", "raw")

    def __init__(self, key: str, raw: bytes) -> None:
        self.key, self.raw = key, raw


def _peek_truth(raw: bytes) -> tuple[float, str] | None:
    """(t, phase) of a truth payload by a msgpack peek, None when it does not look like
    one (the decode then validates and counts the drop)."""
    try:
        body = msgpack.unpackb(raw, raw=False, strict_map_key=True)
        t, phase = body["t"], body["phase"]
    except Exception:  # undecodable or not a truth
        return None
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not isinstance(phase, str):
        return None
    return float(t), phase


class Feed:
    """Read-only attachment of one session to one run; :meth:`poll` gives snapshots.

    With ``run_id`` None it first listens to ``swarm/*/clock`` and attaches to the
    first run heard. The launcher can use it on its own session for
    :func:`status_line`. Closing undeclares the subscribers, never the session."""

    def __init__(self, session: zenoh.Session, run_id: str | None = None, *,
                 sensing: str | None = None, d_p_m: float | None = None,
                 obstacles: tuple[Obstacle, ...] = (), duration_s: float | None = None,
                 drops: DropCounter | None = None, order_of_motion: bool = False) -> None:
        self._session = session
        self._builder_args: dict[str, Any] = {"sensing": sensing, "d_p_m": d_p_m,
                                              "obstacles": obstacles, "duration_s": duration_s,
                                              "order_of_motion": order_of_motion}
        self._drops = drops or DropCounter(_LOG)
        # the run's secret, when this process has it (the dashboard `swarmemu run` starts,
        # or SWARMEMU_RUN_SECRET given by hand): then a message not signed with it is
        # dropped and counted, as every other process of the run does
        self._signer = bus.signer()
        self._buffer = MessageBuffer()
        self._subscribers: list[Any] = []
        self._discovered: str | None = None
        self._discovery: Any = None
        self.builder = SnapshotBuilder(None, **self._builder_args)
        self.keys: Keys | None = None
        if run_id is not None:
            self._attach(check_run_id(run_id))
        else:
            self._discovery = session.declare_subscriber("swarm/*/clock", self._on_discovery)

    @classmethod
    def for_scenario(cls, session: zenoh.Session, run_id: str | None,
                     scenario: Scenario | None) -> Feed:
        """A feed that knows the scenario's sensing mode, D_p and obstacles."""
        if scenario is None:
            return cls(session, run_id)
        return cls(session, run_id, sensing=scenario.sensing.mode,
                   d_p_m=scenario.flocking.d_p_m, duration_s=scenario.run.duration_s,
                   obstacles=scenario.world.obstacles,
                   order_of_motion=scenario.flocking.virtual_heading)

    # Zenoh callbacks: decode, store, return. Never block, never raise.

    def _on_discovery(self, sample: zenoh.Sample) -> None:
        if self._discovered is None:
            parts = str(sample.key_expr).split("/")
            if len(parts) == 3 and _valid_run_id(parts[1]):
                self._discovered = parts[1]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        keys = self.keys
        if keys is None:
            return
        key = str(sample.key_expr)
        kind = keys.message_type(key)
        cls = MESSAGE_TYPES.get(kind or "")
        if cls is None:
            return
        if not self._signer.check_sample(sample):  # with the run's secret: only its own
            self._drops.drop(key, bus.Unsigned(f"{kind} on {key} is not signed by this run"))
            return
        raw = sample.payload.to_bytes()
        if kind in _ORDERED_TYPES:
            self._buffer.put_ordered((key, cls, raw))
        else:
            if Keys.agent_id(key) is not None and self._decode(cls, raw, key) is None:
                return  # a lie on an agent's key must not replace its own newest message
            self._buffer.put_latest(key, (cls, raw))

    def _on_standing(self, reply: zenoh.Reply) -> None:
        sample = reply.ok
        keys = self.keys
        if sample is None or keys is None:
            return
        key = str(sample.key_expr)
        if key != keys.events:
            return
        if not self._signer.check_sample(sample):
            self._drops.drop(key, bus.Unsigned(f"event on {key} is not signed by this run"))
            return
        self._buffer.put_ordered(_Standing(key, sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        agent_id = Keys.agent_id(str(sample.key_expr))
        if agent_id is not None:
            self._buffer.put_ordered(_Liveliness(agent_id,
                                                 sample.kind == zenoh.SampleKind.PUT))

    def _attach(self, run: str) -> None:
        self.keys = keys = Keys(run)
        self.builder = SnapshotBuilder(run, **self._builder_args)
        # Only what the screen uses: odom and rx would be most of the traffic for nothing.
        for key in (keys.clock, keys.truth, keys.events, keys.netem_stats, keys.summary,
                    keys.agents("ref"), keys.agents("uvdar")):
            self._subscribers.append(self._session.declare_subscriber(key, self._on_sample))
        self._subscribers.append(self._session.liveliness().declare_subscriber(
            keys.alive_agents(), self._on_alive, history=True))
        # what started before the attach and still holds: the world's standing events
        # (active faults, lost agents; docs/protocol.md, "Standing events")
        ask_standing(self._session, keys, self._on_standing)

    @property
    def run(self) -> str | None:
        return self.keys.run if self.keys is not None else None

    def poll(self) -> Snapshot:
        """Take in everything received since the last poll; the current snapshot."""
        if self.keys is None and self._discovered is not None:
            with contextlib.suppress(zenoh.ZError):
                self._discovery.undeclare()
            self._discovery = None
            self._attach(self._discovered)
        b = self.builder
        ordered, latest = self._buffer.drain()
        newest_truth = max((n for n, item in enumerate(ordered)
                            if isinstance(item, tuple) and item[1] is Truth),
                           default=-1)
        # the newest truth frame skipped since the last one taken: taken after all when
        # the psi series may hold it (a sample between it and the next frame taken), or
        # when the next frame taken is older (the skipped one makes that one late)
        pending: tuple[str, bytes, float] | None = None
        for n, item in enumerate(ordered):
            if isinstance(item, _Liveliness):
                b.ingest_liveliness(item.agent_id, item.alive)
                continue
            if isinstance(item, _Standing):
                standing = self._decode(Event, item.raw, item.key)
                if standing is not None:
                    b.ingest_standing(standing)
                continue
            key, cls, raw = item
            if cls is Truth:
                peek = _peek_truth(raw)
                if n != newest_truth and peek is not None and not b.wants_truth(*peek):
                    if pending is None or peek[0] >= pending[2]:
                        pending = (key, raw, peek[0])
                    continue
                if pending is not None and (peek is None or peek[0] < pending[2]
                                            or b.needs_skipped_before(*peek)):
                    held = try_decode(Truth, pending[1], pending[0], self._drops)
                    if held is not None:
                        b.ingest(held)
                pending = None
            msg = self._decode(cls, raw, key)
            if msg is not None:
                b.ingest(msg)
        for key, (cls, raw) in latest.items():
            msg = self._decode(cls, raw, key)
            if msg is not None:
                b.ingest(msg)
        b.invalid_dashboard = self._drops.total
        return b.snapshot()

    def _decode(self, cls: type, raw: bytes, key: str) -> Any:
        """The message, or None after counting the drop: not decodable, or one agent's
        key speaking for another (as the world and netem drop it)."""
        msg = try_decode(cls, raw, key, self._drops)
        why = Keys.foreign(key, msg) if msg is not None else None
        if why is not None:
            self._drops.drop(key, ProtocolError(why))
            return None
        return msg

    def close(self) -> None:
        subs = self._subscribers + ([self._discovery] if self._discovery is not None else [])
        self._subscribers, self._discovery = [], None
        for sub in subs:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()

    def __enter__(self) -> Feed:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def status_line(s: Snapshot) -> str:
    """One line for logs and non-terminal output, e.g.

    ``run r1 lockstep t=12.3/250.0s rtf=3.20 agents=4/4 phase=swarming psi=0.98 mu=0.97
    t*=9s net=92.1% invalid=0``."""
    if s.run is None:
        return "dashboard: waiting for a run to publish swarm/*/clock"
    if s.messages == 0 and s.invalid_dashboard:
        return (f"run {s.run}: nothing valid heard yet; {s.invalid_dashboard} messages dropped "
                "as invalid or not signed by this run (is SWARMEMU_RUN_SECRET the run's?)")
    if s.messages == 0:
        # a replay's word on its log holds here too (a review: a log cut inside its first
        # chunk replays nothing, and the line said it waited for the world, not that the
        # log is damaged)
        flags = " log=" + ",".join(s.log_flags) if s.log_flags else ""
        if "ends_early" in s.log_flags:
            return f"run {s.run}: the log ends before anything of the run could be shown{flags}"
        return (f"run {s.run}: nothing heard yet (waiting for its world's clock and truth)"
                + flags)
    parts = [f"run {s.run}", s.mode or "?"]
    parts.append(f"t={s.t_s:.1f}/{s.duration_s:.1f}s" if s.duration_s else f"t={s.t_s:.1f}s")
    parts.append(f"rtf={s.rtf:.2f}")
    parts.append(f"agents={s.alive}/{s.expected}")
    dead = [str(a.id) for a in s.dead]
    if dead:
        parts.append("lost=" + ",".join(dead[:10]) + ("…" if len(dead) > 10 else ""))
    parts.append(f"phase={s.phase or '?'}")
    if s.psi_now is not None:
        parts.append(f"psi={s.psi_now:.2f}")
    if s.mu is not None:
        parts.append(f"mu={s.mu:.2f}")
    if s.t_star_s is not None:
        parts.append(f"t*={s.t_star_s:.0f}s")
    if s.order_since_s is not None and (s.mu is not None or s.psi_now is not None):
        parts.append(f"order_since={s.order_since_s:.1f}s")  # attached late: partial
    if s.network is not None:
        parts.append(f"net={100 * s.network.delivery_ratio:.1f}%")
    parts.append(f"invalid={s.invalid_total}")
    if s.log_flags:
        parts.append("log=" + ",".join(s.log_flags))
    if s.finished:
        parts.append("finished")
    return " ".join(parts)


class _KeyReader:
    """Reads single keys from a terminal stdin in cbreak mode, in a daemon thread."""

    def __init__(self, on_key: Callable[[str], None]) -> None:
        self._on_key = on_key
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._saved: Any = None
        self._fd = -1

    def __enter__(self) -> _KeyReader:
        try:
            fd = sys.stdin.fileno()
        except (AttributeError, OSError, ValueError):
            return self
        if not os.isatty(fd):
            return self
        import termios
        import tty

        self._fd = fd
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self._thread = threading.Thread(target=self._run, name="dashboard-keys", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._fd], [], [], 0.1)
            if not ready:
                continue
            try:
                data = os.read(self._fd, 32)
            except OSError:
                return
            if not data:
                return
            for ch in data.decode("utf-8", "ignore"):
                self._on_key(ch)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._saved is not None:
            import termios

            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)


@contextlib.contextmanager
def _sigterm_quits(quit_event: threading.Event) -> Iterator[None]:
    """SIGTERM ends the dashboard like ``q`` (terminal restored) when we own the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda *_: quit_event.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_live(feed: Feed, console: Console, *, refresh_hz: float = REFRESH_HZ,
             show_links: bool = True, max_wall_s: float | None = None) -> int:
    """The interactive screen until ``q`` (or SIGTERM, or ``max_wall_s``). Returns 0."""
    quit_event = threading.Event()
    links = [show_links]

    def on_key(ch: str) -> None:
        if ch in "qQ":
            quit_event.set()
        elif ch in "lL":
            links[0] = not links[0]

    period_s = 1.0 / refresh_hz
    start = time.monotonic()
    with _sigterm_quits(quit_event), _KeyReader(on_key), \
            Live(console=console, screen=True, auto_refresh=False,
                 redirect_stdout=False, redirect_stderr=False) as live:
        while not quit_event.is_set():
            tick = time.monotonic()
            size = (console.size.width, console.size.height)
            live.update(render(feed.poll(), size, links[0]), refresh=True)
            if max_wall_s is not None and tick - start >= max_wall_s:
                break
            quit_event.wait(max(0.0, period_s - (time.monotonic() - tick)))
    return 0


def run_status(feed: Feed, console: Console, *, every_s: float = 5.0,
               refresh_hz: float = REFRESH_HZ, max_wall_s: float | None = None) -> int:
    """Non-terminal output: a :func:`status_line` every ``every_s`` (and a last one) until
    the run finishes, SIGTERM, or ``max_wall_s``. Drains the feed at ``refresh_hz``
    meanwhile so no truth frame falls off the buffer. Returns 0."""
    quit_event = threading.Event()
    start = time.monotonic()
    next_line = start
    with _sigterm_quits(quit_event):
        while True:
            snap = feed.poll()
            now = time.monotonic()
            done = (snap.finished or quit_event.is_set() or getattr(feed, "exhausted", False)
                    or (max_wall_s is not None and now - start >= max_wall_s))
            if now >= next_line or done:
                console.print(status_line(snap), markup=False, highlight=False, soft_wrap=True)
                next_line = now + every_s
            if done:
                return 0
            quit_event.wait(1.0 / refresh_hz)


def main(endpoint: str = DEFAULT_ENDPOINT, run_id: str | None = None, *,
         scenario: Scenario | None = None, refresh_hz: float = REFRESH_HZ,
         show_links: bool = True, status_every_s: float = 5.0,
         max_wall_s: float | None = None, console: Console | None = None) -> int:
    """Attach to the swarm behind the router at ``endpoint`` and show it; the exit status.

    ``run_id`` None attaches to the first run heard on ``swarm/*/clock``. ``scenario``
    (optional) supplies the sensing mode, D_p for the exchange-mode links and the
    obstacles. On a terminal: the live screen (``q`` quits with 0); otherwise a
    :func:`status_line` every ``status_every_s`` until the run's summary arrives.
    ``max_wall_s`` bounds the wall time (tests, scripted captures). Returns 1 when the
    router cannot be reached, 130 on Ctrl-C.
    """
    if run_id is not None:
        check_run_id(run_id)
    console = console or Console()
    interactive = console.is_terminal and not console.is_dumb_terminal
    try:
        session = open_client(endpoint, timeout_s=0.0, timeout_name="", attempt_s=5.0)
    except (zenoh.ZError, EmulatorError) as e:
        console.print(f"dashboard: cannot reach a Zenoh router at {endpoint} ({e}); "
                      "is the run up, is --connect its router, and (a --secure run) is "
                      "--zenoh-config the dashboard's credentials file?", markup=False)
        return 1
    # Drop warnings would tear the full-screen display; their count is in the header.
    propagate = _LOG.propagate
    _LOG.propagate = not interactive
    try:
        with session, Feed.for_scenario(session, run_id, scenario) as feed:
            if interactive:
                return run_live(feed, console, refresh_hz=refresh_hz, show_links=show_links,
                                max_wall_s=max_wall_s)
            return run_status(feed, console, every_s=status_every_s, refresh_hz=refresh_hz,
                              max_wall_s=max_wall_s)
    except KeyboardInterrupt:
        return 130
    finally:
        _LOG.propagate = propagate
