"""The MCAP log's layout: every record type, its JSON Schema, and the message -> record step.

Pure (no I/O, no clock): the recorder feeds it ``(key, payload)`` as they come off the bus
and writes what it returns; ``swarmemu report`` reads the records back through
:func:`deliveries` and the record types below. ``docs/logs.md`` documents the layout.

Most wire messages are logged as they are (their JSON form). Three are not, so the log
grows with the traffic and not with N^2 copies of it:

- ``ref``: its ``payloads`` -- the radio transmissions -- are logged once, decoded, as
  the record's ``tx`` list (no further message per transmission).
- ``rx``: one compact ``rx`` record per bundle -- receiver, delivered time, and per
  delivery the source, sequence number and fate -- instead of a copy of each payload.
  A delivered payload whose bytes are not those of a logged transmission (corrupted by
  netem, or its transmission is unknown) is kept raw, once, on ``_invalid``.
- ``uvdar``: detections as arrays (struct of arrays), not a map per detection, without
  their covariances when those are the model's function of the other fields
  (emulator.uvdar_cov): the reader recomputes them bit for bit.

The records of the per-agent types in :data:`BATCHED` are written a frame at a time: one
``batch`` record per type holds the frame's records of every agent as columns (a message
per agent costs its MCAP header and index entry, 20 to 40 bytes, more than most records
compress to). :func:`unbatch` gives the records back exactly, each with its agent's key.

Adding a record type (e.g. a scene channel) means one entry in :data:`RECORD_TYPES`.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import itertools
import json
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from emulator.config import UvdarConfig
from emulator.errors import ProtocolError
from emulator.keys import Keys
from emulator.protocol import MESSAGE_TYPES, PROTOCOL_VERSION, Pose, Ref, Rx, Uvdar
from emulator.uvdar_cov import CovModel

#: the ``log_format`` entry of the ``swarmemu`` metadata record; logs without it are older
LOG_FORMAT = "4"
#: formats this version reads: 3 writes a record per agent per frame (no ``batch``), 2
#: also keeps every UVDAR covariance
READ_FORMATS = ("2", "3", "4")
INVALID_TOPIC = "_invalid"

#: fate of one delivery in an ``rx`` record
FATE_OK = 0  # the bytes of the logged transmission (src, seq)
FATE_CORRUPT = 1  # other bytes (netem corrupted them): raw on _invalid
FATE_UNMATCHED = 2  # valid pose, but its transmission is not in the log (yet): raw on _invalid
FATES = {FATE_OK: "ok", FATE_CORRUPT: "corrupt", FATE_UNMATCHED: "unmatched"}

#: sim seconds a transmission is remembered to match deliveries (beyond the netem delays)
TX_MEMORY_S = 60.0
#: sim seconds an rx bundle with a valid pose of no logged transmission waits for the ref
#: that carries it: the recorder hears the sender's ref and netem's rx from two processes,
#: and on a loaded machine the rx can come first
HOLD_S = 1.0


def _schema(title: str, doc: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "description": doc, "type": "object", "properties": props,
            "required": list(props)}


def _num(doc: str) -> dict[str, Any]:
    return {"type": "number", "description": doc}


def _int(doc: str) -> dict[str, Any]:
    return {"type": "integer", "description": doc}


def _arr(kind: str, doc: str) -> dict[str, Any]:
    return {"type": "array", "items": {"type": kind}, "description": doc}


_V = {"type": "integer", "const": PROTOCOL_VERSION, "description": "protocol version"}


def _without(schema: dict[str, Any], *fields: str) -> dict[str, Any]:
    out = dict(schema, properties={k: v for k, v in schema["properties"].items()
                                   if k not in fields})
    out["required"] = [r for r in schema["required"] if r not in fields]
    return out


@dataclass(frozen=True)
class RecordType:
    """One record type of the log: its JSON Schema and the wire message it stands for
    (``counts_as``: the report counts one such message per record; None for records the
    recorder derived from another message)."""

    name: str
    schema: dict[str, Any]
    counts_as: str | None
    doc: str


def _record_types() -> dict[str, RecordType]:
    types: dict[str, RecordType] = {}
    for name, cls in MESSAGE_TYPES.items():
        if name in ("pose", "join", "hello"):  # never logged on a key of their own
            continue
        types[name] = RecordType(name, cls.json_schema(), name, "the wire message as JSON")
    pose_props = {k: v for k, v in Pose.json_schema()["properties"].items() if k != "v"}
    ref_schema = _without(Ref.json_schema(), "payloads")
    ref_schema["properties"]["tx"] = {
        "type": "array", "description": "the radio transmissions of this frame, decoded (valid "
        "pose broadcasts, in order; an invalid one is kept raw on _invalid)",
        "items": {"type": "object", "properties": pose_props, "required": list(pose_props)}}
    ref_schema["required"].append("tx")
    types["ref"] = RecordType("ref", ref_schema, "ref",
                              "the wire message with its `payloads` decoded as `tx`")
    rx_schema = _without(Rx.json_schema(), "payloads")
    rx_schema["description"] = "deliveries of one rx bundle"
    rx_schema["properties"].update({
        "src": _arr("integer", "per delivery: sender id (-1: unknown, corrupted)"),
        "seq": _arr("integer", "per delivery: sender sequence number (-1: unknown)"),
        "fate": _arr("integer", "per delivery: 0 ok (the logged transmission's bytes), "
                     "1 corrupt, 2 unmatched (both kept raw on _invalid)")})
    rx_schema["required"] += ["src", "seq", "fate"]
    types["rx"] = RecordType("rx", rx_schema, "rx",
        "deliveries of one bundle, in delivery order: `src`, `seq`, `fate` arrays")
    types["uvdar"] = RecordType("uvdar", _schema("uvdar", "UVDAR detections, struct of arrays", {
        "v": _V, "k": _int("frame index"), "t": _num("sim time (s)"), "id": _int("observer id"),
        "ids": _arr("integer", "detected neighbour ids"),
        "x": _arr("number", "x (m, observer body frame, forward)"),
        "y": _arr("number", "y (m, left)"), "z": _arr("number", "z (m, up)"),
        "n": _arr("integer", "image points of each estimate (-1: the wire gave none)"),
        "age": _arr("number", "s since measured (-1: the wire gave none)"),
        "cov": _arr("number", "only when a covariance is not the model's function of x, y, z, "
                    "n, age (emulator.uvdar_cov): all of them, 9 per detection (row-major "
                    "3x3, m^2)")}), "uvdar",
        "detections as arrays `ids`, `x`, `y`, `z`, `n`, `age` (`cov` recomputed, or kept "
        "when it is not the model's)")
    types["uvdar"].schema["required"].remove("cov")
    types["netem_set"] = RecordType("netem_set", _schema("netem_set", "a runtime netem change", {
        "v": _V, "text": {"type": "string", "description": "the JSON text as published"}}),
        "netem_set", "the JSON text as published")
    types["fault_request"] = RecordType("fault_request", _schema(
        "fault_request", "a live fault request (`swarmemu fault`), as published", {
            "v": _V, "text": {"type": "string", "description": "the JSON text as published"}}),
        "fault_request", "the JSON text as published")
    types["invalid"] = RecordType("invalid", _schema("invalid", "a payload that failed validation", {
        "key": {"type": "string", "description": "key it was published on"},
        "error": {"type": "string", "description": "why it was not valid"},
        "payload_b64": {"type": "string", "contentEncoding": "base64",
                        "description": "the payload's bytes"},
        "within": {"type": "object", "description": "only for a payload inside a valid message: "
                   "{k, id, index} of the ref/rx that carried it"}}), None,
        "raw bytes of what did not validate; `within` marks a payload inside a valid ref/rx")
    types["invalid"].schema["required"] = ["key", "error", "payload_b64"]


    types["batch"] = RecordType("batch", _schema(
        "batch", "one frame's records of one per-agent type, every agent's, as columns", {
            "v": _V, "of": {"type": "string", "enum": list(BATCHED),
                            "description": "the record type of the rows"},
            "rows": _int("records in the batch (each on its agent's key "
                         "swarm/<run>/agent/<id>/<of>)"),
            "mm": _arr("string", "columns of arrays written in whole millimetres (integers; "
                       "the record's value is the integer / 1000)"),
            "neg0": {"type": "object", "description": "only when some are: per millimetre "
                     "column, the flat indices (row by row) of its values that are -0.0"},
            "cols": {"type": "object", "description": "per field of the rows (in their "
                     "order), its value in each row"}}), None,
        "one frame of a per-agent type: `of`, `rows`, `cols` (field -> per-row values)")
    types["batch"].schema["required"].remove("neg0")
    return types


class LogClock:
    """A log's sim time, in ns: the one rule of the recorder's ``log_time`` and of the
    replay's clock. The world's truth and clock messages move it (never back, never past
    the run's end by more than a frame: a lie cannot push it out of the run); an event
    is placed at its own ``t`` within the frame after it (the world announces a frame's
    faults just before that frame's truth), never before the clock."""

    def __init__(self, frame_s: float, end_s: float) -> None:
        self.ns = 0
        self._frame_ns = int(round(frame_s * 1e9))
        self._max_t = end_s + frame_s

    def moved(self, t: Any) -> int | None:
        """The clock a truth or clock message stamped ``t`` would set, when it moves it
        (None: it does not); the caller sets ``ns`` (the recorder writes the frame's
        batches first, at the frame's time)."""
        if not _finite_number(t) or not 0.0 <= t <= self._max_t:
            return None
        new = max(self.ns, int(round(t * 1e9)))
        return new if new != self.ns else None

    def event_ns(self, t: Any) -> int:
        """Where an event stamped ``t`` is placed."""
        if not _finite_number(t):
            return self.ns
        return min(max(self.ns, int(round(t * 1e9))), self.ns + self._frame_ns)


def _finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def batch_schema(of: str) -> dict[str, Any]:
    """The ``batch`` schema of a channel of ``of`` records: ``cols`` typed field by field
    (each an array of the field's values, one per row), so a reader such as Foxglove
    knows every column's type (a review: ``cols`` was an untyped object)."""
    import copy

    schema = copy.deepcopy(RECORD_TYPES["batch"].schema)
    props = RECORD_TYPES[of].schema["properties"]
    schema["properties"]["of"] = {**schema["properties"]["of"], "const": of}
    schema["properties"]["cols"] = {
        "type": "object", "description": f"per field of the {of} records (in their order), "
        "its value in each row; a column listed in `mm` holds whole millimetres",
        "properties": {name: {"type": "array", "description": p.get("description", ""),
                              "items": {k: v for k, v in p.items() if k != "description"}}
                       for name, p in props.items()}}
    return schema


#: per-agent record types written a frame at a time as ``batch`` records
BATCHED = ("odom", "uvdar", "ref", "rx")
#: columns whose values are arrays on the 1 mm grid (the world rounds detections to it)
_MM_COLUMNS = {"uvdar": ("x", "y", "z")}
RECORD_TYPES: dict[str, RecordType] = _record_types()


@dataclass(frozen=True)
class Record:
    topic: str
    type_name: str
    obj: dict[str, Any]

    @property
    def held(self) -> bool:
        """It stands for an rx bundle held back (:meth:`LogTransform.release` gives it)."""
        return self.obj is _HELD


_HELD: dict[str, Any] = {}


def _invalid(key: str, error: str, payload: bytes, within: dict[str, int] | None = None) -> Record:
    obj: dict[str, Any] = {"key": key, "error": error,
                           "payload_b64": base64.b64encode(payload).decode()}
    if within is not None:
        obj["within"] = within
    return Record(INVALID_TOPIC, "invalid", obj)


#: per message type, the fields its record holds as they are (json.dumps writes a tuple
#: as an array); bytes and detection maps need the special forms below
_FIELDS = {name: tuple(f.name for f in dataclasses.fields(cls)  # type: ignore[arg-type]
                       if f.metadata["kind"] not in ("blobs", "detections"))
           for name, cls in MESSAGE_TYPES.items()}
_REF_FIELDS = _FIELDS["ref"]
_POSE_FIELDS = _FIELDS["pose"]  # "v" is the ref's


def _plain(msg: Any, names: tuple[str, ...]) -> dict[str, Any]:
    """``msg.to_json()`` restricted to ``names``, without its per-call introspection
    (the recorder's hot path: one call per message)."""
    obj: dict[str, Any] = {"v": PROTOCOL_VERSION}
    for name in names:
        obj[name] = getattr(msg, name)
    return obj


class LogTransform:
    """Wire message -> log records. Remembers the transmissions of the last
    :data:`TX_MEMORY_S` sim seconds by their bytes, so a delivery is matched with one
    dict lookup (no decoding)."""

    def __init__(self, run_id: str, uvdar: UvdarConfig | None = None) -> None:
        self.keys = Keys(run_id)
        #: recomputes a detection's covariance, so the log need not keep it (docs/logs.md)
        self.cov_model = CovModel.from_config(uvdar) if uvdar is not None else None
        self._tx: dict[bytes, tuple[int, int, float]] = {}  # payload -> (src, seq, t)
        self.invalid = 0  # payloads of a key that failed validation (not those inside one)
        self.corrupt_deliveries = 0
        #: rx bundles waiting for their transmissions, each with its deliveries that are
        #: valid poses (decoded once, when it was held: release only looks them up)
        self._held: list[tuple[str, Rx, tuple[bytes, ...]]] = []
        self._changes = 0  # transmissions remembered and bundles held so far (for release)
        self._released_at: tuple[int, float | None] = (-1, None)
        self.last: Any = None  # the message of the last sample given to records()
        #: uvdar records keep ``cov`` until :func:`settle_uvdar_cov` decides, for many at
        #: once (the recorder: a frame's records together), whether the model gives it
        self.defer_uvdar_cov = False

    def records(self, key: str, payload: bytes, signed: bool = True,
                msg: Any = None) -> list[Record]:
        """The records of one sample; the first stands for the sample itself (``invalid``
        when it did not validate). ``signed``: it carries this run's signature. ``msg``:
        the payload already decoded (and validated) as its key's type, if at hand; the
        decoded message is left in :attr:`last` either way (None when invalid)."""
        type_name = self.keys.message_type(key)
        self.last = None
        try:
            if type_name is None:
                raise ProtocolError(f"no message type is carried on {key}")
            if not signed:
                raise ProtocolError(f"{type_name} on {key} is not signed by this run")
            if type_name in ("netem_set", "fault_request"):  # operator text (never signed)
                return [Record(key, type_name, {"v": PROTOCOL_VERSION,
                                                "text": payload.decode("utf-8")})]
            if msg is None or type(msg) is not MESSAGE_TYPES[type_name]:
                msg = MESSAGE_TYPES[type_name].decode(payload)
            why = Keys.foreign(key, msg)
            if why is not None:  # valid, but not where it stands (a review: logged as valid)
                raise ProtocolError(why)
            self.last = msg
        except (ProtocolError, UnicodeDecodeError, ValueError, OverflowError) as e:
            self.invalid += 1
            return [_invalid(key, str(e), payload)]
        if isinstance(msg, Ref):
            return self._ref(key, msg)
        if isinstance(msg, Rx):
            poses = self._waiting_poses(msg)
            if poses is not None:
                self._held.append((key, msg, poses))
                self._changes += 1
                return [Record(key, "rx", _HELD)]
            return self._rx(key, msg)
        if isinstance(msg, Uvdar):
            return [Record(key, "uvdar", uvdar_record(msg, self.cov_model,
                                                      defer=self.defer_uvdar_cov))]
        return [Record(key, type_name, _plain(msg, _FIELDS[type_name]))]

    def _ref(self, key: str, ref: Ref) -> list[Record]:
        obj = _plain(ref, _REF_FIELDS)
        tx: list[dict[str, Any]] = []
        obj["tx"] = tx
        out = [Record(key, "ref", obj)]
        for i, payload in enumerate(ref.payloads):
            try:
                pose = Pose.decode(payload)
            except ProtocolError as e:
                out.append(_invalid(key, str(e), payload, {"k": ref.k, "id": ref.id, "index": i}))
                continue
            self._remember(payload, pose)
            tx.append({name: getattr(pose, name) for name in _POSE_FIELDS})
        return out

    def _remember(self, payload: bytes, pose: Pose) -> None:
        self._tx[payload] = (pose.src, pose.seq, pose.t)
        self._changes += 1
        cutoff = pose.t - TX_MEMORY_S
        while self._tx:  # oldest first (insertion order); transmissions come in time order
            first = next(iter(self._tx))
            if self._tx[first][2] >= cutoff:
                break
            del self._tx[first]

    def _waiting_poses(self, rx: Rx) -> tuple[bytes, ...] | None:
        """None when no delivery is a valid pose of no transmission logged yet; else every
        delivery that is a valid pose (those remembered are: only poses are), which
        :meth:`release` looks up in the remembered ones instead of decoding them again.
        The bundle waits while one of them is not remembered: the same test as decoding
        each delivery not remembered, since what a pose's bytes decode to never changes."""
        poses: list[bytes] = []
        waits = False
        for payload in rx.payloads:
            if payload not in self._tx:
                try:
                    Pose.decode(payload)
                except ProtocolError:
                    continue
                waits = True
            poses.append(payload)
        return tuple(poses) if waits else None

    @property
    def held(self) -> int:
        return len(self._held)

    def release(self, now_t: float | None) -> list[Record]:
        """The records of held rx bundles whose transmissions are now logged, or that
        waited :data:`HOLD_S` of sim time (``now_t``; None: all, at the end of the log):
        those keep their unmatched deliveries (fate 2, raw on ``_invalid``)."""
        if now_t is not None and self._released_at == (self._changes, now_t):
            return []  # nothing remembered or held, and no time passed, since the last look
        self._released_at = (self._changes, now_t)
        out: list[Record] = []
        keep: list[tuple[str, Rx, tuple[bytes, ...]]] = []
        tx = self._tx
        for held in self._held:
            key, rx, poses = held
            if now_t is None or rx.t <= now_t - HOLD_S or all(p in tx for p in poses):
                out += self._rx(key, rx)
            else:
                keep.append(held)
        self._held = keep
        return out

    def _rx(self, key: str, rx: Rx) -> list[Record]:
        src: list[int] = []
        seq: list[int] = []
        fate: list[int] = []
        raw: list[Record] = []
        for i, payload in enumerate(rx.payloads):
            known = self._tx.get(payload)
            if known is not None:
                src.append(known[0])
                seq.append(known[1])
                fate.append(FATE_OK)
                continue
            try:
                pose = Pose.decode(payload)
                s, q, f, err = pose.src, pose.seq, FATE_UNMATCHED, "no logged transmission has these bytes"
            except ProtocolError as e:
                s, q, f, err = -1, -1, FATE_CORRUPT, str(e)
            self.corrupt_deliveries += 1
            src.append(s)
            seq.append(q)
            fate.append(f)
            raw.append(_invalid(key, err, payload, {"k": rx.k, "id": rx.id, "index": i}))
        obj = _plain(rx, _FIELDS["rx"])  # k, t, id and the bundle's other fields (tx_s)
        obj["src"], obj["seq"], obj["fate"] = src, seq, fate
        return [Record(key, "rx", obj), *raw]


def message_from_record(type_name: str, obj: dict[str, Any],
                        uvdar: UvdarConfig | CovModel | None = None) -> Any:
    """The wire message a record of a type the report reads stands for (validated):
    ``ref`` without its ``tx`` (their bytes are not kept), ``uvdar`` from its arrays (its
    covariances recomputed with ``uvdar``, the run's ``[uvdar]`` table), others as they
    are. ``rx`` records have no such form (their payloads are not kept)."""
    if type_name == "uvdar":
        return uvdar_from_record(obj, uvdar)
    if type_name == "ref":
        if not isinstance(obj, dict):
            raise ProtocolError(f"ref record: expected a JSON object, got {type(obj).__name__}")
        return Ref.from_json({k: v for k, v in obj.items() if k != "tx"})
    if type_name == "rx":
        raise ProtocolError("rx records hold deliveries, not payloads: read them with deliveries()")
    return MESSAGE_TYPES[type_name].from_json(obj)


def uvdar_record(msg: Uvdar, model: CovModel | None = None, defer: bool = False
                 ) -> dict[str, Any]:
    """The log record of a ``uvdar`` message: arrays, and ``cov`` only when some detection's
    covariance is not ``model``'s function of its other fields (or there is no model).
    ``defer``: keep ``cov`` for :func:`settle_uvdar_cov` to decide later (with others)."""
    dets = msg.detections
    obj = {"v": PROTOCOL_VERSION, "k": msg.k, "t": msg.t, "id": msg.id,
           "ids": [d["id"] for d in dets], "x": [d["x"] for d in dets],
           "y": [d["y"] for d in dets], "z": [d["z"] for d in dets],
           "n": [d.get("n", -1) for d in dets], "age": [d.get("age", -1.0) for d in dets]}
    cov: list[float] = []
    for d in dets:
        cov.extend(d["cov"])
    obj["cov"] = cov
    if model is not None and not dets:
        del obj["cov"]  # nothing to keep
    elif not defer:
        settle_uvdar_cov([obj], model)
    return obj


def settle_uvdar_cov(objs: Sequence[dict[str, Any]], model: CovModel | None) -> None:
    """Drop ``cov`` from each uvdar record of ``objs`` whose covariances are ``model``'s
    function of its other fields: what :func:`uvdar_record` with the model gives, decided
    for all of them in one computation. The same bits as record by record: the model is
    elementwise IEEE arithmetic (+, -, *, /, sqrt), which gives each row the same result
    in an array of any length."""
    if model is None:
        return
    todo = [o for o in objs if "cov" in o and o["ids"] and min(o["n"]) >= 1
            and min(o["age"]) >= 0]
    if not todo:
        return
    try:
        xyz = np.column_stack([np.fromiter(itertools.chain.from_iterable(o[c] for o in todo),
                                           dtype=np.float64) for c in ("x", "y", "z")])
        n = np.fromiter(itertools.chain.from_iterable(o["n"] for o in todo), dtype=np.int64)
        age = np.fromiter(itertools.chain.from_iterable(o["age"] for o in todo),
                          dtype=np.float64)
        cov = model.covariance(xyz, n, age).reshape(-1).tolist()
    except (OverflowError, ValueError):  # e.g. an n past int64: one by one, and those keep cov
        if len(todo) > 1:
            for o in todo:
                settle_uvdar_cov([o], model)
        return
    at = 0
    for o in todo:
        end = at + 9 * len(o["ids"])
        if cov[at:end] == o["cov"]:
            del o["cov"]
        at = end


def _model_cov(model: CovModel, obj: dict[str, Any]) -> list[float]:
    xyz = np.column_stack([np.asarray(obj["x"], dtype=np.float64),
                           np.asarray(obj["y"], dtype=np.float64),
                           np.asarray(obj["z"], dtype=np.float64)])
    cov: list[float] = model.covariance(xyz, np.asarray(obj["n"], dtype=np.int64),
                                        np.asarray(obj["age"], dtype=np.float64)
                                        ).reshape(-1).tolist()
    return cov


def uvdar_from_record(obj: dict[str, Any], uvdar: UvdarConfig | CovModel | None = None
                      ) -> Uvdar:
    """The ``uvdar`` message a record stands for (validated), exactly: a record without
    ``cov`` needs the run's ``[uvdar]`` table (the scenario in the log's metadata) to
    recompute it."""
    model = CovModel.from_config(uvdar) if isinstance(uvdar, UvdarConfig) else uvdar
    try:
        ids, xs, ys, zs = obj["ids"], obj["x"], obj["y"], obj["z"]
        k = len(ids)
        ns, ages = obj.get("n", [-1] * k), obj.get("age", [-1.0] * k)
        if not (k == len(xs) == len(ys) == len(zs) == len(ns) == len(ages)):
            raise ProtocolError("uvdar record: arrays of different lengths")
        if "cov" in obj:
            cov = obj["cov"]
        elif model is None:
            raise ProtocolError("uvdar record without cov: its covariances are recomputed "
                                "from the scenario's [uvdar] table, and none was given")
        elif k and (min(ns) < 1 or min(ages) < 0):
            raise ProtocolError("uvdar record without cov has detections without n or age")
        else:
            cov = _model_cov(model, obj) if k else []
        if len(cov) != 9 * k:
            raise ProtocolError("uvdar record: arrays of different lengths")
        dets = []
        for j, (i, x, y, z, n, a) in enumerate(zip(ids, xs, ys, zs, ns, ages, strict=True)):
            d = {"id": i, "x": x, "y": y, "z": z, "cov": cov[9 * j:9 * j + 9]}
            if n != -1:
                d["n"] = n
            if a != -1:
                d["age"] = a
            dets.append(d)
        return Uvdar.from_json({"v": obj["v"], "k": obj["k"], "t": obj["t"], "id": obj["id"],
                                "detections": dets})
    except (KeyError, TypeError, ValueError) as e:
        raise ProtocolError(f"uvdar record: {e}") from e


def batch_topic(keys: Keys, type_name: str) -> str:
    return f"{keys.prefix}/batch/{type_name}"


def batchable(rec: Record, keys: Keys) -> bool:
    """``rec`` can go into a batch: a per-agent type on its agent's own key (a record on
    another key is written alone, so the log keeps where it came from)."""
    if rec.type_name not in BATCHED or rec.held:
        return False
    ident = rec.obj.get("id")
    return type(ident) is int and rec.topic == keys.agent(ident, rec.type_name)


def _on_mm_grid(rows: list[list[Any]]) -> tuple[list[list[int]], list[int]] | None:
    """``rows`` in whole millimetres, and the flat indices of its -0.0s (0 here), when
    every value is a float that is exactly one (the nearest double to a multiple of
    0.001); else None."""
    out = []
    negative_zeros = []
    flat = 0
    for vals in rows:
        if type(vals) is not list:
            return None
        ints = []
        for v in vals:
            if type(v) is not float or abs(v) > 1e12:
                return None
            m = round(v * 1000)
            if m / 1000 != v:
                return None
            if m == 0 and math.copysign(1.0, v) < 0:
                negative_zeros.append(flat)
            ints.append(m)
            flat += 1
        out.append(ints)
    return out, negative_zeros


def batch_record(type_name: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The ``batch`` record of ``rows`` (records of ``type_name`` with the same fields in
    the same order)."""
    names = list(rows[0])
    cols: dict[str, list[Any]] = {name: [r[name] for r in rows] for name in names}
    mm = []
    neg0: dict[str, list[int]] = {}
    for name in _MM_COLUMNS.get(type_name, ()):
        if name in cols:
            grid = _on_mm_grid(cols[name])
            if grid is not None:
                cols[name] = grid[0]
                mm.append(name)
                if grid[1]:
                    neg0[name] = grid[1]
    out = {"v": PROTOCOL_VERSION, "of": type_name, "rows": len(rows), "mm": mm, "cols": cols}
    if neg0:
        out["neg0"] = neg0
    return out


def unbatch(obj: Any) -> tuple[str, list[dict[str, Any]]]:
    """(record type, its records) of a ``batch`` record, exactly as they were batched."""
    if not isinstance(obj, dict):
        raise ProtocolError(f"batch record: expected a JSON object, got {type(obj).__name__}")
    of, n, mm, cols = obj.get("of"), obj.get("rows"), obj.get("mm", []), obj.get("cols")
    if of not in BATCHED:
        raise ProtocolError(f"batch record: 'of' must be one of {', '.join(BATCHED)}, got {of!r}")
    if type(n) is not int or n < 1:
        raise ProtocolError(f"batch record: 'rows' must be a positive integer, got {n!r}")
    if not isinstance(cols, dict) or "id" not in cols or not all(
            isinstance(c, list) and len(c) == n for c in cols.values()):
        raise ProtocolError(f"batch record: 'cols' must map each field (id among them) to "
                            f"{n} values")
    if not isinstance(mm, list) or not all(isinstance(c, str) and c in cols for c in mm):
        raise ProtocolError("batch record: 'mm' must name columns of the batch")
    neg0 = obj.get("neg0", {})
    if not isinstance(neg0, dict) or not set(neg0) <= set(mm):
        raise ProtocolError("batch record: 'neg0' must name millimetre columns")
    cols = dict(cols)
    try:
        for name in mm:
            cols[name] = [[m / 1000 for m in vals] for vals in cols[name]]
            zeros = set(neg0.get(name, ()))
            if zeros:
                flat = 0
                for vals in cols[name]:
                    for j in range(len(vals)):
                        if flat in zeros:
                            vals[j] = -0.0
                        flat += 1
    except TypeError as e:
        raise ProtocolError(f"batch record: millimetre column: {e}") from e
    names = list(cols)
    columns = [cols[name] for name in names]
    return of, [dict(zip(names, vals, strict=True)) for vals in zip(*columns, strict=True)]


@dataclass(frozen=True)
class Delivery:
    """One payload handed to a receiver: what the ``rx`` records hold, one per row."""

    src: int
    seq: int
    receiver: int
    k: int
    t: float
    fate: str


def deliveries(records: Iterable[tuple[str, str, dict[str, Any]]]) -> Iterator[Delivery]:
    """Every delivery in the log's ``rx`` records, in log order (a repeated
    ``(src, seq, receiver)`` with the same on-air time ``tx_s`` is a duplicate netem
    made; after a ``restart`` fault a sender's seqs start again at 0)."""
    for _topic, type_name, obj in records:
        if type_name != "rx":
            continue
        for s, q, f in zip(obj["src"], obj["seq"], obj["fate"], strict=True):
            yield Delivery(s, q, obj["id"], obj["k"], obj["t"], FATES.get(f, str(f)))


#: the key of the ``swarmemu`` metadata record's own digest: an MCAP metadata record has no
#: CRC (chunks do), so a flipped bit in the scenario it carries went unseen (a review: a
#: rate_hz read 3.0 for 2.0, and a clean run was judged against it) -- docs/logs.md
META_DIGEST = "meta_digest"


def meta_digest(meta: dict[str, str]) -> str:
    """BLAKE2b-128 (hex) of the metadata's other entries, in key order."""
    body = json.dumps({k: v for k, v in sorted(meta.items()) if k != META_DIGEST},
                      separators=(",", ":"), ensure_ascii=False)
    return hashlib.blake2b(body.encode(), digest_size=16).hexdigest()
