"""Tests of emulator/protocol.py: round trips, validation of untrusted bytes, drop counting,
JSON Schema."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import subprocess
import sys
from typing import Any, ClassVar

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emulator.errors import EmulatorError, ProtocolError
from emulator.protocol import (
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    DropCounter,
    Message,
    Pose,
    Rx,
    try_decode,
)

TYPES = sorted(MESSAGE_TYPES)

DETECTION = {"id": 2, "x": 4.0, "y": -1.5, "z": 0.25, "cov": tuple(float(i) for i in range(9))}


def _valid_value(f: dataclasses.Field, i: int) -> Any:
    """A valid, non-default value for field ``f`` (the ``i``-th field), from its metadata."""
    kind, lo, hi = f.metadata["kind"], f.metadata["lo"], f.metadata["hi"]
    base = 0.0 if lo is None else float(lo)
    num = base + 1.25 + i if hi is None else (base + float(hi)) / 2
    return {
        "int": lambda: int(math.ceil(num)),
        "float": lambda: num,
        "str": lambda: f"text {i}",
        "bool": lambda: True,
        "floats": lambda: (num, num + 0.5 if hi is None else num),
        "ints": lambda: (int(math.ceil(num)), int(math.ceil(num)) + 1),
        "strs": lambda: ("a", f"b{i}"),
        "blobs": lambda: (b"\x00\x01", b"", bytes(range(256))),
        "detections": lambda: (DETECTION, dict(DETECTION, id=5, x=-3.0)),
        "json": lambda: {"sent": 10, "latency": {"mean_s": 0.01, "p99_s": None},
                         "lost": [1, 2.5, "x", True]},
    }[kind]()


# one valid instance per type, every field set explicitly (also the defaulted ones)
EXAMPLES: dict[str, dict[str, Any]] = {
    name: {f.name: _valid_value(f, i) for i, f in enumerate(dataclasses.fields(cls))}
    for name, cls in MESSAGE_TYPES.items()
}


def example(name: str) -> Message:
    return MESSAGE_TYPES[name](**EXAMPLES[name])


def body_of(name: str) -> dict[str, Any]:
    return msgpack.unpackb(example(name).encode(), raw=False)


def fields_of(cls: type) -> list[dataclasses.Field]:
    return list(dataclasses.fields(cls))


def fields_where(pred) -> list[tuple[str, str]]:
    return [(name, f.name) for name, cls in MESSAGE_TYPES.items() for f in fields_of(cls)
            if pred(f)]


DETECTION_FIELDS = fields_where(lambda f: f.metadata["kind"] == "detections")
JSON_FIELDS = fields_where(lambda f: f.metadata["kind"] == "json")


# ---------------------------------------------------------------- registry


def test_registry_lists_every_type() -> None:
    # the core types of the wire protocol (others may be added)
    assert {"odom", "ref", "pose", "rx", "truth", "clock", "event"} <= set(MESSAGE_TYPES)
    for name, cls in MESSAGE_TYPES.items():
        assert cls.TYPE == name
        assert issubclass(cls, Message) and dataclasses.is_dataclass(cls)
        first = fields_of(cls)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(example(name), first, EXAMPLES[name][first])


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", TYPES)
def test_encode_decode_round_trip(name: str) -> None:
    msg = example(name)
    data = msg.encode()
    assert isinstance(data, bytes)
    out = MESSAGE_TYPES[name].decode(data)
    assert out == msg
    assert MESSAGE_TYPES[name].decode(bytearray(data)) == msg
    assert MESSAGE_TYPES[name].decode(memoryview(data)) == msg
    assert next(iter(msgpack.unpackb(data, raw=False))) == "v"   # version first on the wire


@pytest.mark.parametrize("name", TYPES)
def test_json_round_trip(name: str) -> None:
    msg = example(name)
    obj = msg.to_json()
    text = json.dumps(obj, allow_nan=False)         # JSON-able, strictly
    assert obj["v"] == PROTOCOL_VERSION
    assert MESSAGE_TYPES[name].from_json(json.loads(text)) == msg


DEFAULTED = fields_where(lambda f: f.default is not dataclasses.MISSING
                         or f.default_factory is not dataclasses.MISSING)


@pytest.mark.parametrize(("name", "key"), DEFAULTED)
def test_decode_fills_defaults(name: str, key: str) -> None:
    cls = MESSAGE_TYPES[name]
    f = next(f for f in fields_of(cls) if f.name == key)
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    body = body_of(name)
    del body[key]
    assert getattr(cls.decode(msgpack.packb(body)), key) == default


def test_float_fields_accept_integers() -> None:
    body = body_of("pose")
    body["x"] = 3
    out = Pose.decode(msgpack.packb(body))
    assert out.x == 3.0 and isinstance(out.x, float)


# Strategies built from the field metadata: every generated instance is valid.
_I64 = (-(2**63), 2**63 - 1)
_finite = dict(allow_nan=False, allow_infinity=False)


def _float(f: dataclasses.Field) -> st.SearchStrategy:
    lo, hi = f.metadata["lo"], f.metadata["hi"]
    return st.floats(min_value=lo, max_value=hi, **_finite)


def _int(f: dataclasses.Field) -> st.SearchStrategy:
    lo, hi = f.metadata["lo"], f.metadata["hi"]
    return st.integers(min_value=_I64[0] if lo is None else int(lo),
                       max_value=_I64[1] if hi is None else int(hi))


_json_leaf = (st.none() | st.booleans() | st.integers(*_I64) | st.floats(**_finite)
              | st.text(max_size=8))
_json_value = st.recursive(
    _json_leaf, lambda inner: st.lists(inner, max_size=3)
    | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=12)
_detection = st.fixed_dictionaries({
    "id": st.integers(0, _I64[1]), "x": st.floats(**_finite), "y": st.floats(**_finite),
    "z": st.floats(**_finite),
    "cov": st.lists(st.floats(**_finite), min_size=9, max_size=9).map(tuple)})


def _strategy(f: dataclasses.Field) -> st.SearchStrategy:
    kind = f.metadata["kind"]
    tuples = lambda s: st.lists(s, max_size=5).map(tuple)  # noqa: E731
    return {
        "int": lambda: _int(f),
        "float": lambda: _float(f),
        "str": lambda: st.text(max_size=20),
        "bool": st.booleans,
        "floats": lambda: tuples(_float(f)),
        "ints": lambda: tuples(_int(f)),
        "strs": lambda: tuples(st.text(max_size=8)),
        "blobs": lambda: tuples(st.binary(max_size=16)),
        "detections": lambda: tuples(_detection),
        "json": lambda: st.dictionaries(st.text(max_size=6), _json_value, max_size=4),
    }[kind]()


_TRUTH_ARRAYS = ("ids", "x", "y", "z", "yaw", "vx", "vy")


@st.composite
def _truth(draw: Any) -> Message:
    # Truth's per-UAV arrays must all be as long as ids
    cls = MESSAGE_TYPES["truth"]
    n = draw(st.integers(0, 5))
    kwargs = {}
    for f in fields_of(cls):
        if f.name in _TRUTH_ARRAYS:
            elem = _int(f) if f.metadata["kind"] == "ints" else _float(f)
            kwargs[f.name] = tuple(draw(st.lists(elem, min_size=n, max_size=n)))
        else:
            kwargs[f.name] = draw(_strategy(f))
    return cls(**kwargs)


def messages() -> st.SearchStrategy:
    return st.one_of([_truth() if name == "truth" else
                      st.builds(cls, **{f.name: _strategy(f) for f in fields_of(cls)})
                      for name, cls in sorted(MESSAGE_TYPES.items())])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=messages())
def test_round_trips_hypothesis(msg: Message) -> None:
    cls = type(msg)
    assert cls.decode(msg.encode()) == msg
    assert cls.from_json(json.loads(json.dumps(msg.to_json(), allow_nan=False))) == msg


def _encode_field_by_field(msg: Message) -> bytes:
    """What encode() gives, spelled out: "v", then every field in order, tuples as lists."""
    body: dict[str, Any] = {"v": PROTOCOL_VERSION}
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        value = getattr(msg, f.name)
        body[f.name] = list(value) if isinstance(value, tuple) else value
    return msgpack.packb(body, use_bin_type=True)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=messages())
def test_encode_is_the_fields_in_order(msg: Message) -> None:
    """encode() (one getter of every field, kept per class) gives the same bytes as
    reading the fields one by one, for every type."""
    assert msg.encode() == _encode_field_by_field(msg)


# ---------------------------------------------------------------- untrusted bytes


@settings(max_examples=500, deadline=None)
@given(data=st.binary(max_size=300), name=st.sampled_from(TYPES))
def test_random_bytes_decode_or_protocol_error(data: bytes, name: str) -> None:
    cls = MESSAGE_TYPES[name]
    try:
        out = cls.decode(data)
    except ProtocolError:
        return
    assert isinstance(out, cls)


_any_msgpack = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
    | st.text(max_size=6) | st.binary(max_size=6),
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text(max_size=4) | st.binary(max_size=4), inner, max_size=4),
    max_leaves=15)


@settings(max_examples=500, deadline=None)
@given(name=st.sampled_from(TYPES), data=st.data(), value=_any_msgpack)
def test_mutated_field_decodes_or_protocol_error(name: str, data, value: Any) -> None:
    # valid message, one field replaced by any msgpack value: valid or ProtocolError only
    body = body_of(name)
    key = data.draw(st.sampled_from(sorted(body)))
    body[key] = value
    cls = MESSAGE_TYPES[name]
    try:
        out = cls.decode(msgpack.packb(body, use_bin_type=True))
    except ProtocolError:
        return
    assert isinstance(out, cls)
    assert out.encode() == cls.decode(out.encode()).encode()   # what decodes re-encodes


def _decode_both(cls: type, data: bytes) -> tuple[Any, Any]:
    """(result or error text) of decode with the class's fast path, and with its full
    checks only (the fast path switched off for the second call)."""
    def one() -> Any:
        try:
            return cls.decode(data)
        except ProtocolError as e:
            return f"error: {e}"
    fast = one()
    cls.prepare()
    saved = {a: cls.__dict__[a] for a in ("_fast", "_fast_raw")}
    cls._fast = lambda body: None
    cls._fast_raw = lambda data: None
    try:
        slow = one()
    finally:
        for a, v in saved.items():
            setattr(cls, a, v)
    return fast, slow


@settings(max_examples=400, deadline=None)
@given(name=st.sampled_from(TYPES), data=st.data(), value=_any_msgpack,
       mutate=st.booleans())
def test_fast_decoder_agrees_with_the_full_checks(name: str, data, value: Any,
                                                  mutate: bool) -> None:
    # valid bodies and bodies with one field replaced by any msgpack value: the straight-
    # line decoder gives the same message, or the same error, as the field-by-field checks
    body = body_of(name)
    if mutate:
        body[data.draw(st.sampled_from(sorted(body)))] = value
    cls = MESSAGE_TYPES[name]
    fast, slow = _decode_both(cls, msgpack.packb(body, use_bin_type=True))
    assert fast == slow
    if not mutate:
        assert isinstance(fast, cls)


@pytest.mark.parametrize("name", TYPES)
def test_prepare_builds_the_decoder_the_first_decode_would(name: str) -> None:
    # an agent prepares its inputs' classes before it joins (agent/node.py): the decoder
    # is then in place, the one a first decode would have built, decoding the same
    import dataclasses

    cls = MESSAGE_TYPES[name]
    saved = {a: cls.__dict__[a] for a in ("_spec", "_names", "_fast", "_fast_raw")
             if a in cls.__dict__}
    for a in saved:
        delattr(cls, a)
    try:
        spec, fast = cls.prepare()
        assert cls.__dict__["_fast"] is fast and cls.__dict__["_spec"] is spec
        raw = cls.__dict__["_fast_raw"]
        assert [s[0] for s in spec] == [f.name for f in dataclasses.fields(cls)]
        assert cls.prepare() == (spec, fast) and cls.__dict__["_fast_raw"] is raw  # once
        data = msgpack.packb(body_of(name), use_bin_type=True)
        assert cls.decode(data) == fast(msgpack.unpackb(data)) == raw(data) is not None
    finally:
        for a, v in saved.items():
            setattr(cls, a, v)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msg=messages())
def test_fast_decoder_agrees_on_generated_messages(msg: Message) -> None:
    fast, slow = _decode_both(type(msg), msg.encode())
    assert fast == slow == msg


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(TYPES), data=st.data())
def test_fast_decoder_from_bytes_agrees_on_damaged_bytes(name: str, data) -> None:
    # what the radio and a broken client make of the bytes: a byte changed, some cut off
    # or added, another protocol version, not a map, not MessagePack at all. The decoder
    # from the bytes gives the same message, or the same error, as the full checks.
    body = body_of(name)
    good = msgpack.packb(body, use_bin_type=True)
    how = data.draw(st.sampled_from(["flip", "cut", "extra", "version", "list", "noise"]))
    if how == "flip":
        i = data.draw(st.integers(0, len(good) - 1))
        bad = good[:i] + bytes([good[i] ^ data.draw(st.integers(1, 255))]) + good[i + 1:]
    elif how == "cut":
        bad = good[:data.draw(st.integers(0, len(good) - 1))]
    elif how == "extra":
        bad = good + data.draw(st.binary(min_size=1, max_size=8))
    elif how == "version":
        bad = msgpack.packb({**body, "v": data.draw(st.sampled_from(
            [0, 2, True, 1.0, "1", None]))}, use_bin_type=True)
    elif how == "list":
        bad = msgpack.packb(list(body.values()), use_bin_type=True)
    else:
        bad = data.draw(st.binary(max_size=64))
    cls = MESSAGE_TYPES[name]
    fast, slow = _decode_both(cls, bad)
    assert fast == slow
    if how in ("cut", "extra", "version", "list"):
        assert isinstance(fast, str) and fast.startswith("error: ")


@pytest.mark.parametrize(("value", "ok"), [
    ((1.0, float("inf")), False), ((1e308, 1e308), True), ((float("nan"),), False),
    ((1, 2.0), True), ((), True), ((True,), False)])
def test_fast_decoder_float_lists_edge_cases(value: tuple, ok: bool) -> None:
    # an overflowing sum of finite floats, or an int in a float list, takes the full
    # checks (and passes, the int made a float); a NaN, inf or bool is refused by both,
    # with the same error
    body = body_of("truth")
    n = len(value)
    for k in _TRUTH_ARRAYS:
        body[k] = list(range(n)) if k == "ids" else [0.5] * n
    body["x"] = list(value)
    cls = MESSAGE_TYPES["truth"]
    fast, slow = _decode_both(cls, msgpack.packb(body, use_bin_type=True))
    assert fast == slow
    assert isinstance(fast, cls) is ok
    if ok:
        assert fast.x == tuple(float(v) for v in value)
        assert all(type(v) is float for v in fast.x)


_json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats()
    | st.text(max_size=4) | st.binary(max_size=3),
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text(max_size=3) | st.integers(0, 3), inner, max_size=4),
    max_leaves=25)


def _full_walk_accepts(value: Any) -> bool:
    """_json_finite's own element-by-element walk (its fast check switched off)."""
    from emulator import protocol

    saved = protocol._json_ok
    protocol._json_ok = lambda v: False
    try:
        protocol._json_finite(value, "p")
        return True
    except ProtocolError:
        return False
    finally:
        protocol._json_ok = saved


@settings(max_examples=500, deadline=None)
@given(value=st.dictionaries(st.text(max_size=3), _json_like, max_size=4))
def test_json_fast_check_agrees_with_the_full_walk(value: Any) -> None:
    from emulator.protocol import _json_ok

    assert _json_ok(value) is _full_walk_accepts(value)


@pytest.mark.parametrize("depth", [31, 32, 33])
def test_json_fast_check_depth_limit_is_the_full_walks(depth: int) -> None:
    from emulator.protocol import _json_ok

    verdicts = []
    for leaf in (0, [], {}):
        nested: Any = leaf
        for _ in range(depth):
            nested = [nested]
        value = {"a": nested}
        verdicts.append(_full_walk_accepts(value))
        assert _json_ok(value) is verdicts[-1], (depth, leaf)
    assert verdicts == [depth <= 31] * 3  # the leaf sits at depth + 1; 32 levels at most


@pytest.mark.parametrize("depth", [100, 500, 1000])
@pytest.mark.parametrize(("name", "key"), JSON_FIELDS)
def test_deeply_nested_json_field_is_a_protocol_error(name: str, key: str, depth: int) -> None:
    # msgpack itself allows ~1024 levels; validation must not hit RecursionError
    nested: Any = 0
    for _ in range(depth):
        nested = [nested]
    body = body_of(name)
    body[key] = {"a": nested}
    with pytest.raises(ProtocolError, match=f"{name}.{key}"):
        MESSAGE_TYPES[name].decode(msgpack.packb(body))


@pytest.mark.parametrize("data", [b"", b"\xc1", b"\x92\x01", msgpack.packb([1, 2]),
                                  msgpack.packb(5), msgpack.packb("odom"),
                                  msgpack.packb({1: 2}), msgpack.packb({"v": 1}) + b"\x00"])
@pytest.mark.parametrize("name", TYPES)
def test_garbage_is_a_protocol_error(name: str, data: bytes) -> None:
    with pytest.raises(ProtocolError, match=f"^{name}: "):
        MESSAGE_TYPES[name].decode(data)


def test_protocol_error_is_an_emulator_error() -> None:
    assert issubclass(ProtocolError, EmulatorError)


# ---------------------------------------------------------------- field validation

_BAD_DETECTIONS = [
    [dict(DETECTION, cov=[0.0] * 8)], [dict(DETECTION, extra=1)],
    [{k: v for k, v in DETECTION.items() if k != "z"}], [dict(DETECTION, id=-1)],
    [dict(DETECTION, id=1.0)], [dict(DETECTION, x="1")], [dict(DETECTION, cov=[True] * 9)],
    [[1, 2, 3]], {"a": 1}, "detections",
]
WRONG_TYPES: dict[str, list[Any]] = {
    "int": ["1", 1.5, True, None, [1]],
    "float": ["1.0", True, None, [1.0], {"x": 1.0}],
    "str": [5, b"swarming", None, ["a"]],
    "bool": [1, 0, "true", None],
    "floats": [1.0, "abc", [1.0, "a"], [True], [None], {"a": 1.0}],
    "ints": [1, [True], [1.0], ["1"], [None]],
    "strs": ["frozen", ["a", 1], [b"a"]],
    "blobs": ["str", b"abc", ["str"], [[1]], [1]],
    "detections": _BAD_DETECTIONS,
    "json": [[1], "x", 5, {"a": b"x"}, {"a": {"b": [1, {"c": b""}]}}],
}


def _bad_values() -> list[tuple[str, str, Any]]:
    out = []
    for name, cls in sorted(MESSAGE_TYPES.items()):
        for f in fields_of(cls):
            kind, lo, hi = f.metadata["kind"], f.metadata["lo"], f.metadata["hi"]
            values = list(WRONG_TYPES[kind])
            for bound, step in ((lo, -1), (hi, +1)):   # just outside the accepted range
                if bound is None:
                    continue
                if kind in ("int", "float"):
                    values.append(float(bound) + step if kind == "float" else int(bound) + step)
                elif kind == "floats":
                    values.append([float(bound), float(bound) + 0.5 * step])
                elif kind == "ints":
                    values.append([int(bound), int(bound) + step])
            out += [(name, f.name, v) for v in values]
    return out


BAD_VALUES = _bad_values()


@pytest.mark.parametrize(("name", "key", "value"), BAD_VALUES)
def test_wrong_type_or_range_is_a_protocol_error(name: str, key: str, value: Any) -> None:
    body = body_of(name)
    body[key] = value
    with pytest.raises(ProtocolError, match=f"{name}.{key}"):
        MESSAGE_TYPES[name].decode(msgpack.packb(body, use_bin_type=True))


FLOAT_FIELDS = fields_where(lambda f: f.metadata["kind"] == "float")
FLOATS_FIELDS = fields_where(lambda f: f.metadata["kind"] == "floats")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(("name", "key"), FLOAT_FIELDS)
def test_non_finite_float_field(name: str, key: str, bad: float) -> None:
    body = body_of(name)
    body[key] = bad
    with pytest.raises(ProtocolError, match="not finite"):
        MESSAGE_TYPES[name].decode(msgpack.packb(body))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(("name", "key"), FLOATS_FIELDS)
def test_non_finite_inside_float_list(name: str, key: str, bad: float) -> None:
    body = body_of(name)
    body[key] = [body[key][0], bad]
    with pytest.raises(ProtocolError, match=rf"{name}\.{key}\[1\]: not finite"):
        MESSAGE_TYPES[name].decode(msgpack.packb(body))


@pytest.mark.parametrize("where", ["x", "cov"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_inside_detection(where: str, bad: float) -> None:
    det = dict(DETECTION, cov=list(DETECTION["cov"]))
    if where == "x":
        det["x"] = bad
    else:
        det["cov"][4] = bad
    for name, key in DETECTION_FIELDS:
        body = body_of(name)
        body[key] = [det]
        with pytest.raises(ProtocolError, match="not finite"):
            MESSAGE_TYPES[name].decode(msgpack.packb(body))


@pytest.mark.parametrize("bad", [math.nan, math.inf])
@pytest.mark.parametrize(("name", "key"), JSON_FIELDS)
def test_non_finite_inside_json_field(name: str, key: str, bad: float) -> None:
    body = body_of(name)
    body[key] = {"0->1": {"latency": [0.1, bad]}}
    with pytest.raises(ProtocolError, match="not finite"):
        MESSAGE_TYPES[name].decode(msgpack.packb(body))


REQUIRED = fields_where(lambda f: f.default is dataclasses.MISSING
                        and f.default_factory is dataclasses.MISSING)


@pytest.mark.parametrize(("name", "key"), REQUIRED)
def test_missing_field(name: str, key: str) -> None:
    body = body_of(name)
    del body[key]
    with pytest.raises(ProtocolError, match=f"missing field '{key}'"):
        MESSAGE_TYPES[name].decode(msgpack.packb(body))


@pytest.mark.parametrize("name", TYPES)
def test_extra_field(name: str) -> None:
    body = body_of(name)
    body["surprise"] = 1
    with pytest.raises(ProtocolError, match="unexpected fields.*surprise"):
        MESSAGE_TYPES[name].decode(msgpack.packb(body))


@pytest.mark.parametrize("version", [0, 2, -1, "1", 1.0, True, None, [1]])
@pytest.mark.parametrize("name", ["odom", "truth", "netem_stats"])
def test_wrong_version(name: str, version: Any) -> None:
    body = body_of(name)
    body["v"] = version
    with pytest.raises(ProtocolError, match="protocol version"):
        MESSAGE_TYPES[name].decode(msgpack.packb(body))


def test_missing_version() -> None:
    body = body_of("pose")
    del body["v"]
    with pytest.raises(ProtocolError, match="protocol version None"):
        Pose.decode(msgpack.packb(body))


@pytest.mark.parametrize("obj", [
    [1, 2], "text", None,
    {"v": 1, "k": 0, "t": 0.0, "id": 0, "payloads": "AAAA"},        # not a list
    {"v": 1, "k": 0, "t": 0.0, "id": 0, "payloads": [5]},           # not a string
    {"v": 1, "k": 0, "t": 0.0, "id": 0, "payloads": ["a"]},         # bad base64
    {"v": 1, "k": 0, "t": 0.0, "id": 0, "payloads": ["!!!!"]},      # not base64 at all
    {"v": 1, "k": 0, "t": 10**400, "id": 0, "payloads": []},        # beyond float range
    {"v": 1, "k": 0, "t": 0.0, "id": 0},                            # missing field
])
def test_from_json_rejects_bad_records(obj: Any) -> None:
    with pytest.raises(ProtocolError):
        Rx.from_json(obj)


# ---------------------------------------------------------------- drops


def test_try_decode_counts_drops(caplog: pytest.LogCaptureFixture) -> None:
    drops = DropCounter()
    good = example("pose").encode()
    with caplog.at_level(logging.WARNING, logger="swarmemu.protocol"):
        assert try_decode(Pose, b"\xc1garbage", "agent/3", drops) is None
        assert try_decode(Pose, example("odom").encode(), "agent/3", drops) is None  # wrong type
        assert try_decode(Pose, msgpack.packb({"v": 1}), "netem", drops) is None
        assert try_decode(Pose, good, "agent/3", drops) == example("pose")
    assert drops.total == 3
    assert drops.by_source == {"agent/3": 2, "netem": 1}
    # rate-limited: one warning per source per 10 s
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2
    assert {r.args[0] for r in warnings} == {"agent/3", "netem"}


def test_drop_counter_custom_logger_and_interval(caplog: pytest.LogCaptureFixture) -> None:
    log = logging.getLogger("test.drops")
    drops = DropCounter(logger=log, log_every_s=0.0)
    with caplog.at_level(logging.WARNING, logger="test.drops"):
        for _ in range(3):
            drops.drop("x", ProtocolError("bad"))
    assert drops.total == 3 and drops.by_source == {"x": 3}
    assert len([r for r in caplog.records if r.name == "test.drops"]) == 3


# ---------------------------------------------------------------- JSON Schema


@pytest.mark.parametrize("name", TYPES)
def test_json_schema_lists_every_field_as_required(name: str) -> None:
    cls = MESSAGE_TYPES[name]
    schema = cls.json_schema()
    names = [f.name for f in fields_of(cls)]
    assert schema["title"] == name
    assert schema["type"] == "object"
    assert schema["required"] == ["v", *names]
    assert set(schema["properties"]) == {"v", *names}
    assert schema["properties"]["v"]["const"] == PROTOCOL_VERSION
    assert set(example(name).to_json()) == set(schema["required"])
    kind_type = {"int": "integer", "float": "number", "str": "string", "bool": "boolean",
                 "floats": "array", "ints": "array", "strs": "array", "blobs": "array",
                 "detections": "array", "json": "object"}
    for f in fields_of(cls):
        prop = schema["properties"][f.name]
        assert prop["type"] == kind_type[f.metadata["kind"]]
        assert prop["description"] == f.metadata["doc"]
    json.dumps(schema)  # serialisable


def test_truth_arrays_must_match_ids() -> None:
    body = body_of("truth")
    body["ids"] = [0, 1, 2]  # x, y, ... keep their two values
    with pytest.raises(ProtocolError, match="values for 3 ids"):
        MESSAGE_TYPES["truth"].decode(msgpack.packb(body, use_bin_type=True))


def test_pose_memo_gives_the_same_pose_remembers_no_failure_and_stays_bounded() -> None:
    from emulator import protocol

    pose = Pose(src=3, seq=7, t=1.5, x=1.0, y=-2.0, z=1.2, yaw=0.25)
    raw = pose.encode()
    off = subprocess.run([sys.executable, "-c", "from emulator import protocol; "
                          "print(protocol._POSE_MEMO_MAX)"], capture_output=True, text=True)
    assert off.stdout.strip() == "0", off.stderr  # a process starts without the memo
    protocol.remember_poses(0)
    assert Pose.decode(raw) == pose and Pose.decode(raw) is not Pose.decode(raw)
    assert protocol._POSE_MEMO == {}
    protocol.remember_poses()
    try:
        _pose_memo_case(protocol, pose, raw)
    finally:
        protocol.remember_poses(0)
    assert protocol._POSE_MEMO == {} and Pose.decode(raw) is not Pose.decode(raw)


def _pose_memo_case(protocol: Any, pose: Pose, raw: bytes) -> None:
    assert Pose.decode(raw) == pose
    assert Pose.decode(bytearray(raw)) is Pose.decode(memoryview(raw))  # by value, once
    body = msgpack.unpackb(raw)
    body["x"] = float("nan")
    bad = msgpack.packb(body)
    for _ in range(3):  # each time it fails: a failure is never remembered
        with pytest.raises(ProtocolError, match="pose.x"):
            Pose.decode(bad)
    assert bad not in protocol._POSE_MEMO
    for seq in range(protocol._POSE_MEMO_MAX + 10):
        Pose.decode(dataclasses.replace(pose, seq=seq).encode())
        assert len(protocol._POSE_MEMO) <= protocol._POSE_MEMO_MAX
    # -0.0 and 0.0 are other bytes: each decodes to its own value
    neg = Pose.decode(dataclasses.replace(pose, yaw=-0.0).encode())
    assert math.copysign(1.0, neg.yaw) == -1.0
    assert math.copysign(1.0, Pose.decode(dataclasses.replace(pose, yaw=0.0).encode()).yaw) == 1.0


# --- a detection's fast check (every UVDAR message holds tens of them) -----------------------
_ANY = st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.floats(allow_nan=True),
                 st.sampled_from([1e308, -1e308, -0.0, 2**70]), st.text(max_size=2),
                 st.lists(st.floats(allow_nan=True), max_size=10))


def _a_detection(full: bool) -> dict[str, Any]:
    d: dict[str, Any] = {"id": 3, "x": 1.5, "y": -2.0, "z": 0.25,
                         "cov": [0.1, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.3]}
    if full:
        d.update(n=4, age=0.0)
    return d


def _both_checks(d: Any) -> tuple[Any, Any]:
    from emulator.protocol import _detection, _detection_fast

    try:
        slow: Any = _detection(d, "detections[0]")
    except ProtocolError as e:
        slow = e
    return _detection_fast(d), slow


@settings(max_examples=400, deadline=None)
@given(full=st.booleans(), data=st.data(), value=_ANY, drop=st.booleans(),
       extra=st.booleans())
def test_fast_detection_check_agrees_with_the_full_one(full: bool, data, value: Any,
                                                       drop: bool, extra: bool) -> None:
    """A detection with one field replaced by anything (or dropped, or an unknown key
    added): the fast check gives the full check's result, key order included, or None,
    and None whenever the full check refuses it."""
    d = _a_detection(full)
    key = data.draw(st.sampled_from([*sorted(d), "cov_item"]))
    if key == "cov_item":
        d["cov"][data.draw(st.integers(0, 8))] = value
    elif drop:
        del d[key]
    else:
        d[key] = value
    if extra:
        d["w"] = 1.0
    fast, slow = _both_checks(d)
    if isinstance(slow, ProtocolError):
        assert fast is None
    elif fast is not None:
        assert list(fast.items()) == list(slow.items())
        assert all(type(c) is float for c in fast["cov"]) and type(fast["cov"]) is tuple


@pytest.mark.parametrize(("change", "fast_ok", "slow_ok"), [
    ({}, True, True),
    ({"x": 1}, False, True),  # an int: the full check makes it a float
    ({"cov": [1e308] * 9}, False, True),  # finite, but their sum is not: the full check
    ({"x": 1e308, "y": 1e308}, False, True),
    ({"cov": [math.inf] + [0.0] * 8}, False, False),
    ({"x": math.nan}, False, False),
    ({"id": True}, False, False),
    ({"id": -1}, False, False),
    ({"age": -0.0}, True, True),
    ({"age": -1e-9}, False, False),
    ({"n": 0}, False, False),
])
def test_fast_detection_check_edge_cases(change: dict[str, Any], fast_ok: bool,
                                         slow_ok: bool) -> None:
    d = {**_a_detection(True), **change}
    fast, slow = _both_checks(d)
    assert (fast is not None) is fast_ok
    assert (not isinstance(slow, ProtocolError)) is slow_ok
    if fast is not None:
        assert list(fast.items()) == list(slow.items())
    six = {k: v for k, v in _a_detection(True).items() if k != "age"}  # n without age
    fast6, slow6 = _both_checks(six)
    assert fast6 is None and slow6["n"] == 4


def test_the_fast_decoder_builds_what_init_builds_with_slots_or_without() -> None:
    """The fast decoder sets a slotted message's fields by their descriptors (no __init__),
    defaults and default factories included, then runs __post_init__; a message without
    slots goes through its __init__. Either way: the object __init__ would build, of the
    same types; and a __post_init__ that refuses leaves the error to the full checks."""
    from emulator.protocol import _f

    class Base(Message):
        TYPE: ClassVar[str] = "test_fast"
        a: int = _f("int", "a", lo=0)
        b: tuple = _f("floats", "b", default=())
        c: dict = _f("json", "c", default={})
        d: str = _f("str", "d", default="x")

        def __post_init__(self) -> None:
            if self.a == 13:
                raise ValueError("a is 13")

    slotted = dataclasses.dataclass(frozen=True, slots=True)(
        type("Slotted", (Base,), {"__annotations__": dict(Base.__annotations__),
                                  **{k: Base.__dict__[k] for k in "abcd"}}))
    plain = dataclasses.dataclass(frozen=True)(
        type("Plain", (Base,), {"__annotations__": dict(Base.__annotations__),
                                **{k: Base.__dict__[k] for k in "abcd"}}))
    for cls in (slotted, plain):
        for body, want in (({"a": 1}, cls(a=1)),
                           ({"a": 2, "b": [1.5, 2.0], "d": "y"}, cls(a=2, b=(1.5, 2.0), d="y")),
                           ({"a": 3, "c": {"k": [1]}}, cls(a=3, c={"k": [1]}))):
            got = cls.decode(msgpack.packb({"v": PROTOCOL_VERSION, **body}))
            assert got == want and type(got) is cls
            assert [type(getattr(got, n)) for n in "abcd"] == [type(getattr(want, n))
                                                              for n in "abcd"]
        assert cls.decode(msgpack.packb({"v": PROTOCOL_VERSION, "a": 1})).c == {}
        first = cls.decode(msgpack.packb({"v": PROTOCOL_VERSION, "a": 1}))
        second = cls.decode(msgpack.packb({"v": PROTOCOL_VERSION, "a": 1}))
        assert first.c is not second.c  # a fresh default from the factory each time
        with pytest.raises(ProtocolError, match="a is 13"):
            cls.decode(msgpack.packb({"v": PROTOCOL_VERSION, "a": 13}))
        with pytest.raises(dataclasses.FrozenInstanceError):
            first.a = 2  # type: ignore[misc]


def test_a_dropped_messages_log_line_is_cut_not_the_whole_payload(caplog) -> None:
    """A review: a rejected 100 KB netem/set went whole into one warning line."""
    import logging

    from emulator.protocol import LOGGED_ERROR_MAX, DropCounter
    drops = DropCounter(logging.getLogger("t-drops"))
    with caplog.at_level(logging.WARNING, logger="t-drops"):
        drops.drop("k", ValueError("[" * 100_000))
    [rec] = caplog.records
    line = rec.getMessage()
    assert len(line) < LOGGED_ERROR_MAX + 100 and line.endswith("... (100000 characters)")
    assert drops.total == 1
