"""`swarmemu record`: every message of a run into one MCAP file.

One channel per key expression (plus one ``tx`` channel per agent), JSON-encoded, with a
JSON Schema per record type (any MCAP tool and Foxglove read it); what each message
becomes is emulator.logformat's (docs/logs.md). Chunks are compressed
(``record.compression``, zstd by default). The header metadata record ``swarmemu`` holds
the scenario, seed, run id, version and log format. ``log_time`` is the message's sim
time (ns) so playback follows simulated time; ``publish_time`` is the wall time it was
received. The writer flushes (closes its chunk) at least once a second, so a recorder
killed with SIGKILL loses at most its last second. Invalid payloads are counted and
kept, base64, on the ``_invalid`` channel.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import zenoh
from mcap.writer import CompressionType, Writer

from emulator import __version__, bus
from emulator.config import Scenario
from emulator.keys import Keys
from emulator.logformat import LOG_FORMAT, RECORD_TYPES, LogTransform

_LOG = logging.getLogger("swarmemu.record")
FLUSH_EVERY_S = 1.0
PRODUCERS_GRACE_S = 5.0


COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
               "none": CompressionType.NONE}
#: chunk size before compression (docs/performance.md: larger chunks compress no better)
CHUNK_BYTES = 1024 * 1024
#: one encoder for every record (json.dumps with options builds a new one per call)
_JSON = json.JSONEncoder(separators=(",", ":"), check_circular=False)


class McapRecorder:
    """Writes the log records of each message (emulator.logformat) to MCAP; callable
    from one thread."""

    def __init__(self, path: Path, scenario: Scenario, run_id: str) -> None:
        self.path = path
        self.keys = Keys(run_id)
        self.transform = LogTransform(run_id)
        self._file = open(path, "wb")  # noqa: SIM115 - closed in finish()
        self.writer = Writer(self._file, compression=COMPRESSION[scenario.record.compression],
                             chunk_size=CHUNK_BYTES)
        self.writer.start(profile="", library=f"swarmemu/{__version__}")
        self.writer.add_metadata("swarmemu", {
            "version": __version__, "run_id": run_id, "seed": str(scenario.run.seed),
            "scenario": json.dumps(scenario.to_dict()), "created_unix_s": f"{time.time():.3f}",
            "log_format": LOG_FORMAT,
        })
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self.sim_ns = 0
        self._last_flush = time.monotonic()
        self.finished = False

    @property
    def invalid(self) -> int:
        return self.transform.invalid

    def _schema(self, type_name: str) -> int:
        if type_name not in self._schemas:
            self._schemas[type_name] = self.writer.register_schema(
                name=f"swarmemu.{type_name}", encoding="jsonschema",
                data=json.dumps(RECORD_TYPES[type_name].schema).encode())
        return self._schemas[type_name]

    def _channel(self, topic: str, type_name: str) -> int:
        if topic not in self._channels:
            self._channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schema(type_name),
                metadata={"type": type_name})
        return self._channels[topic]

    def write(self, key: str, payload: bytes, wall_ns: int) -> None:
        for rec in self.transform.records(key, payload):
            t = rec.obj.get("t", rec.obj.get("at_s"))
            if isinstance(t, (int, float)) and rec.type_name != "invalid":
                self.sim_ns = max(self.sim_ns, int(round(t * 1e9)))
            channel = self._channel(rec.topic, rec.type_name)
            seq = self._seq.get(channel, 0)
            self._seq[channel] = seq + 1
            self.writer.add_message(channel_id=channel, log_time=self.sim_ns,
                                    publish_time=wall_ns,
                                    data=_JSON.encode(rec.obj).encode(),
                                    sequence=seq)
            self.counts[rec.type_name] = self.counts.get(rec.type_name, 0) + 1
        self.flush_if_due()

    def flush_if_due(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_EVERY_S:
            self.writer.flush()
            self._last_flush = now

    def finish(self) -> None:
        if not self.finished:
            self.finished = True
            self.writer.finish()
            self._file.close()


def main(scenario: Scenario, run_id: str, connect: str, out: Path,
         stop: threading.Event, linger_s: float = 0.5) -> int:
    """Record until the world's summary, and world and netem have left (plus
    ``linger_s``), or SIGINT/SIGTERM.

    Each sample is written in the Zenoh callback that delivers it, under a lock (no
    hand-off to another thread per message); the main thread only waits for the end."""
    keys = Keys(run_id)
    rec = McapRecorder(out, scenario, run_id)
    lock = threading.Lock()
    done = threading.Event()
    producers: set[str] = set()  # world and netem while alive: they publish after the summary
    producers_gone = threading.Event()

    def on_alive(sample: zenoh.Sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        if role not in ("world", "netem"):
            return
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                producers.add(role)
            else:
                producers.discard(role)
            if not producers:
                producers_gone.set()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with lock:
            if not rec.finished:
                rec.write(key, sample.payload.to_bytes(), time.time_ns())
        if key == keys.summary:
            done.set()

    try:
        with zenoh.open(bus.client_config(connect)) as session:
            sub = session.declare_subscriber(keys.all(), on_sample)
            alive = session.liveliness().declare_subscriber(f"{keys.prefix}/alive/*", on_alive,
                                                            history=True)
            token = session.liveliness().declare_token(keys.alive("recorder"))
            try:
                while not stop.is_set() and not done.wait(0.2):
                    with lock:  # a quiet second still flushes what came in
                        if not rec.finished:
                            rec.flush_if_due()
                if done.is_set():
                    # netem's last statistics follow the world's summary: wait for the
                    # world and netem to leave (bounded), then for their last samples
                    producers_gone.wait(PRODUCERS_GRACE_S)
                    stop.wait(linger_s)
                alive.undeclare()
            finally:
                token.undeclare()
                sub.undeclare()
    finally:
        with lock:
            rec.finish()
    return 0
