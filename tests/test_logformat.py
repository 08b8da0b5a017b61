"""The log layout (emulator.logformat) and the recorder's MCAP writer, without a swarm:
messages in, the real MCAP file read back by the standard Python reader and by the report."""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import jsonschema
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from conftest import ROOT, swarmemu_cmd
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from emulator import config
from emulator.config import UvdarConfig
from emulator.errors import EmulatorError, ProtocolError
from emulator.logformat import (
    FATE_CORRUPT,
    FATE_OK,
    FATE_UNMATCHED,
    HOLD_S,
    LOG_FORMAT,
    RECORD_TYPES,
    TX_MEMORY_S,
    LogTransform,
    batch_record,
    deliveries,
    message_from_record,
    settle_uvdar_cov,
    unbatch,
    uvdar_from_record,
    uvdar_record,
)
from emulator.protocol import Odom, Pose, Ref, Rx, Summary, Truth, Uvdar
from emulator.recorder import McapRecorder
from emulator.report import read_mcap, report_from_mcap

RUN = "logs1"
KEY = f"swarm/{RUN}"


def _pose(src: int, seq: int, t: float) -> bytes:
    return Pose(src=src, seq=seq, t=t, x=1.0 + src, y=2.0, z=2.5, yaw=0.1).encode()


def _ref(i: int, k: int, payloads: tuple[bytes, ...]) -> bytes:
    return Ref(k=k, t=k / 10, id=i, x=0.5, y=0.25, z=2.5, yaw=0.0, state="swarming",
               neighbours=1, input_age_s=0.1, invalid=0, payloads=payloads).encode()


def test_transmission_logged_once_and_each_delivery_as_a_row() -> None:
    lt = LogTransform(RUN)
    p0 = _pose(0, 7, 0.5)
    recs = lt.records(f"{KEY}/agent/0/ref", _ref(0, 5, (p0,)))
    assert [(r.topic, r.type_name) for r in recs] == [(f"{KEY}/agent/0/ref", "ref")]
    assert "payloads" not in recs[0].obj and recs[0].obj["neighbours"] == 1
    assert recs[0].obj["tx"] == [{"src": 0, "seq": 7, "t": 0.5, "x": 1.0, "y": 2.0, "z": 2.5,
                                  "yaw": 0.1}]
    schema = RECORD_TYPES["ref"].schema  # every field its schema names, and no other
    assert set(recs[0].obj) == set(schema["properties"])
    assert set(recs[0].obj["tx"][0]) == set(schema["properties"]["tx"]["items"]["properties"])
    corrupt = bytes([p0[0] ^ 0xFF]) + p0[1:]  # no longer a msgpack map
    stranger = _pose(3, 9, 0.4)  # valid, but never transmitted in this log
    rx = Rx(k=6, t=0.6, id=2, payloads=(p0, corrupt, p0, stranger),
            tx_s=(0.5, 0.5, 0.5, 0.4)).encode()
    held = lt.records(f"{KEY}/agent/2/rx", rx)
    assert [r.held for r in held] == [True] and lt.held == 1  # the stranger's ref may follow
    recs = lt.release(None)  # the end of the log: it never came
    assert recs[0].type_name == "rx" and lt.held == 0
    assert json.loads(json.dumps(recs[0].obj)) == {
                           "v": 1, "k": 6, "t": 0.6, "id": 2, "tx_s": [0.5, 0.5, 0.5, 0.4],
                           "src": [0, -1, 0, 3],
                           "seq": [7, -1, 7, 9],
                           "fate": [FATE_OK, FATE_CORRUPT, FATE_OK, FATE_UNMATCHED]}
    raw = [r for r in recs[1:]]
    assert [r.type_name for r in raw] == ["invalid", "invalid"]
    assert base64.b64decode(raw[0].obj["payload_b64"]) == corrupt
    assert raw[0].obj["within"] == {"k": 6, "id": 2, "index": 1}
    assert base64.b64decode(raw[1].obj["payload_b64"]) == stranger
    assert lt.corrupt_deliveries == 2 and lt.invalid == 0
    rows = list(deliveries([(r.topic, r.type_name, r.obj) for r in recs]))
    assert [(d.src, d.seq, d.receiver, d.t, d.fate) for d in rows] == [
        (0, 7, 2, 0.6, "ok"), (-1, -1, 2, 0.6, "corrupt"), (0, 7, 2, 0.6, "ok"),
        (3, 9, 2, 0.6, "unmatched")]


class _DecodingEveryTime(LogTransform):
    """release as it was before 24 Dec: every held bundle's deliveries not remembered are
    decoded again at every call (at 60 UAVs in realtime that was two thirds of the
    recorder's CPU, and the recorder fell 15 s behind)."""

    def release(self, now_t: float | None) -> list:
        def is_pose(payload: bytes) -> bool:
            try:
                return Pose.decode(payload) is not None
            except ProtocolError:
                return False

        def waits(rx: Rx) -> bool:
            return any(p not in self._tx and is_pose(p) for p in rx.payloads)

        out, keep = [], []
        for held in self._held:
            key, rx = held[0], held[1]
            if now_t is None or rx.t <= now_t - HOLD_S or not waits(rx):
                out += self._rx(key, rx)
            else:
                keep.append(held)
        self._held = keep
        return out


_STEP = st.one_of(
    st.tuples(st.just("ref"), st.integers(0, 3), st.integers(0, 11)),  # sender, pose number
    st.tuples(st.just("rx"), st.integers(0, 3),  # receiver; deliveries: pose numbers, -1 corrupt
              st.lists(st.integers(-1, 11), min_size=1, max_size=4),
              st.sampled_from([0.0, 1.5])),  # stamped now, or longer ago than HOLD_S
    st.tuples(st.just("release"), st.integers(0, 2)),  # 0: the same time again, else later
    st.tuples(st.just("far"), st.integers(0, 3)),  # a ref far ahead: older ones forgotten
)


@settings(max_examples=300, deadline=None)
@given(st.lists(_STEP, max_size=40))
def test_held_bundles_release_as_when_they_were_decoded_every_time(steps: list) -> None:
    """LogTransform.release looks a held bundle's poses up instead of decoding them again,
    and skips a look when nothing was remembered or held and no time passed: the same
    records, in the same order, as decoding every time."""
    ours, theirs = LogTransform(RUN), _DecodingEveryTime(RUN)
    now = 1.0
    for step in steps:
        kind = step[0]
        if kind == "ref" or kind == "far":
            src = step[1]
            pose_t = 0.1 * step[2] if kind == "ref" else now + TX_MEMORY_S + 1.0
            if kind == "far":
                now = pose_t
            args = (f"{KEY}/agent/{src}/ref", _ref(src, 1, (_pose(src, round(pose_t * 10), pose_t),)))
        elif kind == "rx":
            payloads = tuple(b"\xff" if n < 0 else _pose(n % 4, n, 0.1 * n) for n in step[2])
            args = (f"{KEY}/agent/{step[1]}/rx",
                    Rx(k=round(now * 10), t=round(max(0.0, now - step[3]), 1), id=step[1],
                       payloads=payloads).encode())
        if kind != "release":
            a, b = ours.records(*args), theirs.records(*args)
        else:
            now += 0.5 * step[1]
            a, b = ours.release(now), theirs.release(now)
        assert [(r.topic, r.type_name, r.obj) for r in a] == \
            [(r.topic, r.type_name, r.obj) for r in b]
        assert ours.held == theirs.held
    a, b = ours.release(None), theirs.release(None)
    assert [(r.topic, r.obj) for r in a] == [(r.topic, r.obj) for r in b]


def test_ref_record_reads_back_as_the_ref_without_payloads() -> None:
    ref = Ref(k=3, t=0.3, id=1, x=0.5, y=0.25, z=2.5, yaw=0.0, state="swarming", neighbours=2,
              input_age_s=0.1, invalid=3, payloads=(_pose(1, 3, 0.3),))
    (rec,) = LogTransform(RUN).records(f"{KEY}/agent/1/ref", ref.encode())
    back = message_from_record("ref", json.loads(json.dumps(rec.obj)))
    assert back == dataclasses.replace(ref, payloads=())


def test_transmissions_are_forgotten_after_the_memory_window() -> None:
    lt = LogTransform(RUN)
    old = _pose(0, 0, 1.0)
    lt.records(f"{KEY}/agent/0/ref", _ref(0, 10, (old,)))
    late = 1.0 + TX_MEMORY_S + 1.0
    lt.records(f"{KEY}/agent/1/ref", _ref(1, int(late * 10), (_pose(1, 0, late),)))
    assert len(lt._tx) == 1  # the first one is gone: memory stays bounded
    assert lt.records(f"{KEY}/agent/1/rx", Rx(k=700, t=70.0, id=1, payloads=(old,)).encode()
                      )[0].held
    assert lt.release(70.0 + HOLD_S / 2) == []  # waits HOLD_S of sim time for a ref
    rec = lt.release(70.0 + HOLD_S)
    assert rec[0].obj["fate"] == [FATE_UNMATCHED] and len(rec) == 2  # still kept, raw


def test_an_rx_heard_before_the_ref_of_its_poses_is_matched() -> None:
    """The recorder hears the sender's ref and netem's rx from two processes: on a loaded
    machine the rx can come first. It waits for the ref, then logs every delivery ok."""
    lt = LogTransform(RUN)
    p0, p1 = _pose(0, 4, 0.4), _pose(1, 4, 0.4)
    lt.records(f"{KEY}/agent/1/ref", _ref(1, 4, (p1,)))
    rx = Rx(k=5, t=0.5, id=2, payloads=(p1, p0), tx_s=(0.4, 0.4)).encode()
    assert lt.records(f"{KEY}/agent/2/rx", rx)[0].held
    assert lt.release(0.5) == []  # p0's ref not heard yet
    recs = lt.records(f"{KEY}/agent/0/ref", _ref(0, 4, (p0,)))
    assert [r.type_name for r in recs] == ["ref"]
    (out,) = lt.release(0.5)
    assert out.type_name == "rx" and out.obj["fate"] == [FATE_OK, FATE_OK]
    assert out.obj["src"] == [1, 0] and lt.corrupt_deliveries == 0 and lt.held == 0


def test_the_recorder_writes_a_held_rx_after_its_ref(tmp_path: Path) -> None:
    sc = config.from_dict({"swarm": {"n": 2}})
    rec = McapRecorder(tmp_path / "run.mcap", sc, RUN)
    p0 = _pose(0, 1, 0.1)
    assert rec.write(f"{KEY}/agent/1/rx", Rx(k=2, t=0.2, id=1, payloads=(p0,),
                                             tx_s=(0.1,)).encode(), 1) == "rx"
    rec.write(f"{KEY}/agent/0/ref", _ref(0, 1, (p0,)), 2)
    rec.finish()
    _, records, _ = read_mcap(tmp_path / "run.mcap")
    kinds = [(kind, obj.get("fate")) for _, kind, obj in records if kind in ("ref", "rx", "invalid")]
    assert kinds == [("ref", None), ("rx", [FATE_OK])]


def test_a_frames_ref_batch_is_written_before_its_rx_batch(tmp_path: Path) -> None:
    """A review: a frame's rx batch was opened by rx k (before the refs k came), rx k+1
    made from refs k joined it, and the file had 78 of 768 deliveries (a 30 s run) before
    the ref that carried their transmission. The frame's refs are now written first."""
    sc = config.from_dict({"swarm": {"n": 2}})
    rec = McapRecorder(tmp_path / "run.mcap", sc, RUN)
    p1 = _pose(0, 1, 0.1)
    rec.write(f"{KEY}/agent/1/rx", Rx(k=1, t=0.1, id=1, payloads=(), tx_s=()).encode(), 1)
    rec.write(f"{KEY}/agent/0/ref", _ref(0, 1, (p1,)), 2)
    rec.write(f"{KEY}/agent/1/rx", Rx(k=2, t=0.2, id=1, payloads=(p1,),
                                      tx_s=(0.1,)).encode(), 3)
    rec.finish()
    with open(tmp_path / "run.mcap", "rb") as f:
        order = [c.topic.rsplit("/", 1)[-1] for _, c, _ in
                 make_reader(f).iter_messages(log_time_order=False)
                 if c.topic.startswith(f"{KEY}/batch/")]
    assert order == ["ref", "rx"]
    _, records, _ = read_mcap(tmp_path / "run.mcap")
    assert [o["fate"] for _, kind, o in records if kind == "rx"] == [[], [FATE_OK]]


def test_invalid_payloads_stay_raw_and_are_counted() -> None:
    lt = LogTransform(RUN)
    recs = lt.records(f"{KEY}/agent/1/odom", b"\xc1\xff garbage")
    assert [r.topic for r in recs] == ["_invalid"] and "within" not in recs[0].obj
    assert base64.b64decode(recs[0].obj["payload_b64"]) == b"\xc1\xff garbage"
    bad_tx = lt.records(f"{KEY}/agent/1/ref", _ref(1, 3, (b"\x01\x02",)))
    assert [r.type_name for r in bad_tx] == ["ref", "invalid"] and bad_tx[0].obj["tx"] == []
    assert bad_tx[1].obj["within"] == {"k": 3, "id": 1, "index": 0}
    assert lt.invalid == 1


def test_uvdar_as_arrays_round_trips() -> None:
    dets = tuple({"id": j, "x": 1.0 + j, "y": -0.5 * j, "z": 0.125, "cov": tuple(
        float(9 * j + c) for c in range(9))} for j in range(3))
    msg = Uvdar(k=4, t=0.4, id=1, detections=dets)
    recs = LogTransform(RUN).records(f"{KEY}/agent/1/uvdar", msg.encode())
    obj = recs[0].obj
    assert obj["ids"] == [0, 1, 2] and obj["x"] == [1.0, 2.0, 3.0]
    assert obj["cov"] == [float(c) for c in range(27)]
    assert uvdar_from_record(json.loads(json.dumps(obj))) == msg


def _sensor_message(filter_on: bool) -> tuple[Uvdar, UvdarConfig]:
    """A real sensor's detections of 6 UAVs over 30 frames (the last, with coasting tracks
    when ``filter_on``): what the world publishes."""
    from world.uvdar import UvdarSensor

    cfg = UvdarConfig(filter=filter_on)
    rng = np.random.default_rng(7)
    sensor = UvdarSensor(cfg, range(6), np.random.default_rng(3))
    xyz = np.column_stack([rng.uniform(-6, 6, (6, 2)), np.full(6, 2.0)])
    yaw = rng.uniform(-np.pi, np.pi, 6)
    msgs = []
    for k in range(30):
        out = sensor.observe(k * 0.1, range(6), xyz + 0.05 * k, yaw + 0.02 * k)
        msgs.append(Uvdar(k=k, t=k * 0.1, id=0, detections=tuple(out[0])))
    return max(msgs, key=lambda m: len(m.detections)), cfg


@pytest.mark.parametrize("filter_on", [False, True])
def test_uvdar_covariances_are_recomputed_exactly(filter_on: bool) -> None:
    msg, cfg = _sensor_message(filter_on)
    assert len(msg.detections) >= 3
    wire = Uvdar.decode(msg.encode())
    (rec,) = LogTransform(RUN, cfg).records(f"{KEY}/agent/0/uvdar", msg.encode())
    assert "cov" not in rec.obj  # the model's: not kept
    back = uvdar_from_record(json.loads(json.dumps(rec.obj)), cfg)
    assert back == wire  # every double of every covariance, bit for bit
    # a reader without the scenario's [uvdar] table says so rather than guess
    with pytest.raises(ProtocolError, match=r"\[uvdar\] table"):
        uvdar_from_record(rec.obj)


def test_a_covariance_not_from_the_model_is_kept() -> None:
    msg, cfg = _sensor_message(True)
    dets = list(msg.detections)
    other = dict(dets[1])
    other["cov"] = tuple(c * (1 + 1e-15) + 1e-18 for c in other["cov"])  # a last-bit change
    dets[1] = other
    odd = dataclasses.replace(msg, detections=tuple(dets))
    (rec,) = LogTransform(RUN, cfg).records(f"{KEY}/agent/0/uvdar", odd.encode())
    assert len(rec.obj["cov"]) == 9 * len(dets)
    assert uvdar_from_record(json.loads(json.dumps(rec.obj)), cfg) == Uvdar.decode(odd.encode())
    # another [uvdar] table (another pixel noise): its covariances are kept too
    (rec2,) = LogTransform(RUN, UvdarConfig(pixel_noise_px=2.0)).records(
        f"{KEY}/agent/0/uvdar", msg.encode())
    assert "cov" in rec2.obj


def test_plain_records_are_the_messages_json_form() -> None:
    from test_protocol import example

    lt = LogTransform(RUN)
    keys = {"odom": f"{KEY}/agent/{example('odom').id}/odom", "truth": f"{KEY}/truth", "clock": f"{KEY}/clock",
            "mission": f"{KEY}/mission", "event": f"{KEY}/event",
            "netem_stats": f"{KEY}/netem/stats", "summary": f"{KEY}/summary"}
    for name, key in keys.items():
        msg = example(name)
        (rec,) = lt.records(key, msg.encode())
        assert rec.type_name == name
        assert json.loads(json.dumps(rec.obj)) == json.loads(json.dumps(msg.to_json())), name


def test_every_record_type_has_a_schema_naming_its_fields() -> None:
    for name, rt in RECORD_TYPES.items():
        assert rt.schema["type"] == "object" and rt.schema["properties"], name
        assert set(rt.schema["required"]) <= set(rt.schema["properties"]), name
    assert "payloads" not in RECORD_TYPES["ref"].schema["properties"]
    assert RECORD_TYPES["invalid"].counts_as is None and RECORD_TYPES["rx"].counts_as == "rx"


def _write_log(path: Path, compression: str, frames: int = 50) -> McapRecorder:
    sc = config.load(None, ["swarm.n=2", f'record.compression="{compression}"'])
    rec = McapRecorder(path, sc, RUN)
    for k in range(frames):
        t = k / 10
        rec.write(f"{KEY}/truth", Truth(k=k, t=t, ids=(0, 1), x=(0.0, 6.0), y=(0.0, 0.0),
                                       z=(2.5, 2.5), yaw=(0.0, 0.0), vx=(0.1, 0.1),
                                       vy=(0.0, 0.0), phase="swarming").encode(), 1000 + k)
        for i in (0, 1):
            rec.write(f"{KEY}/agent/{i}/ref", _ref(i, k, (_pose(i, k, t),)), 1000 + k)
        for i in (0, 1):
            rec.write(f"{KEY}/agent/{i}/rx", Rx(k=k + 1, t=t + 0.1, id=i,
                                                payloads=(_pose(1 - i, k, t),)).encode(), 1000 + k)
    rec.write(f"{KEY}/summary", Summary(t=frames / 10, wall_s=1.0, frames=frames, lost=(),
                                        lost_why=(), invalid=0, contacts=0,
                                        completed=True).encode(), 2000)
    rec.finish()
    return rec


@pytest.mark.parametrize("compression, chunk", [("zstd", "zstd"), ("lz4", "lz4"), ("none", "")])
def test_standard_reader_opens_each_compression(tmp_path: Path, compression: str,
                                                chunk: str) -> None:
    path = tmp_path / "run.mcap"
    _write_log(path, compression)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert {ci.compression for ci in summary.chunk_indexes} == {chunk}
        topics: dict[str, int] = {}
        rows: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            obj = json.loads(message.data)
            assert schema is not None and schema.encoding == "jsonschema"
            # every message validates against its channel's schema; a batch's columns are
            # typed field by field (a review: `cols` was an untyped object for Foxglove)
            jsonschema.Draft7Validator(json.loads(schema.data)).validate(obj)
            if channel.metadata.get("type") == "batch":  # a frame of both agents' records
                assert obj["of"] == channel.topic.rsplit("/", 1)[1]
                cols = json.loads(schema.data)["properties"]["cols"]["properties"]
                assert set(obj["cols"]) <= set(cols) and cols["id"]["items"]["type"] == "integer"
                if obj["of"] == "ref":
                    pose = cols["tx"]["items"]["items"]["properties"]  # decoded broadcasts
                    assert pose["x"]["type"] == "number" and pose["src"]["type"] == "integer"
                rows[obj["of"]] = rows.get(obj["of"], 0) + obj["rows"]
                assert sorted(obj["cols"]["id"]) == [0, 1]
    assert topics[f"{KEY}/truth"] == 50 and topics[f"{KEY}/batch/ref"] == 50
    assert topics[f"{KEY}/batch/rx"] == 50 and rows == {"ref": 100, "rx": 100}
    assert not any("/agent/" in t for t in topics)  # every record went into its frame's batch
    assert "_invalid" not in topics  # every delivery matched its transmission
    report, _ = report_from_mcap(path)
    assert report["truth_frames"] == 50 and report["completed"] is True
    assert report["messages"] == {"ref": 100, "rx": 100, "summary": 1, "truth": 50}
    assert report["invalid_logged"] == 0  # every record read back as its message
    assert report["invalid_by"]["agents"] == {"0": 0, "1": 0}
    _, records, complete = read_mcap(path)
    assert complete
    assert sum(1 for d in deliveries(records) if d.fate == "ok") == 100


def test_zstd_chunks_are_written_at_the_recorders_level(tmp_path: Path) -> None:
    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from emulator.recorder import ZSTD_LEVEL

    _write_log(tmp_path / "run.mcap", "zstd", frames=200)
    with open(tmp_path / "run.mcap", "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records
                  if isinstance(r, Chunk)]
    assert chunks and ZSTD_LEVEL == 6
    for chunk in chunks:
        raw = zstandard.ZstdDecompressor().decompress(chunk.data,
                                                      max_output_size=chunk.uncompressed_size)
        assert zstandard.compress(raw, ZSTD_LEVEL) == chunk.data  # bit for bit: level 6
        assert zstandard.compress(raw, 3) != chunk.data


def test_compression_shrinks_the_log(tmp_path: Path) -> None:
    sizes = {c: _write_log(tmp_path / f"{c}.mcap", c, frames=400).path.stat().st_size
             for c in ("zstd", "lz4", "none")}
    assert sizes["zstd"] < sizes["lz4"] < sizes["none"]
    assert sizes["zstd"] * 4 < sizes["none"]


def _det(j: int, x: float, y: float, z: float) -> dict:
    return {"id": j, "x": x, "y": y, "z": z, "cov": tuple(0.01 * (c % 4 == 0) for c in range(9)),
            "n": 2, "age": 0.0}


def _batch_inputs() -> list[tuple[str, bytes]]:
    """Two frames of three agents: odom, uvdar on the mm grid (with a -0.0), uvdar off it,
    ref and rx; one ref on another agent's key, and a garbage odom."""
    out: list[tuple[str, bytes]] = []
    for k in range(2):
        t = k / 10
        out.append((f"{KEY}/truth", Truth(k=k, t=t, ids=(0, 1, 2), x=(0.0, 6.0, 3.0),
                                          y=(0.0, 0.0, 4.0), z=(2.5,) * 3, yaw=(0.0,) * 3,
                                          vx=(0.1,) * 3, vy=(0.0,) * 3,
                                          phase="swarming").encode()))
        for i in range(3):
            out.append((f"{KEY}/agent/{i}/odom", Odom(
                k=k, t=t, id=i, x=0.1 * i + 1 / 3, y=-2.0, z=2.5, yaw=0.25, vx=0.0, vy=-0.0,
                mission="start", rx=True, uvdar=True).encode()))
        grid = (_det(1, 6.001, -0.0, 0.012), _det(2, -3.25, 4.0, -0.004))
        off = (_det(0, 6.0001, 0.0, 0.0),)  # a tenth of a mm: not on the grid
        out.append((f"{KEY}/agent/0/uvdar", Uvdar(k=k, t=t, id=0, detections=grid).encode()))
        out.append((f"{KEY}/agent/1/uvdar", Uvdar(k=k, t=t, id=1, detections=()).encode()))
        out.append((f"{KEY}/agent/2/uvdar", Uvdar(k=k, t=t, id=2, detections=off).encode()))
        for i in range(3):
            out.append((f"{KEY}/agent/{i}/ref", _ref(i, k, (_pose(i, k, t),))))
        out.append((f"{KEY}/agent/1/ref", _ref(2, k, ())))  # agent 2's ref on agent 1's key
        out.append((f"{KEY}/agent/1/odom", b"\xc1 not msgpack"))
        for i in range(3):
            out.append((f"{KEY}/agent/{i}/rx", Rx(k=k, t=t, id=i, payloads=(
                _pose((i + 1) % 3, k, t),), tx_s=(t,)).encode()))
    return out


def test_batched_log_reads_back_every_record_exactly(tmp_path: Path) -> None:
    """The recorder writes per-agent records a frame at a time; the reader gives back the
    records the transform made, in order per agent, each on the key it came on."""
    sc = config.from_dict({"swarm": {"n": 3}})
    expected = []
    lt = LogTransform(RUN, sc.uvdar)
    rec = McapRecorder(tmp_path / "run.mcap", sc, RUN)
    for i, (key, payload) in enumerate(_batch_inputs()):
        expected += [(r.topic, r.type_name, json.loads(json.dumps(r.obj)))
                     for r in lt.records(key, payload)]
        rec.write(key, payload, 1000 + i)
    rec.finish()
    _, records, complete = read_mcap(tmp_path / "run.mcap")
    assert complete

    def per_topic(rows: list) -> dict:  # in order per key and per agent the record names
        out: dict = {}
        for topic, kind, obj in rows:
            if not topic.startswith("/"):  # not the Foxglove channels derived from them
                out.setdefault((topic, kind, obj.get("id")), []).append(obj)
        return out

    got = per_topic(records)
    assert got == per_topic(expected) and len(got) == 14  # truth, _invalid, 12 per agent
    got = {k[:2]: v for k, v in got.items()}
    odom = got[(f"{KEY}/agent/0/odom", "odom")][0]
    assert str(odom["vy"]) == "-0.0" and odom["x"] == 1 / 3  # doubles as they were
    uv = got[(f"{KEY}/agent/0/uvdar", "uvdar")][0]
    assert uv["x"] == [6.001, -3.25] and str(uv["y"][0]) == "-0.0"
    assert got[(f"{KEY}/agent/2/uvdar", "uvdar")][0]["x"] == [6.0001]
    # agent 2's ref on agent 1's key is not a valid ref (every reader drops it): kept on
    # _invalid, saying why (it was logged as agent 2's ref, and reports took it)
    foreign = [o for (topic, kind), rows in got.items() if kind == "invalid" for o in rows
               if o["key"] == f"{KEY}/agent/1/ref"]
    assert [o["error"] for o in foreign] == [f"ref of agent 2 published on {KEY}/agent/1/ref"] * 2
    with open(tmp_path / "run.mcap", "rb") as f:
        topics = {c.topic for _, c, _ in make_reader(f).iter_messages()}
    # every valid per-agent record is in a batch
    assert {t for t in topics if "/agent/" in t} == set()
    assert {f"{KEY}/batch/{t}" for t in ("odom", "uvdar", "ref", "rx")} <= topics


def test_a_batch_keeps_values_off_the_mm_grid_as_they_are() -> None:
    rows = [{"id": 0, "x": [0.001, -0.0]}, {"id": 1, "x": [2.0, -0.0, 0.0]}]
    b = batch_record("uvdar", rows)  # -0.0 has no integer form: its places are kept
    assert b["mm"] == ["x"] and b["neg0"] == {"x": [1, 3]}
    back = unbatch(json.loads(json.dumps(b)))[1]
    assert [[math.copysign(1, v) for v in r["x"]] for r in back] == [[1, -1], [1, -1, 1]]
    assert back == rows
    rows[0]["x"] = [0.001, 1e-4]
    assert batch_record("uvdar", rows)["mm"] == []
    rows[0]["x"] = [0.001, -7.25]
    b = batch_record("uvdar", rows)
    assert b["mm"] == ["x"] and b["cols"]["x"] == [[1, -7250], [2000, 0, 0]] and "neg0" in b
    assert unbatch(json.loads(json.dumps(b))) == ("uvdar", rows)


@pytest.mark.parametrize("bad, why", [
    ({"of": "truth", "rows": 1, "cols": {"id": [0]}}, "'of' must be one of"),
    ({"of": "odom", "rows": 0, "cols": {}}, "'rows' must be a positive"),
    ({"of": "odom", "rows": 2, "cols": {"id": [0]}}, "map each field .* to 2 values"),
    ({"of": "odom", "rows": 1, "cols": {"x": [0.5]}}, r"\(id among them\)"),
    ({"of": "odom", "rows": 1, "mm": ["x"], "cols": {"id": [0]}}, "'mm' must name"),
    ({"of": "uvdar", "rows": 1, "mm": ["x"], "cols": {"id": [0], "x": [5]}}, "millimetre column"),
    ({"of": "uvdar", "rows": 1, "mm": [], "neg0": {"x": [0]}, "cols": {"id": [0], "x": [[1]]}},
     "'neg0' must name millimetre columns"),
    ([1, 2], "expected a JSON object"),
])
def test_a_malformed_batch_is_refused_with_its_reason(bad: object, why: str) -> None:
    with pytest.raises(ProtocolError, match=why):
        unbatch(bad)


def test_the_reader_counts_a_batch_it_cannot_read(tmp_path: Path) -> None:
    """A batch record that is intact on disk but holds no rows (another writer's) is
    counted, and the log is not called complete."""
    sc = config.from_dict({"swarm": {"n": 2}})
    rec = McapRecorder(tmp_path / "run.mcap", sc, RUN)
    for i in (0, 1):
        rec.write(f"{KEY}/agent/{i}/ref", _ref(i, 0, ()), 1)
    rec._add(f"{KEY}/batch/rx", "batch", b'{"v":1,"of":"rx","rows":7,"mm":[],"cols":{}}', 2)
    rec.finish()
    from emulator import mcapread

    content = mcapread.read(tmp_path / "run.mcap")
    assert content.bad_batches == 1 and not content.complete and not content.damage
    assert content.damage_report()["unreadable_batches"] == 1
    assert [kind for _, kind, _ in content.records if kind in ("ref", "rx")] == ["ref", "ref"]


def _old_log(path: Path) -> None:
    """A log as swarmemu wrote it before log format 2: no ``log_format`` entry."""
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE)
        w.start()
        w.add_metadata("swarmemu", {"version": "0.1.0", "run_id": RUN, "seed": "1",
                                    "scenario": json.dumps(config.load(None).to_dict())})
        w.finish()


def test_old_log_is_refused_with_one_line(tmp_path: Path) -> None:
    _old_log(tmp_path / "old.mcap")
    with pytest.raises(EmulatorError, match=f"log format '1'.*reads log formats '2', '3', '4' \\(it writes '{LOG_FORMAT}'\\)"):
        report_from_mcap(tmp_path / "old.mcap")
    cli = subprocess.run(swarmemu_cmd("report", str(tmp_path / "old.mcap")), cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert cli.returncode == 2
    assert len(cli.stderr.strip().splitlines()) == 1 and "Traceback" not in cli.stderr
    assert "run the scenario again" in cli.stderr


def test_unknown_compression_is_a_config_error() -> None:
    with pytest.raises(EmulatorError, match="record.compression.*'zstd', 'lz4', 'none'"):
        config.load(None, ['record.compression="gzip"'])


# --- the recorder's end: the world's summary, then netem's final statistics ------------------
def _waiter(final: bool = False, gone: bool = False, linger_s: float = 30.0,
            set_final_after_s: float | None = None) -> tuple[bool, float]:
    import threading
    import time

    from emulator.recorder import wait_for_the_last

    fin, producers_gone, stop = threading.Event(), threading.Event(), threading.Event()
    if final:
        fin.set()
    if gone:
        producers_gone.set()
    if set_final_after_s is not None:
        threading.Timer(set_final_after_s, fin.set).start()
    t0 = time.monotonic()
    ended_on_final = wait_for_the_last(fin, producers_gone, stop, grace_s=30.0,
                                       linger_s=linger_s)
    return ended_on_final, time.monotonic() - t0


def test_the_recorder_ends_once_netems_final_statistics_are_in() -> None:
    """No linger when netem's last statistics are in (they follow the world's summary),
    whether or not world and netem have left yet; one that comes during the wait, or
    during the linger after the producers left, ends it as it arrives."""
    assert _waiter(final=True)[0] is True
    ended, waited = _waiter(set_final_after_s=0.05)  # producers still up, grace 30 s
    assert ended is True and waited < 10.0
    ended, waited = _waiter(gone=True, set_final_after_s=0.05)  # lingering 30 s
    assert ended is True and waited < 10.0


def test_without_netems_final_statistics_the_recorder_lingers_after_the_producers() -> None:
    """netem died (or the run has none): the old rule, producers gone plus the linger."""
    ended, waited = _waiter(gone=True, linger_s=0.3)
    assert ended is False and waited >= 0.3


def _sensor_frame(cfg: UvdarConfig, k: int = 12) -> list[Uvdar]:
    """Frame k of a real sensor watching 6 UAVs: every observer's uvdar message."""
    from world.uvdar import UvdarSensor

    rng = np.random.default_rng(11)
    sensor = UvdarSensor(cfg, range(6), np.random.default_rng(5))
    xyz = np.column_stack([rng.uniform(-6, 6, (6, 2)), np.full(6, 2.0)])
    yaw = rng.uniform(-np.pi, np.pi, 6)
    for j in range(k + 1):
        out = sensor.observe(j * 0.1, range(6), xyz + 0.05 * j, yaw + 0.02 * j)
    return [Uvdar(k=k, t=k * 0.1, id=i, detections=tuple(out[i])) for i in range(6)]


def test_the_recorder_checks_a_frames_covariances_together_as_one_by_one(tmp_path: Path
                                                                         ) -> None:
    """The recorder decides which uvdar records keep ``cov`` for a frame's records at
    once, when their batch is written. The log holds what the record-by-record transform
    gives: the model's covariances dropped, a changed one kept (its batch split there),
    an empty message, one on another agent's key; and each reads back bit for bit."""
    cfg = UvdarConfig(filter=True)
    sc = config.from_dict({"swarm": {"n": 6}, "sensing": {"mode": "uvdar"},
                           "uvdar": {"filter": True}})
    msgs = _sensor_frame(cfg)
    assert sum(len(m.detections) for m in msgs) >= 10
    dets = list(msgs[2].detections)
    dets[0] = dict(dets[0], cov=tuple(c * (1 + 1e-15) + 1e-18 for c in dets[0]["cov"]))
    msgs[2] = dataclasses.replace(msgs[2], detections=tuple(dets))  # not the model's
    msgs[4] = dataclasses.replace(msgs[4], detections=())
    inputs = [(f"{KEY}/truth", Truth(k=12, t=1.2, ids=tuple(range(6)), x=(0.0,) * 6,
                                     y=(0.0,) * 6, z=(2.0,) * 6, yaw=(0.0,) * 6,
                                     vx=(0.0,) * 6, vy=(0.0,) * 6, phase="swarming").encode())]
    inputs += [(f"{KEY}/agent/{m.id}/uvdar", m.encode()) for m in msgs]
    inputs.append((f"{KEY}/agent/0/uvdar", msgs[1].encode()))  # agent 1's, on 0's key
    lt = LogTransform(RUN, sc.uvdar)  # record by record
    expected = [(r.topic, r.type_name, json.loads(json.dumps(r.obj)))
                for key, payload in inputs for r in lt.records(key, payload)]
    kept = [obj["id"] for _, kind, obj in expected if kind == "uvdar" and "cov" in obj]
    assert kept == [2]  # only the changed one keeps its covariances
    rec = McapRecorder(tmp_path / "run.mcap", sc, RUN)
    for i, (key, payload) in enumerate(inputs):
        rec.write(key, payload, 1000 + i)
    rec.finish()
    _, records, complete = read_mcap(tmp_path / "run.mcap")
    got = [r for r in records if not r[0].startswith("/")]
    assert complete and sorted(got, key=str) == sorted(expected, key=str)
    for topic, kind, obj in got:
        if kind == "uvdar":
            want = next(m for m in msgs if m.id == obj["id"])
            assert uvdar_from_record(obj, cfg) == Uvdar.decode(want.encode())
    with open(tmp_path / "run.mcap", "rb") as f:
        batches = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages()
                   if c.topic == f"{KEY}/batch/uvdar"]
    # agents 0, 1 | 2 (with cov) | 3, 4, 5: three runs of rows with the same fields
    assert [b["cols"]["id"] for b in batches] == [[0, 1], [2], [3, 4, 5]]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), changed=st.sets(st.integers(0, 5), max_size=3),
       drop_n=st.sets(st.integers(0, 5), max_size=2))
def test_settling_a_frames_covariances_at_once_is_record_by_record(seed: int, changed: set,
                                                                   drop_n: set) -> None:
    """settle_uvdar_cov on a frame's records (kept cov, decided together) gives each the
    record uvdar_record(msg, model) gives alone: some covariances changed in the last bit,
    some detections without n."""
    from emulator.uvdar_cov import CovModel

    cfg = UvdarConfig(filter=True)
    model = CovModel.from_config(cfg)
    msgs = _sensor_frame(cfg, k=5 + seed % 20)
    rng = np.random.default_rng(seed)
    for i in changed | drop_n:
        if not msgs[i].detections:
            continue
        dets = list(msgs[i].detections)
        j = int(rng.integers(len(dets)))
        d = dict(dets[j])
        if i in changed:
            d["cov"] = tuple(c + 1e-17 * (q == 4) for q, c in enumerate(d["cov"]))
        if i in drop_n:
            d.pop("n", None)
            d.pop("age", None)
        dets[j] = d
        msgs[i] = dataclasses.replace(msgs[i], detections=tuple(dets))
    msgs = [Uvdar.decode(m.encode()) for m in msgs]
    one_by_one = [uvdar_record(m, model) for m in msgs]
    together = [uvdar_record(m, model, defer=True) for m in msgs]
    assert all("cov" in obj for obj, m in zip(together, msgs, strict=True) if m.detections)
    settle_uvdar_cov(together, model)
    assert together == one_by_one
    # and one by one as the record was made before: every covariance is the model's, or kept
    for obj, m in zip(one_by_one, msgs, strict=True):
        cov = [c for d in m.detections for c in d["cov"]]
        ok = bool(m.detections) and min(obj["n"]) >= 1 and min(obj["age"]) >= 0 and \
            model.covariance(np.column_stack([obj["x"], obj["y"], obj["z"]]), obj["n"],
                             obj["age"]).reshape(-1).tolist() == cov
        assert ("cov" in obj) == (bool(m.detections) and not ok)
