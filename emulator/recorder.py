"""`swarmemu record`: every message of a run into one MCAP file.

One channel per key expression, JSON-encoded, with a JSON Schema per record type (any
MCAP tool and Foxglove read it); what each message becomes is emulator.logformat's
(docs/logs.md). Chunks are compressed (``record.compression``, zstd by default). The
header metadata record ``swarmemu`` holds the scenario, seed, run id, version and log
format. ``log_time`` is the world's sim time (ns) when the message was received -- taken
from the world's own truth and clock, never from a sender's claim -- so playback follows
simulated time; ``publish_time`` is the wall time it was received, to the millisecond
(finer digits are scheduling noise, and cost about 5 bytes a message). The writer flushes
(closes its chunk) at least every FLUSH_EVERY_S (5) wall seconds, so a recorder killed
with SIGKILL loses at most its last 5 seconds. Invalid payloads (not decodable, or not signed by this run:
docs/reliability.md) are counted and kept, base64, on the ``_invalid`` channel; nothing a
sender puts can make the recorder lose a message.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import mcap.writer
import zenoh
import zstandard
from mcap.writer import CompressionType, Writer

from emulator import __version__, bus, foxglove_scene
from emulator.config import Scenario
from emulator.keys import Keys
from emulator.logformat import (
    LOG_FORMAT,
    META_DIGEST,
    RECORD_TYPES,
    LogClock,
    meta_digest,
    LogTransform,
    batch_record,
    batch_schema,
    batch_topic,
    batchable,
    settle_uvdar_cov,
)
from emulator.proc import settle_heap
from sensing import sensing_mode

_LOG = logging.getLogger("swarmemu.record")
#: a chunk closes at least this often (wall s): what a SIGKILLed recorder can lose. Each
#: chunk costs its indexes and a fresh compression window: closing one every second made
#: a realtime 4-UAV log 15% larger than 5 s does (docs/performance.md)
FLUSH_EVERY_S = 5.0
PRODUCERS_GRACE_S = 5.0
#: wall seconds, at most, the recorder waits after the world's summary (and netem's final
#: statistics) for the agents to leave: an agent's last ref may still be on its way (a
#: review: an agent 0.35 s late with its last step put a ref the log never had and the
#: launcher's report counted); agents leave as soon as they hear the summary
AGENTS_GRACE_S = 2.0
#: once they have: until nothing came for QUIET_S (a departure can overtake data), at most
#: QUIET_MAX_S
QUIET_S, QUIET_MAX_S = 0.05, 0.3


COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
               "none": CompressionType.NONE}
#: chunk size before compression (docs/performance.md: larger chunks compress no better)
CHUNK_BYTES = 1024 * 1024
#: zstd level of the chunks: 6 writes a 100-UAV log 5% smaller than the library's 3 for
#: 2% more recorder CPU (docs/performance.md); any zstd reader reads any level
ZSTD_LEVEL = 6


class _Zstd:
    """What ``mcap.writer`` calls as ``zstandard`` (it compresses each chunk with
    ``zstandard.compress(data)``, the library's default level): the same, at ZSTD_LEVEL."""

    def __init__(self, level: int) -> None:
        self.level = level

    def compress(self, data: bytes) -> bytes:
        return zstandard.compress(data, self.level)  # a compressor per chunk: thread-safe


mcap.writer.zstandard = _Zstd(ZSTD_LEVEL)  # type: ignore[attr-defined]
#: one encoder for every record (json.dumps with options builds a new one per call): the
#: Foxglove channels' own, so the scene's kept fragments and the records are one JSON
_JSON = foxglove_scene.JSON
_MAX_NS = 2**63 - 1
PUBLISH_TIME_NS = 1_000_000  # publish_time resolution: 1 ms


def _publish_ns(wall_ns: int) -> int:
    return max(0, min(wall_ns, _MAX_NS)) // PUBLISH_TIME_NS * PUBLISH_TIME_NS


def _compact(schema: dict) -> bytes:
    """A JSON schema as compact JSON (the summary repeats every schema uncompressed)."""
    return json.dumps(schema, separators=(",", ":")).encode()


class McapRecorder:
    """Writes the log records of each message (emulator.logformat) to MCAP; callable
    from one thread."""

    def __init__(self, path: Path, scenario: Scenario, run_id: str) -> None:
        self.path = path
        self.keys = Keys(run_id)
        self.transform = LogTransform(run_id, scenario.uvdar)
        # a frame's uvdar records are checked against the covariance model together, when
        # their batch is written (one computation for the swarm instead of one per agent)
        self.transform.defer_uvdar_cov = True
        self._file = open(path, "wb")  # noqa: SIM115 - closed in finish()
        self.writer = Writer(self._file, compression=COMPRESSION[scenario.record.compression],
                             chunk_size=CHUNK_BYTES)
        self.writer.start(profile="", library=f"swarmemu/{__version__}")
        meta = {
            "version": __version__, "run_id": run_id, "seed": str(scenario.run.seed),
            "scenario": json.dumps(scenario.to_dict()), "created_unix_s": f"{time.time():.3f}",
            "log_format": LOG_FORMAT,
        }
        meta[META_DIGEST] = meta_digest(meta)  # the record has no CRC of its own
        self.writer.add_metadata("swarmemu", meta)
        # header and metadata on disk at once: a recorder killed in its first second still
        # leaves a readable (empty) log, not a file without its magic bytes
        self.writer.flush()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        # the log's sim time (log_time): the world's truth and clock move it
        self.clock = LogClock(scenario.run.frame_s,
                              scenario.run.hover_s + scenario.run.duration_s)
        #: per batched type, the rows of the current frame (written as one ``batch`` record
        #: when the world's clock moves on, a quiet second flushes, or the log ends)
        self._batch: dict[str, list[dict[str, Any]]] = {}
        self._batch_wall_ns = 0
        #: events placed ahead of the clock (a frame's faults come just before its truth),
        #: with their scene messages: written once the clock reaches them, after the
        #: frame before's batches, so log times never go back in file order
        self._ahead: list[tuple[int, Callable[[], None]]] = []
        self._last_flush = time.monotonic()
        self.finished = False
        self.foxglove = foxglove_scene.FoxgloveFeed(foxglove_scene.SceneSetup.from_scenario(scenario))

    @property
    def invalid(self) -> int:
        return self.transform.invalid

    def _schema(self, type_name: str, of: str | None = None) -> int:
        """The schema of ``type_name``'s records; a ``batch`` of ``of`` records has its
        own, with its columns typed (logformat.batch_schema)."""
        key = type_name if of is None else f"{type_name}/{of}"
        if key not in self._schemas:
            schema = RECORD_TYPES[type_name].schema if of is None else batch_schema(of)
            self._schemas[key] = self.writer.register_schema(
                name=f"swarmemu.{type_name}", encoding="jsonschema", data=_compact(schema))
        return self._schemas[key]

    def _channel(self, topic: str, type_name: str) -> int:
        if topic not in self._channels:
            of = topic.rsplit("/", 1)[-1] if type_name == "batch" else None
            self._channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schema(type_name, of),
                metadata={"type": type_name})
        return self._channels[topic]

    def write(self, key: str, payload: bytes, wall_ns: int, signed: bool = True,
              msg: Any = None) -> str | None:
        """Log one sample; returns its message type when it was valid (else None: it went
        to ``_invalid``). ``signed``: it carries this run's signature (bus.RunSigner).
        ``msg``: the payload already decoded as its key's type (the in-process engine)."""
        records = self.transform.records(key, payload, signed=signed, msg=msg)
        decoded = self.transform.last
        valid = None if records[0].type_name == "invalid" else records[0].type_name
        if self.transform.held and not records[0].held:
            records += self.transform.release(self.clock.ns / 1e9)
        self._write_records(records, wall_ns)
        if valid in foxglove_scene.INPUT_TYPES and decoded is not None:
            # the scene channels follow the raw record (an event at its own time)
            if valid != "event":
                self.write_foxglove(decoded, wall_ns)
            else:
                self._at(self.clock.event_ns(decoded.t),
                         partial(self.write_foxglove, decoded, wall_ns))
        self.flush_if_due()
        return valid

    def _write_records(self, records: list[Any], wall_ns: int) -> None:
        for rec in records:
            if rec.held:  # an rx waiting for its transmissions' ref: written on release
                continue
            self.counts[rec.type_name] = self.counts.get(rec.type_name, 0) + 1
            if rec.type_name in ("truth", "clock"):  # the world's clock, and only it
                self._advance(rec.obj["t"])
            elif batchable(rec, self.keys):
                rows = self._batch.setdefault(rec.type_name, [])
                # other fields: a new batch (uvdar's fields are known once settled, when
                # the batch is written: it is split there)
                if rows and rec.type_name != "uvdar" and rows[0].keys() != rec.obj.keys():
                    self._write_batch(rec.type_name)
                    rows = self._batch.setdefault(rec.type_name, [])
                rows.append(rec.obj)
                self._batch_wall_ns = wall_ns
                continue
            if rec.type_name == "uvdar":
                settle_uvdar_cov([rec.obj], self.transform.cov_model)
            data = _JSON.encode(rec.obj).encode()
            if rec.type_name == "event":
                self._at(self.clock.event_ns(rec.obj.get("t")),
                         partial(self._add, rec.topic, rec.type_name, data, wall_ns))
            else:
                self._add(rec.topic, rec.type_name, data, wall_ns)

    def _at(self, log_ns: int, write: Callable[..., None]) -> None:
        """``write(log_ns=log_ns)`` now, or once the clock reaches ``log_ns``."""
        self._ahead.append((log_ns, partial(write, log_ns=log_ns)))
        self._release_ahead()

    def _release_ahead(self, final: bool = False) -> None:
        """Write the held events the clock has reached (all of them at the end), in the
        order they came."""
        while self._ahead and (final or self._ahead[0][0] <= self.clock.ns):
            self._ahead.pop(0)[1]()

    def _add(self, topic: str, type_name: str, data: bytes, wall_ns: int,
             log_ns: int | None = None) -> None:
        channel = self._channel(topic, type_name)
        seq = self._seq.get(channel, 0)
        self._seq[channel] = seq + 1
        self.writer.add_message(channel_id=channel,
                                log_time=self.clock.ns if log_ns is None else log_ns,
                                publish_time=_publish_ns(wall_ns), data=data, sequence=seq)

    def _write_batch(self, type_name: str) -> None:
        rows = self._batch.pop(type_name)
        topic = batch_topic(self.keys, type_name)
        if type_name != "uvdar":  # split as they came (a record with other fields)
            self._add(topic, "batch", _JSON.encode(batch_record(type_name, rows)).encode(),
                      self._batch_wall_ns)
            return
        settle_uvdar_cov(rows, self.transform.cov_model)
        start = 0
        for end in range(1, len(rows) + 1):  # runs of rows with the same fields, in order
            if end == len(rows) or rows[end].keys() != rows[start].keys():
                self._add(topic, "batch", _JSON.encode(
                    batch_record(type_name, rows[start:end])).encode(), self._batch_wall_ns)
                start = end

    def _write_batches(self) -> None:
        # in the order the frame's first rows came, but the refs before the rx: a bundle
        # the hold released because its transmissions are in the ref batch comes after it
        # (a review: rx k opened the frame's rx batch, rx k+1 joined it, and 152 deliveries
        # preceded the ref that carried their transmission)
        order = list(self._batch)
        if "ref" in order and "rx" in order and order.index("ref") > order.index("rx"):
            order.remove("ref")
            order.insert(order.index("rx"), "ref")
        for type_name in order:
            self._write_batch(type_name)

    def _advance(self, t: float) -> None:
        """Move the log clock to the world's sim time ``t`` (:class:`LogClock`); the
        frame's batches are written first, at the frame's time."""
        new = self.clock.moved(t)
        if new is not None:
            self._write_batches()
            self.clock.ns = new
            self._release_ahead()

    def write_foxglove(self, msg: Any, wall_ns: int, log_ns: int | None = None) -> None:
        """The Foxglove channels (/scene, /tf, /events, /order) derived from ``msg``
        (emulator.foxglove_scene), logged at the sim time of the message that made them."""
        for topic, data in self.foxglove.feed_encoded(msg):
            if topic not in self._channels:
                name, _ = foxglove_scene.CHANNELS[topic]
                schema_id = self.writer.register_schema(
                    name=name, encoding="jsonschema",
                    data=_compact(foxglove_scene.schema(topic)))
                self._channels[topic] = self.writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=schema_id,
                    metadata={"derived": "foxglove"})
            channel = self._channels[topic]
            seq = self._seq.get(channel, 0)
            self._seq[channel] = seq + 1
            self.writer.add_message(channel_id=channel,
                                    log_time=self.clock.ns if log_ns is None else log_ns,
                                    publish_time=_publish_ns(wall_ns),
                                    data=data, sequence=seq)

    def flush_if_due(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_EVERY_S:
            self._write_batches()
            self.writer.flush()
            self._last_flush = now

    def finish(self) -> None:
        if not self.finished:
            self._write_records(self.transform.release(None), time.time_ns())
            self._write_batches()
            self._release_ahead(final=True)
            self.finished = True
            self.writer.finish()
            self._file.close()


def wait_for_the_last(final: threading.Event, producers_gone: threading.Event,
                      stop: threading.Event, grace_s: float, linger_s: float) -> bool:
    """After the world's summary: until netem's final statistics are in (``final``: they
    follow the summary, so the log is complete), or else until netem has left (at most
    ``grace_s``; ``producers_gone``) and ``linger_s`` more for its last samples (a
    departure can overtake data). True when netem's final statistics ended the wait. (The
    world publishes nothing after its summary, and waits for this recorder to leave: until
    25 Dec this waited for the world too, 5 s whenever netem died.)"""
    end_by = time.monotonic() + grace_s
    while not (final.is_set() or producers_gone.is_set() or stop.is_set()):
        if time.monotonic() >= end_by:
            break
        final.wait(0.02)
    if not (final.is_set() or stop.is_set()):
        final.wait(linger_s)
    return final.is_set()


def wait_for_the_agents(agents_gone: threading.Event, last_heard: list[float],
                        stop: threading.Event, grace_s: float = AGENTS_GRACE_S,
                        quiet_s: float = QUIET_S, quiet_max_s: float = QUIET_MAX_S) -> bool:
    """After the summary: until every agent's token is gone (at most ``grace_s``), then
    until nothing was heard for ``quiet_s`` (``last_heard[0]``: the monotonic time of the
    latest sample; at most ``quiet_max_s``). True when the agents had all left."""
    end_by = time.monotonic() + grace_s
    while not agents_gone.is_set() and not stop.is_set() and time.monotonic() < end_by:
        agents_gone.wait(0.02)
    quiet_by = time.monotonic() + quiet_max_s
    while not stop.is_set():
        now = time.monotonic()
        if now - last_heard[0] >= quiet_s or now >= quiet_by:
            break
        time.sleep(min(quiet_s, max(0.001, quiet_by - now)))
    return agents_gone.is_set()


def main(scenario: Scenario, run_id: str, connect: str, out: Path,
         stop: threading.Event, linger_s: float = 0.5) -> int:
    """Record until the world's summary and netem's final statistics are in, or SIGINT/
    SIGTERM; without netem's (it died, or the run has none), until netem has left, plus
    ``linger_s``; then until the agents have left (their last refs), at most
    AGENTS_GRACE_S, and nothing came for QUIET_S.

    Each sample is written in the Zenoh callback that delivers it, under a lock (no
    hand-off to another thread per message); the main thread only waits for the end."""
    keys = Keys(run_id)
    rec: McapRecorder | None = None  # made once connected: no router, no log file
    lock = threading.Lock()
    done = threading.Event()
    final = threading.Event()  # netem's last statistics are in
    producers: set[str] = set()  # world and netem while alive (world: for the run's start)
    netem_gone = threading.Event()  # netem, which publishes after the summary, has left
    agents: set[str] = set()  # the agents' tokens up
    agents_gone = threading.Event()
    agents_gone.set()  # (none yet)
    last_heard = [time.monotonic()]  # when the latest sample came (for the end's quiet)

    def on_alive(sample: zenoh.Sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        if role not in ("world", "netem"):
            return
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                producers.add(role)
                if role == "netem":
                    netem_gone.clear()
            else:
                producers.discard(role)
                if role == "netem":
                    netem_gone.set()

    def on_agent(sample: zenoh.Sample) -> None:
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                agents.add(str(sample.key_expr))
                agents_gone.clear()
            else:
                agents.discard(str(sample.key_expr))
                if not agents:
                    agents_gone.set()

    run_signer = bus.signer()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if keys.is_hello(key):  # greetings before an agent's token: plumbing (emulator/hello.py)
            return
        signed = run_signer.check_sample(sample)
        with lock:
            last_heard[0] = time.monotonic()
            if rec is None or rec.finished:
                return
            try:
                valid = rec.write(key, sample.payload.to_bytes(), time.time_ns(), signed)
            except Exception:  # never lose the callback; count it
                _LOG.exception("could not log a sample on %s", key)
                rec.transform.invalid += 1  # (rec.invalid reads this count)
                return
            last_stats = valid == "netem_stats" and rec.transform.last.final
        # only the world's own summary ends the recording: a bad one is kept on _invalid
        if valid == "summary" and key == keys.summary:
            done.set()
        elif last_stats and key == keys.netem_stats:
            final.set()

    world_left = threading.Event()  # without a launcher: its world died
    try:
        with bus.open_client(connect, scenario.run.connect_timeout_s, stop) as session:
            rec = McapRecorder(out, scenario, run_id)
            sub = session.declare_subscriber(keys.all(), on_sample)
            alive = session.liveliness().declare_subscriber(f"{keys.prefix}/alive/*", on_alive,
                                                            history=True)
            agents_alive = session.liveliness().declare_subscriber(keys.alive_agents(),
                                                                   on_agent, history=True)
            watcher = bus.watch_world_left(session, keys, world_left.set)
            token = session.liveliness().declare_token(keys.alive("recorder"))
            settle_heap()
            try:
                while not stop.is_set() and not done.wait(0.2) and not world_left.is_set():
                    with lock:  # a quiet second still flushes what came in
                        if rec is not None and not rec.finished:
                            rec.flush_if_due()
                with lock:
                    netem_up = "netem" in producers
                    if not netem_up:
                        netem_gone.set()  # (never came, or gone already)
                if done.is_set() and (sensing_mode(scenario).uses_radio or netem_up):
                    # without a radio the launcher starts no netem, and the summary is the
                    # last message: waiting for netem's final statistics (or the world's
                    # departure, which waits for ours) held every UVDAR run 5 s (a
                    # review). A netem started anyway (compose starts one) still has its
                    # final statistics logged.
                    wait_for_the_last(final, netem_gone, stop, PRODUCERS_GRACE_S, linger_s)
                if done.is_set():
                    # the agents' last refs: each agent leaves once it heard the summary,
                    # after its last step (the launcher's report counts what comes later)
                    wait_for_the_agents(agents_gone, last_heard, stop)
                agents_alive.undeclare()
                alive.undeclare()
                watcher.undeclare()
            finally:
                token.undeclare()
                sub.undeclare()
    finally:
        if rec is not None:
            with lock:
                rec.finish()
    # stopped (SIGINT, SIGTERM) before the world's summary: not the run's end (the launcher
    # counts a recorder that leaves early as a death, whatever its status)
    if done.is_set():
        return 0
    if world_left.is_set() and not stop.is_set():
        print(f"swarmemu record: {bus.world_left_text(run_id)}; the "
              f"log {out} is closed with what came before", file=sys.stderr, flush=True)
        return 2
    return 130
