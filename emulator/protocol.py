"""Wire protocol: one frozen dataclass per message type, MessagePack on the wire.

Every message is a msgpack *map* whose keys are the dataclass field names, with
``v`` (protocol version) first. ``decode()`` never trusts the wire: bytes that do
not unpack, a missing/extra field, a wrong type, NaN/inf, an out-of-range value
or a wrong version raise :class:`ProtocolError`. Receivers catch it, count the
drop in a :class:`DropCounter` and go on. ``docs/protocol.md`` documents this.

Units: metres, seconds, radians; world frame ENU (x east, y north, z up), headings
counter-clockwise from +x; body frame x forward, y left, z up.
"""

from __future__ import annotations

import base64
import dataclasses
import logging
import math
import operator
import time
import types
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack

from emulator.errors import ProtocolError

PROTOCOL_VERSION = 1
_LOG = logging.getLogger("swarmemu.protocol")

# Field kinds: how a field is validated, and its JSON Schema.
_JSON_SCHEMA = {
    "int": {"type": "integer"},
    "float": {"type": "number"},
    "str": {"type": "string"},
    "bool": {"type": "boolean"},
    "floats": {"type": "array", "items": {"type": "number"}},
    "ints": {"type": "array", "items": {"type": "integer"}},
    "strs": {"type": "array", "items": {"type": "string"}},
    "blobs": {"type": "array", "items": {"type": "string", "contentEncoding": "base64"}},
    "detections": {"type": "array", "items": {
        "type": "object", "required": ["id", "x", "y", "z", "cov"],
        "properties": {"id": {"type": "integer"}, "x": {"type": "number"},
                       "y": {"type": "number"}, "z": {"type": "number"},
                       "cov": {"type": "array", "items": {"type": "number"},
                               "minItems": 9, "maxItems": 9},
                       "n": {"type": "integer", "minimum": 1},
                       "age": {"type": "number", "minimum": 0}}}},
    "json": {"type": "object"},
}

_MAX_LIST = 100_000
_MAX_DEPTH = 32  # nesting of "json" fields; deeper input would hit RecursionError


def _f(kind: str, doc: str, *, lo: float | None = None, hi: float | None = None,
       default: Any = dataclasses.MISSING) -> Any:
    meta = {"kind": kind, "doc": doc, "lo": lo, "hi": hi}
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def _finite(x: Any, path: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ProtocolError(f"{path}: expected a number, got {type(x).__name__}")
    try:
        v = float(x)
    except OverflowError as e:  # a Python int beyond float range (from_json input)
        raise ProtocolError(f"{path}: not finite ({x})") from e
    if not math.isfinite(v):
        raise ProtocolError(f"{path}: not finite ({v})")
    return v


_isfinite = math.isfinite


def _check(kind: str, value: Any, path: str, lo: float | None, hi: float | None) -> Any:
    # fast paths for what valid messages hold (exact types, finite, in range); anything
    # else takes the full checks below, which say what is wrong
    vt = type(value)
    if kind == "float" or kind == "int":
        if ((vt is float and kind == "float" and _isfinite(value)) or (vt is int and kind == "int")
                ) and (lo is None or value >= lo) and (hi is None or value <= hi):
            return value
    if kind == "floats" and (vt is list or vt is tuple) and len(value) <= _MAX_LIST:
        if (all(type(x) is float for x in value) and all(map(_isfinite, value))
                and (not value or ((lo is None or min(value) >= lo)
                                   and (hi is None or max(value) <= hi)))):
            return tuple(value)
    elif kind == "ints" and (vt is list or vt is tuple) and len(value) <= _MAX_LIST:
        if all(type(x) is int for x in value) and (
                not value or ((lo is None or min(value) >= lo) and (hi is None or max(value) <= hi))):
            return tuple(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProtocolError(f"{path}: expected an integer, got {type(value).__name__}")
        out: Any = value
    elif kind == "float":
        out = _finite(value, path)
    elif kind == "str":
        if not isinstance(value, str):
            raise ProtocolError(f"{path}: expected a string, got {type(value).__name__}")
        return value
    elif kind == "bool":
        if not isinstance(value, bool):
            raise ProtocolError(f"{path}: expected a boolean, got {type(value).__name__}")
        return value
    elif kind in ("floats", "ints", "strs", "blobs", "detections"):
        if not isinstance(value, (list, tuple)) or len(value) > _MAX_LIST:
            raise ProtocolError(f"{path}: expected a list")
        if kind == "floats":
            out = tuple(_finite(x, f"{path}[{i}]") for i, x in enumerate(value))
            for i, x in enumerate(out):
                _range(x, f"{path}[{i}]", lo, hi)
            return out
        if kind == "ints":
            return tuple(_check("int", x, f"{path}[{i}]", lo, hi) for i, x in enumerate(value))
        if kind == "strs":
            return tuple(_check("str", x, f"{path}[{i}]", None, None) for i, x in enumerate(value))
        if kind == "blobs":
            for i, x in enumerate(value):
                if not isinstance(x, bytes):
                    raise ProtocolError(f"{path}[{i}]: expected bytes")
            return tuple(value)
        out = []
        for i, d in enumerate(value):
            checked = _detection_fast(d)
            out.append(checked if checked is not None else _detection(d, f"{path}[{i}]"))
        return tuple(out)
    elif kind == "json":
        if not isinstance(value, dict):
            raise ProtocolError(f"{path}: expected a map")
        _json_finite(value, path)
        return value
    else:  # pragma: no cover - programming error
        raise ProtocolError(f"{path}: unknown kind {kind}")
    _range(out, path, lo, hi)
    return out


def _range(v: float, path: str, lo: float | None, hi: float | None) -> None:
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ProtocolError(f"{path}: {v} out of range [{lo}, {hi}]")


_JSON_LEAVES = (str, int, bool, type(None))
_JSON_NUMBERS = frozenset({int, float, bool})


def _json_ok(value: Any) -> bool:
    """True when ``value`` is what :func:`_json_finite` accepts, checked without building
    a path per element (a netem_stats of 100 UAVs holds ~100 000 values); False sends the
    caller to :func:`_json_finite`, which names what is wrong."""
    isfinite = math.isfinite
    if type(value) not in (dict, list, tuple):
        return False
    stack = [(value, 0)]
    while stack:
        v, depth = stack.pop()
        if type(v) is dict:
            if not all(type(k) is str for k in v):
                return False
            items = v.values()
        elif type(v) is list or type(v) is tuple:
            items = v
        else:
            return False
        if depth >= _MAX_DEPTH and len(v):  # its elements would be nested too deep
            return False
        kinds = set(map(type, items))
        if kinds <= _JSON_NUMBERS:  # the usual case: a map or list of numbers, one C loop
            try:
                if not all(map(isfinite, items)):
                    return False
            except OverflowError:  # an int beyond float range: the full walk decides
                return False
            continue
        for x in items:
            tx = type(x)
            if tx is float:
                if not isfinite(x):
                    return False
            elif tx in _JSON_LEAVES:
                continue
            else:
                stack.append((x, depth + 1))
    return True


def _json_finite(value: Any, path: str, depth: int = 0) -> None:
    if depth == 0 and _json_ok(value):
        return
    if depth > _MAX_DEPTH:
        raise ProtocolError(f"{path}: nested deeper than {_MAX_DEPTH}")
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ProtocolError(f"{path}: map keys must be strings")
            _json_finite(v, f"{path}.{k}", depth + 1)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _json_finite(v, f"{path}[{i}]", depth + 1)
    elif isinstance(value, float) and not math.isfinite(value):
        raise ProtocolError(f"{path}: not finite")
    elif not isinstance(value, (str, int, float, bool)) and value is not None:
        raise ProtocolError(f"{path}: unsupported type {type(value).__name__}")


_DETECTION_KEYS = {"id", "x", "y", "z", "cov"}
_DETECTION_OPTIONAL = {"n", "age"}
_DETECTION_FULL = _DETECTION_KEYS | _DETECTION_OPTIONAL


def _detection_fast(d: Any) -> dict[str, Any] | None:
    """:func:`_detection` of a detection holding exactly what a valid one holds (a map of
    id, x, y, z, cov and both or neither of n, age; exact types, finite, in range), or None
    for anything else, which then takes :func:`_detection`'s checks (so results and
    errors are the same either way). Finiteness of several floats is one check of their
    sum: finite only when each is (a sum too large for a float falls back)."""
    if type(d) is not dict:
        return None
    full = len(d) == 7
    if not (d.keys() == _DETECTION_FULL if full else d.keys() == _DETECTION_KEYS):
        return None
    i, x, y, z, cov = d["id"], d["x"], d["y"], d["z"], d["cov"]
    if not (type(i) is int and i >= 0 and type(x) is float and type(y) is float
            and type(z) is float and _isfinite(x + y + z)
            and (type(cov) is list or type(cov) is tuple) and len(cov) == 9):
        return None
    for c in cov:
        if type(c) is not float:
            return None
    if not _isfinite(sum(cov)):
        return None
    if not full:
        return {"id": i, "x": x, "y": y, "z": z, "cov": tuple(cov)}
    n, age = d["n"], d["age"]
    if not (type(n) is int and n >= 1 and type(age) is float and _isfinite(age)
            and age >= 0):
        return None
    return {"id": i, "x": x, "y": y, "z": z, "cov": tuple(cov), "n": n, "age": age}


def _detection(d: Any, path: str) -> dict[str, Any]:
    if (not isinstance(d, dict) or not _DETECTION_KEYS <= set(d)
            or not set(d) <= _DETECTION_FULL):
        raise ProtocolError(f"{path}: expected a map with id, x, y, z, cov (and optionally "
                            f"n, age)")
    cov = d["cov"]
    if not isinstance(cov, (list, tuple)) or len(cov) != 9:
        raise ProtocolError(f"{path}.cov: expected 9 numbers (row-major 3x3)")
    out = {"id": _check("int", d["id"], f"{path}.id", 0, None),
           "x": _finite(d["x"], f"{path}.x"), "y": _finite(d["y"], f"{path}.y"),
           "z": _finite(d["z"], f"{path}.z"),
           "cov": tuple(_finite(c, f"{path}.cov[{i}]") for i, c in enumerate(cov))}
    if "n" in d:
        out["n"] = _check("int", d["n"], f"{path}.n", 1, None)
    if "age" in d:
        out["age"] = _finite(d["age"], f"{path}.age")
        _range(out["age"], f"{path}.age", 0, None)
    return out


_MISSING = object()
_TYPE_SETS = {"floats": frozenset({float}), "ints": frozenset({int}),
              "strs": frozenset({str}), "blobs": frozenset({bytes})}


def _compile_fast(cls: type, spec: tuple) -> tuple[Any, Any]:
    """Two decoders of ``cls``, written once per class as straight-line code: ``fast(body)``
    for bodies that hold exactly what a valid message holds (exact types, finite, in
    range), and ``fast_raw(data)``, the same from the bytes (MessagePack, the protocol
    version checked first, as :meth:`Message.decode` and :meth:`Message.from_body` do).
    Each returns the message, or None for anything else, which then takes
    :meth:`Message.from_body`'s checks that name what is wrong (so results and errors are
    the same either way). A field it cannot check cheaply ("detections", "json") goes
    through ``_check``, which raises the same error the slow path would, every earlier
    field having passed."""
    env: dict[str, Any] = {"cls": cls, "names": cls._names, "_M": _MISSING,  # type: ignore[attr-defined]
                           "isfinite": math.isfinite, "_check": _check, "MAXL": _MAX_LIST,
                           "unpackb": msgpack.unpackb, "VERSION": PROTOCOL_VERSION}
    lines = ["    if not names.issuperset(body):", "        return None"]
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for j, (name, kind, path, lo, hi, optional) in enumerate(spec):
        env[f"lo{j}"], env[f"hi{j}"], env[f"path{j}"] = lo, hi, path
        slot = cls.__dict__.get(name)  # the slot's own setter (frozen or not)
        env[f"set{j}"] = slot.__set__ if isinstance(slot, types.MemberDescriptorType) else None
        f = fields[name]
        if f.default is not dataclasses.MISSING:
            env[f"default{j}"], default = f.default, f"default{j}"
        elif f.default_factory is not dataclasses.MISSING:
            env[f"factory{j}"], default = f.default_factory, f"factory{j}()"
        else:
            default = "None"  # never used: a required field missing returns None
        x = f"x{j}"
        if kind in ("int", "float"):
            cond = f"type({x}) is {kind}" + (f" and isfinite({x})" if kind == "float" else "")
            cond += (f" and {x} >= lo{j}" if lo is not None else "")
            cond += (f" and {x} <= hi{j}" if hi is not None else "")
            conv = x
        elif kind in ("str", "bool"):
            cond, conv = f"type({x}) is {kind}", x
        elif kind in _TYPE_SETS:
            env[f"ts{j}"] = _TYPE_SETS[kind]
            cond = (f"(type({x}) is list or type({x}) is tuple) and len({x}) <= MAXL "
                    f"and ts{j}.issuperset(map(type, {x}))")
            if kind == "floats":  # a sum of finite floats is finite unless it overflows
                cond += f" and isfinite(sum({x}))"
            if kind in ("floats", "ints") and lo is not None:
                cond += f" and (not {x} or min({x}) >= lo{j})"
            if kind in ("floats", "ints") and hi is not None:
                cond += f" and (not {x} or max({x}) <= hi{j})"
            conv = f"tuple({x})"
        else:
            cond, conv = "True", f"_check({kind!r}, {x}, path{j}, lo{j}, hi{j})"
        lines += [f"    {x} = body.get({name!r}, _M)",
                  f"    if {x} is _M:",
                  f"        v{j} = {default}" if optional else "        return None",
                  f"    elif {cond}:",
                  f"        v{j} = {conv}",
                  "    else:",
                  "        return None"]
    # what the dataclass's __init__ does (each field set, then __post_init__), without its
    # keyword arguments and frozen __setattr__: the slots are set by their descriptors
    env["new"] = object.__new__
    if not all(isinstance(cls.__dict__.get(s[0]), types.MemberDescriptorType) for s in spec):
        kw = ", ".join(f"{s[0]}=v{j}" for j, s in enumerate(spec))  # no slots: its __init__
        lines += ["    try:", f"        return cls({kw})", "    except (TypeError, ValueError):",
                  "        return None"]
    else:
        lines += ["    msg = new(cls)"]
        lines += [f"    set{j}(msg, v{j})" for j in range(len(spec))]
        if hasattr(cls, "__post_init__"):
            lines += ["    try:", "        msg.__post_init__()",
                      "    except (TypeError, ValueError):", "        return None"]
        lines += ["    return msg"]
    # from the bytes: what Message.decode and from_body check before the fields (anything
    # msgpack refuses, a body that is not a map, another protocol version: None)
    raw = ["def fast_raw(data):", "    try:",
           "        body = unpackb(data, raw=False, strict_map_key=True)",
           "    except Exception:", "        return None",
           "    if type(body) is not dict:", "        return None",
           "    version = body.get('v')",
           "    if type(version) is not int or version != VERSION:", "        return None"]
    code = "\n".join(["def fast(body):", *lines, *raw, *lines])
    exec(code, env)  # noqa: S102 - code built above from the class's own spec
    return env["fast"], env["fast_raw"]


class Message:
    """Base of every wire message: ``encode()``, validating ``decode()``, JSON form."""

    TYPE: ClassVar[str] = ""

    def encode(self) -> bytes:
        cls = type(self)
        fields = cls.__dict__.get("_encode_fields")
        if fields is None:  # per class, once: the field names and one getter of them all
            names = tuple(f.name for f in dataclasses.fields(cls))  # type: ignore[arg-type]
            fields = (names, operator.attrgetter(*names) if len(names) > 1
                      else (lambda m: tuple(getattr(m, n) for n in names)))
            cls._encode_fields = fields  # type: ignore[attr-defined]
        body: dict[str, Any] = {"v": PROTOCOL_VERSION}
        for name, value in zip(fields[0], fields[1](self)):  # in field order, as the spec
            body[name] = list(value) if isinstance(value, tuple) else value
        return msgpack.packb(body, use_bin_type=True)

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Any:
        fast_raw = cls.__dict__.get("_fast_raw")
        if fast_raw is None:
            cls.prepare()
            fast_raw = cls._fast_raw  # type: ignore[attr-defined]
        msg = fast_raw(data)  # a valid message in one call; anything else is checked below
        if msg is not None:
            return msg
        try:
            body = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
        except Exception as e:  # msgpack raises several unrelated types on garbage
            raise ProtocolError(f"{cls.TYPE}: not MessagePack ({type(e).__name__})") from e
        return cls.from_body(body)

    @classmethod
    def prepare(cls) -> tuple[tuple, Any]:
        """Build this class's decoder now, not at the first decode (which does it once per
        class: ~1 ms of CPU). An agent prepares its inputs' classes before it joins, so
        the first frame does not find 60 agents compiling decoders at once."""
        spec = cls.__dict__.get("_spec")
        if spec is None:  # per class, once: (name, kind, path, lo, hi, optional)
            spec = tuple((f.name, f.metadata["kind"], f"{cls.TYPE}.{f.name}", f.metadata["lo"],
                          f.metadata["hi"], f.default is not dataclasses.MISSING
                          or f.default_factory is not dataclasses.MISSING)
                         for f in dataclasses.fields(cls))  # type: ignore[arg-type]
            # the names first: a thread that finds _spec set may read _names next
            cls._names = frozenset(s[0] for s in spec) | {"v"}  # type: ignore[attr-defined]
            cls._spec = spec  # type: ignore[attr-defined]
        fast = cls.__dict__.get("_fast")
        if fast is None or "_fast_raw" not in cls.__dict__:
            fast, fast_raw = _compile_fast(cls, spec)
            cls._fast_raw = fast_raw  # type: ignore[attr-defined]
            cls._fast = fast  # type: ignore[attr-defined]
        return spec, fast

    @classmethod
    def from_body(cls, body: Any) -> Any:
        if not isinstance(body, dict):
            raise ProtocolError(f"{cls.TYPE}: expected a map, got {type(body).__name__}")
        version = body.get("v")
        if type(version) is not int or version != PROTOCOL_VERSION:  # True == 1, 1.0 == 1
            raise ProtocolError(f"{cls.TYPE}: protocol version {version!r}, "
                                f"expected {PROTOCOL_VERSION}")
        spec, fast = cls.prepare()
        msg = fast(body)
        if msg is not None:
            return msg
        if not cls._names.issuperset(body):  # type: ignore[attr-defined]
            extra = set(body) - cls._names  # type: ignore[attr-defined]
            raise ProtocolError(f"{cls.TYPE}: unexpected fields {sorted(map(str, extra))}")
        kwargs = {}
        for name, kind, path, lo, hi, optional in spec:
            if name not in body:
                if optional:
                    continue
                raise ProtocolError(f"{cls.TYPE}: missing field {name!r}")
            kwargs[name] = _check(kind, body[name], path, lo, hi)
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as e:
            raise ProtocolError(f"{cls.TYPE}: {e}") from e

    def to_json(self) -> dict[str, Any]:
        """JSON-able dict (bytes as base64) -- the MCAP record form."""
        out: dict[str, Any] = {"v": PROTOCOL_VERSION}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if f.metadata["kind"] == "blobs":
                value = [base64.b64encode(b).decode("ascii") for b in value]
            elif f.metadata["kind"] == "detections":
                value = [dict(d, cov=list(d["cov"])) for d in value]
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> Any:
        if not isinstance(obj, dict):
            raise ProtocolError(f"{cls.TYPE}: expected a JSON object, got {type(obj).__name__}")
        body = dict(obj)
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            if f.metadata["kind"] == "blobs" and f.name in body:
                blobs = body[f.name]
                if not (isinstance(blobs, (list, tuple))
                        and all(isinstance(s, str) for s in blobs)):
                    raise ProtocolError(f"{cls.TYPE}.{f.name}: expected a list of base64 strings")
                try:
                    body[f.name] = [base64.b64decode(s, validate=True) for s in blobs]
                except ValueError as e:  # binascii.Error
                    raise ProtocolError(f"{cls.TYPE}.{f.name}: invalid base64 ({e})") from e
        return cls.from_body(body)

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        props: dict[str, Any] = {"v": {"type": "integer", "const": PROTOCOL_VERSION}}
        required = ["v"]
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            schema = dict(_JSON_SCHEMA[f.metadata["kind"]])
            schema["description"] = f.metadata["doc"]
            props[f.name] = schema
            required.append(f.name)
        return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": cls.TYPE,
                "type": "object", "properties": props, "required": required}


def _frozen(cls: type) -> type:
    return dataclass(frozen=True, slots=True)(cls)


@_frozen
class Odom(Message):
    """world -> agent, every frame: the agent's own state estimate (GNSS-noisy), world frame."""

    TYPE: ClassVar[str] = "odom"
    k: int = _f("int", "frame index", lo=0)
    t: float = _f("float", "sim time (s)", lo=0)
    id: int = _f("int", "agent id", lo=0)
    x: float = _f("float", "position x (m, world ENU)")
    y: float = _f("float", "position y (m)")
    z: float = _f("float", "position z (m)")
    yaw: float = _f("float", "heading eta, CCW from +x (rad)")
    vx: float = _f("float", "velocity x (m/s)")
    vy: float = _f("float", "velocity y (m/s)")
    mission: str = _f("str", "mission command in effect: none, takeoff, start, stop, land")
    rx: bool = _f("bool", "an rx bundle stamped k follows for this agent (pose exchange)")
    uvdar: bool = _f("bool", "an uvdar message stamped k follows for this agent")


@_frozen
class Uvdar(Message):
    """world -> agent: UVDAR detections of neighbours, observer body frame (x fwd, y left)."""

    TYPE: ClassVar[str] = "uvdar"
    k: int = _f("int", "frame index", lo=0)
    t: float = _f("float", "sim time (s)", lo=0)
    id: int = _f("int", "observer id", lo=0)
    detections: tuple = _f("detections", "list of {id, x, y, z (m, on a 1 mm grid), cov "
                           "(row-major 3x3, m^2), n (image points), age (s since measured)}; "
                           "cov is emulator.uvdar_cov's function of the others")


@_frozen
class Ref(Message):
    """agent -> world and netem, exactly once per frame: the position/heading reference
    (eq. 4.11) and the radio transmissions of that frame (one output message a frame:
    docs/architecture.md "Clocks")."""

    TYPE: ClassVar[str] = "ref"
    k: int = _f("int", "frame index this answers", lo=0)
    t: float = _f("float", "sim time (s)", lo=0)
    id: int = _f("int", "agent id", lo=0)
    x: float = _f("float", "reference x_d (m, world)")
    y: float = _f("float", "reference y_d (m)")
    z: float = _f("float", "reference z_d (m)")
    yaw: float = _f("float", "reference heading eta_d (rad)")
    state: str = _f("str", "mission state: idle, takeoff, hover, swarming, stopped, landing, landed")
    neighbours: int = _f("int", "neighbours perceived in the last control step", lo=0)
    input_age_s: float = _f("float", "age of the newest neighbour input (s); -1 = none",
                            lo=-1)
    invalid: int = _f("int", "invalid messages this agent dropped so far", lo=0)
    payloads: tuple = _f("blobs", "radio transmissions of this frame: encoded pose messages "
                         "(possibly none)", default=())
    used: tuple = _f("ints", "ids of the neighbours the last control step used (within "
                     "D_p; for UVDAR the ids the detections gave); empty when none or when "
                     "the sensing mode cannot tell", lo=-1, default=())
    rx_src: tuple = _f("ints", "poses this step received: sender of each", lo=0, default=())
    rx_seq: tuple = _f("ints", "... its sequence number", lo=0, default=())
    rx_tx_s: tuple = _f("floats", "... the sim time it was released to the links (rx tx_s; "
                        "the pose's own t when netem gave none)", default=())
    input_age_max_s: float = _f("float", "control step: age of the oldest input it used (s; "
                                "t - pose t, or t - detection time); -1 = no control step "
                                "or no input", lo=-1, default=-1.0)
    late_steps: int = _f("int", "frames this agent stepped so far without an input their "
                         "odometry announced (a newer frame had come)", lo=0, default=0)
    skipped_steps: int = _f("int", "control frames this agent never stepped so far (a newer "
                            "frame had come first)", lo=0, default=0)


@_frozen
class Pose(Message):
    """One pose broadcast (agent -> netem -> neighbours), carried as bytes in ref/rx."""

    TYPE: ClassVar[str] = "pose"
    src: int = _f("int", "sender id", lo=0)
    seq: int = _f("int", "sender sequence number", lo=0)
    t: float = _f("float", "sim time of the pose (s)", lo=0)
    x: float = _f("float", "position x (m, world)")
    y: float = _f("float", "position y (m)")
    z: float = _f("float", "position z (m)")
    yaw: float = _f("float", "heading (rad)")

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> Any:
        """:meth:`Message.decode`; once :func:`remember_poses` is on, remembered by value
        for the last few thousand poses: a broadcast reaches every neighbour, and where
        they share a process (``--engine inprocess``) each would validate the same bytes
        again. A pose is immutable, so the one decoded message stands for all; what fails
        is never remembered."""
        if not _POSE_MEMO_MAX:
            return Message.decode.__func__(cls, data)  # type: ignore[attr-defined]
        key = bytes(data)
        msg = _POSE_MEMO.get(key)
        if msg is None:
            msg = Message.decode.__func__(cls, key)  # type: ignore[attr-defined]
            if len(_POSE_MEMO) >= _POSE_MEMO_MAX:
                _POSE_MEMO.clear()
            _POSE_MEMO[key] = msg
        return msg


_POSE_MEMO: dict[bytes, Pose] = {}
_POSE_MEMO_MAX = 0  # off: an agent process sees each pose once (the memo would be ~1.5 MB)


def remember_poses(n: int = 4096) -> None:
    """Remember the last ``n`` decoded poses (0: none) in this process: for the in-process
    engine, whose agents all decode the same broadcasts (4 096: 20 exchanges of 200
    UAVs; cleared whole when full)."""
    global _POSE_MEMO_MAX
    _POSE_MEMO.clear()
    _POSE_MEMO_MAX = max(0, int(n))


@_frozen
class Rx(Message):
    """netem -> agent, once per frame: payloads delivered to this agent by frame k."""

    TYPE: ClassVar[str] = "rx"
    k: int = _f("int", "frame index", lo=0)
    t: float = _f("float", "sim time (s)", lo=0)
    id: int = _f("int", "receiver id", lo=0)
    payloads: tuple = _f("blobs", "delivered payloads, in delivery order (may be corrupted)")
    tx_s: tuple = _f("floats", "sim time each payload was released to the links (the "
                     "source's throttle tick)", lo=0, default=())


@_frozen
class Truth(Message):
    """world -> all, every frame: ground truth of every UAV (arrays indexed like ``ids``)."""

    TYPE: ClassVar[str] = "truth"
    k: int = _f("int", "frame index", lo=0)
    t: float = _f("float", "sim time (s)", lo=0)
    ids: tuple = _f("ints", "agent ids", lo=0)
    x: tuple = _f("floats", "x (m, world)")
    y: tuple = _f("floats", "y (m)")
    z: tuple = _f("floats", "z (m)")
    yaw: tuple = _f("floats", "heading (rad)")
    vx: tuple = _f("floats", "velocity x (m/s)")
    vy: tuple = _f("floats", "velocity y (m/s)")
    phase: str = _f("str", "mission phase: idle, takeoff, hover, swarming, stopped, landing")
    alive: tuple = _f("ints", "ids currently in the barrier / alive", lo=0, default=())
    blind_pairs: int = _f("int", "UVDAR: (observer, neighbour within D_p) pairs in no camera's "
                          "field of view (no live camera's, under a `uvdar` fault)", lo=0,
                          default=0)

    def __post_init__(self) -> None:
        n = len(self.ids)
        for name in ("x", "y", "z", "yaw", "vx", "vy"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} values for {n} ids")


@_frozen
class Clock(Message):
    """world -> all, every frame: time, pacing and liveness."""

    TYPE: ClassVar[str] = "clock"
    k: int = _f("int", "frame index", lo=0)
    t: float = _f("float", "sim time (s)", lo=0)
    mode: str = _f("str", "lockstep or realtime")
    frame_s: float = _f("float", "frame period (s)", lo=0)
    wall_s: float = _f("float", "wall seconds since the world started", lo=0)
    rtf: float = _f("float", "real-time factor so far (sim s per wall s)", lo=0)
    overruns: int = _f("int", "realtime: frames that missed their wall deadline", lo=0)
    expected: int = _f("int", "agents expected", lo=0)
    alive: int = _f("int", "agents alive", lo=0)
    duration_s: float = _f("float", "total sim time of the run (s)", lo=0)
    late_answers: int = _f("int", "realtime, so far: answers to a frame that the world did not "
                           "have when it began the next frame's physics (it held that agent's "
                           "previous reference a frame longer)", lo=0, default=0)
    answers_due: int = _f("int", "realtime, so far: answers the world needed when it began a "
                          "frame's physics, one per agent asked at the frame before and alive "
                          "still (late_answers counts the ones missing)", lo=0, default=0)


@_frozen
class Mission(Message):
    """world -> agents: a mission command effective at sim time ``at_s``.

    A run sends takeoff, start and stop; land is the agent stack's, for a mission that
    lands."""

    TYPE: ClassVar[str] = "mission"
    seq: int = _f("int", "command sequence number", lo=0)
    cmd: str = _f("str", "takeoff, start, stop or land")
    at_s: float = _f("float", "sim time at which it takes effect (s)", lo=0)


@_frozen
class Join(Message):
    """world -> agent (queryable reply): the id assigned to a joining agent."""

    TYPE: ClassVar[str] = "join"
    id: int = _f("int", "assigned agent id", lo=0)
    n: int = _f("int", "swarm size", lo=1)


@_frozen
class Hello(Message):
    """world or netem -> one agent, until that agent's token is up: "I reach you on your
    keys". An agent declares its token only once it has heard every process that feeds it
    (the world, and netem when the sensing mode uses the radio), so frame 0 never goes
    to an agent whose subscriptions have not reached its publishers yet (a swarm across
    routers). Not logged: plumbing, not the run."""

    TYPE: ClassVar[str] = "hello"
    role: str = _f("str", "who greets: world or netem")
    id: int = _f("int", "agent greeted", lo=0)
    scenario: str = _f("str", "digest of the greeter's resolved scenario (Scenario.digest); "
                       "an agent whose own differs refuses the run", default="")


@_frozen
class Event(Message):
    """anyone -> all: something happened (join, death, fault, collision, invalid message)."""

    TYPE: ClassVar[str] = "event"
    t: float = _f("float", "sim time (s)", lo=0)
    kind: str = _f("str", "join, lost, collision, invalid, fault, info, netem")
    id: int = _f("int", "agent concerned, -1 = none", lo=-1)
    text: str = _f("str", "human-readable detail")
    data: dict = _f("json", "machine-readable detail; for kind fault: fault id, phase "
                    "(start or end), kind, targets, at_s, duration_s, k, t, live, params",
                    default={})


@_frozen
class NetemStats(Message):
    """netem -> all, 1 Hz: per-link and total counters (see docs/protocol.md)."""

    TYPE: ClassVar[str] = "netem_stats"
    t: float = _f("float", "sim time (s)", lo=0)
    totals: dict = _f("json", "sent, delivered, lost_* by cause, duplicated, corrupted, latency")
    links: dict = _f("json", "'src->dst' -> the same counters")
    links_omitted: bool = _f("bool", "not every link is in this message (a large swarm: "
                             "see docs/netem.md): links holds its share of them, the others "
                             "are as the messages before gave them", default=False)
    final: bool = _f("bool", "netem's last message of the run (it follows the world's "
                     "summary): the recorder's log is complete once both are in",
                     default=False)
    sources: dict = _f("json", "'id' -> the sender's throttle and queue counters (offered, "
                       "throttled, released, queue_dropped, pending, pending_discarded), "
                       "every sender in every message", default={})


def carry_links(msg: NetemStats, last: NetemStats | None) -> NetemStats:
    """``msg``, with the links of ``last`` (the previous message, itself carried) that it
    left out: the latest totals beside each link's latest counters."""
    if msg.links_omitted and last is not None:
        return dataclasses.replace(msg, links={**last.links, **msg.links})
    return msg


@_frozen
class Summary(Message):
    """world -> all, once at the end: what only the world knows."""

    TYPE: ClassVar[str] = "summary"
    t: float = _f("float", "sim time at the end (s)", lo=0)
    wall_s: float = _f("float", "wall seconds from first to last frame", lo=0)
    frames: int = _f("int", "frames stepped", lo=0)
    lost: tuple = _f("ints", "agents dropped from the barrier", lo=0)
    lost_why: tuple = _f("strs", "why each was dropped (liveliness or frozen)")
    invalid: int = _f("int", "invalid messages the world dropped", lo=0)
    contacts: int = _f("int", "body contacts the physics engine saw (100 Hz)", lo=0)
    completed: bool = _f("bool", "the run reached its end (false: stopped early)")
    timing: dict = _f("json", "world's wall-time budget per frame by phase (s)", default={})
    nice: int = _f("int", "the world's scheduling nice value (realtime asks for "
                   "run.realtime_nice)", lo=-20, hi=19, default=0)
    obstacle_contacts: int = _f("int", "UAV-obstacle contacts the physics engine saw (100 Hz)",
                                lo=0, default=0)


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls for cls in (Odom, Uvdar, Ref, Pose, Rx, Truth, Clock, Mission,
                              Join, Hello, Event, NetemStats, Summary)
}


#: how much of a dropped message's error a log line keeps
LOGGED_ERROR_MAX = 300


class DropCounter:
    """Counts messages dropped as invalid, per source and reason; logs once per source per 10 s."""

    def __init__(self, logger: logging.Logger | None = None, log_every_s: float = 10.0) -> None:
        self.total = 0
        self.by_source: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._log = logger or _LOG
        self._every = log_every_s

    def drop(self, source: str, err: Exception) -> None:
        self.total += 1
        self.by_source[source] = self.by_source.get(source, 0) + 1
        now = time.monotonic()  # rate limiting only; never feeds the simulation
        if now - self._last_log.get(source, -1e9) >= self._every:
            self._last_log[source] = now
            text = str(err)  # an error may quote what came: a line, not the whole payload
            if len(text) > LOGGED_ERROR_MAX:
                text = f"{text[:LOGGED_ERROR_MAX]}... ({len(text)} characters)"
            self._log.warning("dropped invalid message from %s (%d so far): %s", source,
                              self.by_source[source], text)


def try_decode(cls: type[Message], data: bytes | bytearray | memoryview, source: str,
               drops: DropCounter) -> Any:
    """Decode or count the drop and return None."""
    try:
        return cls.decode(data)
    except ProtocolError as e:
        drops.drop(source, e)
        return None
