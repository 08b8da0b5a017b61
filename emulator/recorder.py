"""`swarmemu record`: every message of a run into one MCAP file.

One channel per key expression, JSON-encoded, with a JSON Schema per message type (any
MCAP tool and Foxglove read it). The header metadata record ``swarmemu`` holds the
scenario, seed, run id and version. ``log_time`` is the world's sim time (ns) when the
message was received -- taken from the world's own truth and clock, never from a
sender's claim -- so playback follows simulated time; ``publish_time`` is the wall time
it was received. The writer flushes (closes its chunk) at least once a second, so a
recorder killed with SIGKILL loses at most its last second. Invalid payloads (not
decodable, or not signed by this run: docs/reliability.md) are counted and kept, base64,
on the ``_invalid`` channel; nothing a sender puts can make the recorder lose a message.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from mcap.writer import CompressionType, Writer

from emulator import __version__, bus
from emulator.config import Scenario
from emulator.keys import Keys
from emulator.protocol import MESSAGE_TYPES, ProtocolError

_LOG = logging.getLogger("swarmemu.record")
FLUSH_EVERY_S = 1.0
PRODUCERS_GRACE_S = 5.0
INVALID_TOPIC = "_invalid"
_MAX_NS = 2**63 - 1


class McapRecorder:
    """Writes decoded messages to MCAP; callable from one thread."""

    def __init__(self, path: Path, scenario: Scenario, run_id: str) -> None:
        self.path = path
        self.keys = Keys(run_id)
        self._file = open(path, "wb")  # noqa: SIM115 - closed in finish()
        self.writer = Writer(self._file, compression=CompressionType.NONE, chunk_size=256 * 1024)
        self.writer.start(profile="", library=f"swarmemu/{__version__}")
        self.writer.add_metadata("swarmemu", {
            "version": __version__, "run_id": run_id, "seed": str(scenario.run.seed),
            "scenario": json.dumps(scenario.to_dict()), "created_unix_s": f"{time.time():.3f}",
        })
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self.invalid = 0
        self.sim_ns = 0
        self._max_t = scenario.run.hover_s + scenario.run.duration_s + scenario.run.frame_s
        self._last_flush = time.monotonic()
        self.finished = False

    def _schema(self, type_name: str) -> int:
        if type_name not in self._schemas:
            if type_name in MESSAGE_TYPES:
                schema = MESSAGE_TYPES[type_name].json_schema()
            else:
                schema = {"type": "object", "title": type_name}
            self._schemas[type_name] = self.writer.register_schema(
                name=f"swarmemu.{type_name}", encoding="jsonschema",
                data=json.dumps(schema).encode())
        return self._schemas[type_name]

    def _channel(self, topic: str, type_name: str) -> int:
        if topic not in self._channels:
            self._channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schema(type_name),
                metadata={"type": type_name})
        return self._channels[topic]

    def write(self, key: str, payload: bytes, wall_ns: int, signed: bool = True) -> str | None:
        """Log one sample; returns its message type when it was valid (else None: it went
        to ``_invalid``). ``signed``: it carries this run's signature (bus.RunSigner)."""
        type_name = self.keys.message_type(key)
        obj: dict[str, Any]
        valid: str | None = None
        try:
            if type_name is None:
                raise ProtocolError(f"no message type is carried on {key}")
            if not signed:
                raise ProtocolError(f"{type_name} on {key} is not signed by this run")
            if type_name in ("netem_set", "fault_request"):  # operator text (never signed)
                obj = {"v": 1, "text": payload.decode("utf-8")}
            else:
                msg = MESSAGE_TYPES[type_name].decode(payload)
                obj = msg.to_json()
                if type_name in ("truth", "clock"):  # the world's clock, and only it
                    self._advance(msg.t)
            data = json.dumps(obj, separators=(",", ":")).encode()
            valid = type_name
        except (ProtocolError, UnicodeDecodeError, ValueError, OverflowError) as e:
            self.invalid += 1
            obj = {"key": key, "error": str(e), "payload_b64": base64.b64encode(payload).decode()}
            key, type_name = INVALID_TOPIC, "invalid"
            data = json.dumps(obj, separators=(",", ":")).encode()
        channel = self._channel(key, type_name)
        seq = self._seq.get(channel, 0)
        self._seq[channel] = seq + 1
        self.writer.add_message(channel_id=channel, log_time=self.sim_ns,
                                publish_time=max(0, min(wall_ns, _MAX_NS)),
                                data=data, sequence=seq)
        self.counts[type_name] = self.counts.get(type_name, 0) + 1
        self.flush_if_due()
        return valid

    def _advance(self, t: float) -> None:
        """Move the log clock to the world's sim time ``t`` (never back, never past the
        run's end by more than a frame: a lie cannot push it out of the run)."""
        if 0.0 <= t <= self._max_t:
            self.sim_ns = max(self.sim_ns, int(round(t * 1e9)))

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

    run_signer = bus.signer()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        signed = run_signer.check_sample(sample)
        with lock:
            if rec.finished:
                return
            try:
                valid = rec.write(key, sample.payload.to_bytes(), time.time_ns(), signed)
            except Exception:  # never lose the callback; count it
                _LOG.exception("could not log a sample on %s", key)
                rec.invalid += 1
                return
        # only the world's own summary ends the recording: a bad one is kept on _invalid
        if valid == "summary" and key == keys.summary:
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
