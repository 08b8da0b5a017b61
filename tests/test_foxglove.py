"""Foxglove scene channels: messages validate against Foxglove's published JSON schemas."""

from __future__ import annotations

import json
import math
import shutil
import subprocess

import jsonschema
import pytest
from conftest import ROOT

from emulator.config import Scenario, load
from emulator.foxglove_scene import (
    CHANNELS,
    EVENTS_TOPIC,
    ORDER_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    FoxgloveFeed,
    SceneSetup,
    blind_sectors,
    schema,
    schema_version,
)
from emulator.protocol import Event, Ref, Truth


def _truth(k: int, ids: tuple[int, ...], yaw: float = 0.3) -> Truth:
    n = len(ids)
    return Truth(k=k, t=k * 0.1, ids=ids, x=tuple(float(i) * 4 for i in ids), y=(1.0,) * n,
                 z=(2.5,) * n, yaw=(yaw,) * n, vx=(0.0,) * n, vy=(0.0,) * n, phase="swarming",
                 alive=ids)


def _ref(i: int, rx_src: tuple[int, ...], k: int = 0, state: str = "swarming") -> Ref:
    return Ref(k=k, t=k * 0.1, id=i, x=0.0, y=0.0, z=2.5, yaw=0.0, state=state,
               neighbours=len(rx_src), input_age_s=0.1, invalid=0, rx_src=rx_src,
               rx_seq=(0,) * len(rx_src), rx_tx_s=(0.0,) * len(rx_src))


SETUP = SceneSetup(d_p_m=10.8, obstacles=(), cameras_rad=())


def _validate(topic: str, obj: dict) -> None:
    jsonschema.validate(obj, schema(topic))


def test_schema_names_are_foxgloves_and_files_carry_them() -> None:
    for topic, (name, _filename) in CHANNELS.items():
        assert schema(topic)["title"] == name, topic
    assert CHANNELS[SCENE_TOPIC][0] == "foxglove.SceneUpdate"
    assert CHANNELS[TF_TOPIC][0] == "foxglove.FrameTransforms"
    assert CHANNELS[EVENTS_TOPIC][0] == "foxglove.Log"
    assert schema_version() == "@foxglove/schemas@2.1.0"


@pytest.mark.skipif(shutil.which("npm") is None or shutil.which("node") is None,
                    reason="npm and node are needed to fetch the pinned @foxglove/schemas")
def test_vendored_schemas_equal_the_pinned_package() -> None:
    proc = subprocess.run([str(ROOT / "scripts" / "update-foxglove-schemas"), "--check"],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_feed_scene_validates_one_entity_per_live_uav_and_deletes_the_lost() -> None:
    setup = SceneSetup(d_p_m=10.8, obstacles=({"circle": [5.0, 5.0, 1.0]},
                                              {"polygon": [[0, 0], [1, 0], [1, 1]]}),
                       cameras_rad=((math.radians(70), math.pi), (math.radians(-70), math.pi)))
    feed = FoxgloveFeed(setup)
    assert feed.feed(_ref(0, (1, 2, 3))) == []  # agent 0's answer to frame 0
    out = dict(feed.feed(_truth(1, (0, 1, 2, 3))))
    assert set(out) == {SCENE_TOPIC, TF_TOPIC, ORDER_TOPIC}
    for topic, obj in out.items():
        _validate(topic, obj)
    ents = {e["id"]: e for e in out[SCENE_TOPIC]["entities"]}
    assert sorted(i for i in ents if i.startswith("uav/")) == ["uav/0", "uav/1", "uav/2", "uav/3"]
    # the UAV is drawn in its own frame, which /tf places at its pose and heading
    assert ents["uav/2"]["frame_id"] == "uav_2" and ents["uav/2"]["frame_locked"] is True
    arrow = ents["uav/2"]["arrows"][0]["pose"]
    assert arrow["position"] == {"x": 0.0, "y": 0.0, "z": 0.0}
    assert arrow["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    assert ents["uav/2"]["texts"][0]["pose"]["position"] == {"x": 0.0, "y": 0.0, "z": 0.5}
    tf2 = {t["child_frame_id"]: t for t in out[TF_TOPIC]["transforms"]}["uav_2"]
    assert tf2["parent_frame_id"] == "world"
    assert tf2["translation"] == {"x": 8.0, "y": 1.0, "z": 2.5}
    yaw = 2 * math.atan2(tf2["rotation"]["z"], tf2["rotation"]["w"])
    assert yaw == pytest.approx(0.3, abs=2e-4)  # headings to about 0.01 degree
    # its state, also in the world frame: what the layout's table lists
    assert ents["state/2"]["frame_id"] == "world" and ents["state/2"]["arrows"] == []
    assert ents["state/2"]["metadata"] == ents["uav/2"]["metadata"]
    line = ents["links/0"]["lines"][0]
    assert len(line["points"]) == 4 and line["indices"] == [0, 1, 0, 2, 0, 3]  # three links
    ends = [line["points"][v] for v in line["indices"][1::2]]
    assert [p["x"] for p in ends] == [4.0, 8.0, 12.0]  # to each neighbour (x = 4 id)
    assert ents["links/1"]["lines"] == []
    assert "fov/0" in ents and len(ents["fov/0"]["lines"]) == 3  # two cameras, one blind sector
    assert len(ents["obstacles"]["cylinders"]) == 1 and len(ents["obstacles"]["lines"]) == 1
    tf = out[TF_TOPIC]["transforms"]
    assert [t["child_frame_id"] for t in tf] == ["uav_0", "uav_1", "uav_2", "uav_3"]
    assert out[ORDER_TOPIC]["psi"] == pytest.approx(1.0)
    # only agent 0 answered: the others have no count (not 0) and are not in the mean
    assert out[ORDER_TOPIC]["neighbours"] == {"0": 3}
    assert out[ORDER_TOPIC]["neighbours_mean"] == 3.0 and out[ORDER_TOPIC]["neighbours_min"] == 3
    # the next truth frame is inside the 10 Hz period only when it is 0.1 s later
    assert feed.feed(_truth(1, (0, 1, 2, 3))) == []
    # agent 2 lost: its entities go away in the next update, even between periods
    out = dict(feed.feed(_truth(2, (0, 1, 3))))
    _validate(SCENE_TOPIC, out[SCENE_TOPIC])
    dels = {d["id"] for d in out[SCENE_TOPIC]["deletions"]}
    assert {"uav/2", "state/2", "dp/2", "links/2", "fov/2"} <= dels
    assert "uav/2" not in {e["id"] for e in out[SCENE_TOPIC]["entities"]}
    out = dict(feed.feed(_truth(3, (0, 1, 3))))
    assert out[SCENE_TOPIC]["deletions"] == []


def _links(out: dict, i: int) -> list[float]:
    """The x of each neighbour UAV ``i``'s links reach in a scene (x = 4 id)."""
    [ent] = [e for e in out[SCENE_TOPIC]["entities"] if e["id"] == f"links/{i}"]
    if not ent["lines"]:
        return []
    line = ent["lines"][0]
    return [line["points"][v]["x"] for v in line["indices"][1::2]]


def _state(out: dict, i: int) -> str:
    [ent] = [e for e in out[SCENE_TOPIC]["entities"] if e["id"] == f"state/{i}"]
    return {m["key"]: m["value"] for m in ent["metadata"]}["state"]


@pytest.mark.parametrize("encoded", [False, True])
def test_frame_k_draws_the_refs_of_frame_k_minus_1_whichever_came_first(encoded: bool) -> None:
    """Truth k is drawn with each agent's newest ref of an earlier frame: in the log ref
    k-1 is its last (truth k comes before the refs of frame k); the live bridge can get a
    ref of frame k first, which is kept for frame k+1, not drawn with truth k."""
    import json

    def feed(f: FoxgloveFeed, msg: object) -> dict:
        if encoded:
            return {t: json.loads(d) for t, d in f.feed_encoded(msg)}  # type: ignore[arg-type]
        return dict(f.feed(msg))  # type: ignore[arg-type]

    ids = (0, 1, 2, 3)
    log_order, ahead = FoxgloveFeed(SETUP), FoxgloveFeed(SETUP)
    # the log's order: ref 0 (agent 0 hears 1 and 2), truth 1, ref 1 (hears 3), truth 2
    for f in (log_order, ahead):
        f.feed(_ref(0, (1, 2), k=0, state="hover"))
        f.feed(_ref(1, (0,), k=0, state="hover"))
    out_log = feed(log_order, _truth(1, ids))
    log_order.feed(_ref(0, (3,), k=1))
    # the bridge's: ref 1 of agent 0 and agent 1 overtake truth 1
    ahead.feed(_ref(0, (3,), k=1))
    ahead.feed(_ref(1, (), k=1))
    out_ahead = feed(ahead, _truth(1, ids))
    for out in (out_log, out_ahead):
        assert _links(out, 0) == [4.0, 8.0]  # ref 0's: to 1 and 2, not ref 1's to 3
        assert _links(out, 1) == [0.0]
        assert _state(out, 0) == "hover" and _state(out, 1) == "hover"
        assert out[ORDER_TOPIC]["neighbours"] == {"0": 2, "1": 1}
    assert out_ahead == out_log
    # frame 2 draws the refs of frame 1, from the log order and from the kept one
    log_order.feed(_ref(1, (), k=1))
    out_log, out_ahead = feed(log_order, _truth(2, ids)), feed(ahead, _truth(2, ids))
    for out in (out_log, out_ahead):
        assert _links(out, 0) == [12.0] and _links(out, 1) == []
        assert _state(out, 0) == "swarming"
        assert out[ORDER_TOPIC]["neighbours"] == {"0": 1, "1": 0}
    assert out_ahead == out_log


def test_a_late_ref_is_drawn_from_the_next_frame_and_never_replaces_a_newer_one() -> None:
    feed = FoxgloveFeed(SETUP)
    ids = (0, 1, 2)
    feed.feed(_ref(0, (1,), k=0))
    assert _links(dict(feed.feed(_truth(1, ids))), 0) == [4.0]
    # ref 1 comes after truth 2 (a late answer): truth 2 still has ref 0's, truth 3 ref 1's
    assert _links(dict(feed.feed(_truth(2, ids))), 0) == [4.0]
    feed.feed(_ref(0, (2,), k=1))
    feed.feed(_ref(0, (1, 2), k=3))  # an answer to frame 3: for truth 4
    assert _links(dict(feed.feed(_truth(3, ids))), 0) == [8.0]
    feed.feed(_ref(0, (), k=2))  # older than the one kept for truth 4
    assert _links(dict(feed.feed(_truth(4, ids))), 0) == [4.0, 8.0]
    feed.feed(_ref(0, (), k=2))  # older than the one drawn: ignored
    assert _links(dict(feed.feed(_truth(5, ids))), 0) == [4.0, 8.0]


def test_events_become_foxglove_logs_with_levels() -> None:
    feed = FoxgloveFeed(SceneSetup(d_p_m=10.8, obstacles=(), cameras_rad=()))
    [(topic, log)] = feed.feed(Event(t=12.5, kind="lost", id=2, text="agent 2 lost"))
    assert topic == EVENTS_TOPIC
    _validate(EVENTS_TOPIC, log)
    assert log["timestamp"] == {"sec": 12, "nsec": 500_000_000}
    assert log["level"] == 4 and log["name"] == "lost/uav2"
    [(_, log)] = feed.feed(Event(t=1.0, kind="fault", id=1, text="gps_drift: 0.5 m/s"))
    assert log["level"] == 3
    out = dict(feed.feed(_truth(0, (0, 1))))
    ents = {e["id"]: e for e in out[SCENE_TOPIC]["entities"]}
    assert ents["uav/1"]["arrows"][0]["color"]["r"] == 1.0  # red: faulty
    assert "FAULT gps_drift" in ents["uav/1"]["texts"][0]["text"]


def test_blind_sector_of_the_two_sided_cameras_is_behind() -> None:
    [(a0, a1)] = blind_sectors([(math.radians(70), math.pi), (math.radians(-70), math.pi)])
    # cameras at +-70 deg with 180 deg FOV see [-160, 160]: blind 20 deg each side of 180
    width = (a1 - a0) % (2 * math.pi)
    assert math.degrees(width) == pytest.approx(40.0, abs=1.0)
    assert math.degrees(a0) % 360 == pytest.approx(160.0, abs=1.0)
    assert blind_sectors([(0.0, 2 * math.pi)]) == []


def test_setup_from_scenario_uvdar() -> None:
    sc: Scenario = load(ROOT / "scenarios" / "thesis_uvdar_3cam.toml")
    setup = SceneSetup.from_scenario(sc)
    assert setup.d_p_m == pytest.approx(sc.flocking.d_p_m)
    assert len(setup.cameras_rad) == 3
    assert blind_sectors(setup.cameras_rad) == []  # three 180 deg cameras cover the circle


def test_layout_file_is_the_generated_one_and_names_only_our_topics() -> None:
    import json
    import re

    from emulator.foxglove_layout import layout_text

    text = (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert text == layout_text(), "regenerate: python -m emulator.foxglove_layout > docs/..."
    panels = re.findall(r'"panelType": "(\w+)"', text)
    assert sorted(panels) == ["Log", "Plot", "Table", "ThreeDee"]
    topics = set(re.findall(r'"(/[a-z]+)[."]', text))
    assert topics == set(CHANNELS), topics
    json.loads(text)


@pytest.mark.parametrize("uvdar", [False, True])
def test_encoded_feed_is_the_json_of_the_dict_feed_byte_for_byte(uvdar: bool) -> None:
    """The recorder writes feed_encoded (the scene from SceneEncoder's kept fragments):
    over a random run of joins, departures, state changes, faults and links, every
    message is the compact JSON of what feed() gives, and a scene changes with them."""
    import json
    import random

    rng = random.Random(11 + uvdar)
    setup = SceneSetup(d_p_m=10.8, obstacles=({"circle": [5.0, 5.0, 1.0]},
                                              {"polygon": [[0, 0], [1, 0], [1, 1]]}),
                       cameras_rad=((math.radians(70), math.pi), (math.radians(-70), math.pi))
                       if uvdar else ())
    plain, fast = FoxgloveFeed(setup), FoxgloveFeed(setup)
    compact = json.JSONEncoder(separators=(",", ":"), check_circular=False)
    ids = list(range(8))
    scenes = set()
    states = ("", "hover", "swarming", "stopped", "mystery")
    for k in range(60):
        msgs: list = []
        if k % 7 == 3 and len(ids) > 3:
            ids.remove(rng.choice(ids))  # a UAV leaves: its entities are deleted
        if k % 11 == 5:
            ids.append(max(ids) + 1)
        for i in ids:
            if rng.random() < 0.5:
                src = tuple(rng.sample(range(12), rng.randint(0, 6)))  # may name absent ones
                msgs.append(Ref(k=k, t=k * 0.1, id=i, x=0.0, y=0.0, z=2.5, yaw=0.0,
                                state=rng.choice(states), neighbours=len(src),
                                input_age_s=0.1, invalid=0, rx_src=src,
                                rx_seq=(0,) * len(src), rx_tx_s=(0.0,) * len(src)))
        if k % 9 == 2:
            msgs.append(Event(t=k * 0.1, kind="fault", id=rng.choice(ids),
                              text=rng.choice(["gps_drift: 0.5 m/s", "freeze", ":odd"])))
        if k % 13 == 6:
            msgs.append(Event(t=k * 0.1, kind="fault", id=rng.choice(ids), text="cleared"))
        n = len(ids)
        msgs.append(Truth(k=k, t=k * 0.05, ids=tuple(ids),
                          x=tuple(rng.uniform(-30, 30) for _ in ids),
                          y=tuple(rng.uniform(-30, 30) for _ in ids), z=(2.5,) * n,
                          yaw=tuple(rng.uniform(-3.2, 3.2) for _ in ids), vx=(0.0,) * n,
                          vy=(0.0,) * n, phase="swarming", alive=tuple(ids)))
        for msg in msgs:
            want = [(topic, compact.encode(obj).encode()) for topic, obj in plain.feed(msg)]
            got = fast.feed_encoded(msg)
            assert got == want, (k, type(msg).__name__)
            scenes.update(data for topic, data in got if topic == SCENE_TOPIC)
    assert len(scenes) >= 25  # every due frame's scene differs (positions move)
    assert any(b'"deletions":[{' in s for s in scenes)  # departures were drawn
    assert any(b"FAULT" in s for s in scenes)


@pytest.mark.parametrize("encoded", [False, True])
def test_links_are_the_neighbours_the_step_used_not_the_poses_it_just_received(
        encoded: bool) -> None:
    """A review: links/K drew the senders of the poses received in that one step (none in
    4 of 5 steps at 2 Hz exchange and 10 Hz control) while /order said 3 were used. A ref
    lists who its step used (``used``); links/K draws those."""
    import json

    feed = FoxgloveFeed(SETUP)
    ref = Ref(k=0, t=0.0, id=0, x=0.0, y=0.0, z=2.5, yaw=0.0, state="swarming", neighbours=3,
              input_age_s=0.3, invalid=0, used=(1, 2, 3))  # heard nothing new this step
    feed.feed(ref)
    truth = _truth(1, (0, 1, 2, 3))
    out = ({t: json.loads(d) for t, d in feed.feed_encoded(truth)} if encoded
           else dict(feed.feed(truth)))
    assert _links(out, 0) == [4.0, 8.0, 12.0]
    assert out[ORDER_TOPIC]["neighbours"]["0"] == 3


@pytest.mark.parametrize("encoded", [False, True])
def test_overlapping_faults_end_one_by_one_and_a_lost_uav_is_drawn_lost(encoded: bool) -> None:
    """A review: the end of any fault cleared all of the UAV's faults (gnss 6-10 s and wind
    7-17 s on UAV 1: green, 'swarming', from 10 s while the wind blew), the label named the
    fault's id, not its kind; and a crashed UAV, whose body falls for a while in the truth,
    was drawn 'swarming' with its last neighbours and counted alive in /order."""
    import json

    def frame(f: FoxgloveFeed, k: int, ids: tuple[int, ...]) -> dict:
        truth = _truth(k, ids)
        return ({t: json.loads(d) for t, d in f.feed_encoded(truth)} if encoded
                else dict(f.feed(truth)))

    def label(out: dict, i: int) -> str:
        [ent] = [e for e in out[SCENE_TOPIC]["entities"] if e["id"] == f"uav/{i}"]
        return ent["texts"][0]["text"]

    def fault(t: float, fid: int, phase: str, kind: str, target: int) -> Event:
        text = (f"fault {fid}: {kind} on agent {target}" if phase == "start"
                else f"end of fault {fid} ({kind})")
        return Event(t=t, kind="fault", id=target, text=text,
                     data={"fault": fid, "phase": phase, "kind": kind, "targets": [target]})

    feed = FoxgloveFeed(SETUP)
    ids = (0, 1, 2)
    feed.feed(fault(0.0, 0, "start", "gnss", 1))
    feed.feed(fault(0.0, 1, "start", "wind", 1))
    assert "FAULT gnss+wind" in label(frame(feed, 1, ids), 1)
    feed.feed(fault(0.1, 0, "end", "gnss", 1))
    out = frame(feed, 2, ids)
    assert label(out, 1) == "1 FAULT wind"  # the wind still blows (no ref: no state)
    feed.feed(fault(0.2, 1, "end", "wind", 1))
    assert label(frame(feed, 3, ids), 1) == "1"
    # agent 2 lost (a crash, which never ends): still in the truth while it falls, grey
    # (a review: red "lost FAULT crash", as the fault's colour won)
    feed.feed(Ref(k=3, t=0.3, id=2, x=0.0, y=0.0, z=2.5, yaw=0.0, state="swarming",
                  neighbours=2, input_age_s=0.1, invalid=0, used=(0, 1)))
    feed.feed(fault(0.35, 3, "start", "crash", 2))
    feed.feed(Event(t=0.35, kind="lost", id=2, text="agent 2 lost (crash fault 3)"))
    out = frame(feed, 4, ids)
    assert label(out, 2) == "2 lost (crash)" and _links(out, 2) == []
    [uav2] = [e for e in out[SCENE_TOPIC]["entities"] if e["id"] == "uav/2"]
    assert uav2["arrows"][0]["color"]["r"] == 0.25  # grey
    assert out[ORDER_TOPIC]["alive"] == 2 and "2" not in out[ORDER_TOPIC]["neighbours"]
    assert {"uav/2"} <= {e["id"] for e in out[SCENE_TOPIC]["entities"]}  # the body is there
    # a UAV the world asks nothing of (frozen: not in truth.alive) draws no stale links
    feed.feed(Ref(k=4, t=0.4, id=0, x=0.0, y=0.0, z=2.5, yaw=0.0, state="swarming",
                  neighbours=1, input_age_s=0.1, invalid=0, used=(1,)))
    asked = frame(feed, 5, ids)
    assert _links(asked, 0) == [4.0]
    frozen = _truth(6, ids)
    frozen = Truth(**{**{f: getattr(frozen, f) for f in ("k", "t", "ids", "x", "y", "z", "yaw",
                                                          "vx", "vy", "phase")}, "alive": (1, 2)})
    out = ({t: json.loads(d) for t, d in feed.feed_encoded(frozen)} if encoded
           else dict(feed.feed(frozen)))
    assert _links(out, 0) == []
    # every UAV frozen: truth.alive is empty, and nobody draws links (it read as everybody)
    feed.feed(Ref(k=6, t=0.6, id=0, x=0.0, y=0.0, z=2.5, yaw=0.0, state="swarming",
                  neighbours=1, input_age_s=0.1, invalid=0, used=(1,)))
    none = Truth(**{**{f: getattr(frozen, f) for f in ("ids", "x", "y", "z", "yaw", "vx", "vy",
                                                        "phase")}, "k": 7, "t": 0.7, "alive": ()})
    out = ({t: json.loads(d) for t, d in feed.feed_encoded(none)} if encoded
           else dict(feed.feed(none)))
    assert _links(out, 0) == []


def test_an_event_is_logged_at_its_own_frame_not_the_one_before(tmp_path) -> None:
    """A review: a fault at 6.0 s (frame 60) was logged at 5.9 s on the event channel and
    /events, as the world announces a frame's faults before that frame's truth moves the
    log's clock; replay put it at 6.0."""
    from mcap.reader import make_reader

    from emulator import inprocess

    path = tmp_path / "s.toml"
    path.write_text((ROOT / "scenarios/thesis_exchange.toml").read_text()
                    + '\n[[faults]]\nkind = "wind"\nat_s = 6.0\nduration_s = 2.0\ntarget = 1\n'
                    'velocity_mps = [1.0, 0.0]\n')
    inprocess.run(load(path, ["run.duration_s=5", "run.hover_s=5"]), tmp_path / "o", "ev",
                  figures=False)
    times: dict[str, list[float]] = {}
    with open(tmp_path / "o" / "run.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("/event") or channel.topic == EVENTS_TOPIC:
                obj = json.loads(message.data)
                if "fault" in (obj.get("kind"), obj.get("name", "").split("/")[0]):
                    times.setdefault(channel.topic, []).append(message.log_time / 1e9)
    assert sorted(times.values()) == [[6.0, 8.0], [6.0, 8.0]], times
    # and in file order: after frame 59's batches, so log times never go back
    with open(tmp_path / "o" / "run.mcap", "rb") as f:
        order = [m.log_time for _, _, m in make_reader(f).iter_messages(
            log_time_order=False)]
    assert len(order) > 500 and all(b >= a for a, b in zip(order, order[1:]))


def _frozen_run(frames: int, frame_s: float, freeze: range) -> list:
    """A lockstep run's messages in log order: 4 UAVs, each answering frame k with ref k
    (agent i hears everyone else but 3: counts 2, 2, 2, 3), agent 2 frozen over ``freeze``
    (not in those frames' alive, no ref), its freeze's start and end events."""
    msgs: list = []
    ids = (0, 1, 2, 3)
    for k in range(frames):
        t = round(k * frame_s, 9)
        if k == freeze.start:
            msgs.append(Event(t=t, kind="fault", id=2, text="fault 0: freeze",
                              data={"fault": 0, "phase": "start", "kind": "freeze"}))
        if k == freeze.stop:
            msgs.append(Event(t=t, kind="fault", id=2, text="end of fault 0 (freeze)",
                              data={"fault": 0, "phase": "end", "kind": "freeze"}))
        alive = tuple(i for i in ids if i != 2 or k not in freeze)
        msgs.append(Truth(k=k, t=t, ids=ids, x=tuple(4.0 * i for i in ids), y=(1.0,) * 4,
                          z=(2.5,) * 4, yaw=(0.1 * k,) * 4, vx=(0.0,) * 4, vy=(0.0,) * 4,
                          phase="swarming", alive=alive))
        for i in alive:
            used = tuple(j for j in ids if j != i)
            used = used if i == 3 else used[:2]
            msgs.append(Ref(k=k, t=t, id=i, x=0.0, y=0.0, z=2.5, yaw=0.0, state="swarming",
                            neighbours=len(used), input_age_s=frame_s, invalid=0, used=used))
    return msgs


def _label(out: dict, i: int) -> str:
    [ent] = [e for e in out[SCENE_TOPIC]["entities"] if e["id"] == f"uav/{i}"]
    return ent["texts"][0]["text"]


@pytest.mark.parametrize("encoded", [False, True])
def test_a_uav_asked_nothing_has_no_count_state_or_links_in_its_frames(encoded: bool) -> None:
    """A review: a frozen UAV (not in truth.alive) kept its last count in /order, and in
    its mean and minimum, for the 39 s of the freeze, while its links were blanked. Now
    the frames it is asked nothing in draw no answer for it, and after the freeze it is
    counted again from its first answer (frame k+1 draws its answer to frame k)."""
    feed = FoxgloveFeed(SETUP)
    orders: dict[int, dict] = {}
    scenes: dict[int, dict] = {}
    for msg in _frozen_run(40, 0.1, range(10, 25)):
        out = ({t: json.loads(d) for t, d in feed.feed_encoded(msg)} if encoded
               else dict(feed.feed(msg)))
        if isinstance(msg, Truth):
            orders[msg.k], scenes[msg.k] = out[ORDER_TOPIC], out
            _validate(ORDER_TOPIC, out[ORDER_TOPIC])
    assert orders[9]["neighbours"] == {"0": 2, "1": 2, "2": 2, "3": 3}
    assert orders[9]["neighbours_mean"] == 2.25 and orders[9]["neighbours_min"] == 2
    assert _label(scenes[9], 2) == "2 swarming"
    for k in range(10, 26):  # frozen over frames 10 .. 24; frame 25 has no answer of 24
        assert orders[k]["neighbours"] == {"0": 2, "1": 2, "3": 3}, k
        assert orders[k]["neighbours_mean"] == pytest.approx(7 / 3), k
        assert orders[k]["neighbours_min"] == 2 and orders[k]["alive"] == 4, k
        assert _links(scenes[k], 2) == [], k
        assert _label(scenes[k], 2) == ("2 FAULT freeze" if k < 25 else "2"), k
    assert orders[26]["neighbours"]["2"] == 2 and _label(scenes[26], 2) == "2 swarming"
    assert _links(scenes[26], 2) == [0.0, 4.0]


def test_a_feed_started_mid_run_draws_the_logs_frames_and_values() -> None:
    """A review: a bridge attached after a UAV froze never heard its answer and counted
    it 0 (the log: its stale 2), pulling the minimum and mean down for the rest of the
    run; and at frame_s = 0.05 it drew every other frame from its own first one, not the
    log's 10 Hz grid. A feed given the log as a bridge attached at frame 52 hears it (the
    standing freeze event, the answers to frame 52, then the run from frame 53, off the
    grid) now gives the log's messages frame for frame."""
    msgs = _frozen_run(120, 0.05, range(20, 200))
    whole = FoxgloveFeed(SETUP)
    logged: dict[float, list] = {}
    for msg in msgs:
        for topic, data in whole.feed_encoded(msg):
            if topic != EVENTS_TOPIC:
                logged.setdefault(msg.t, []).append((topic, data))
    start = next(n for n, m in enumerate(msgs) if isinstance(m, Truth) and m.k == 52)
    late = FoxgloveFeed(SETUP)
    [freeze] = [m for m in msgs if isinstance(m, Event)]
    late.feed(freeze)  # the world's standing event: frame 20's freeze
    served: dict[float, list] = {}
    # a bridge does not draw the first truth it hears (emulator.foxglove_bridge.LiveScene):
    # it hears the answers to it, then the frames after
    for msg in [m for m in msgs[start:] if not isinstance(m, Truth) or m.k > 52]:
        for topic, data in late.feed_encoded(msg):
            if topic != EVENTS_TOPIC:
                served.setdefault(msg.t, []).append((topic, data))
    # its first truth is frame 53 (2.65 s), off the 10 Hz grid: drawn from 2.7 s on
    assert min(served) == pytest.approx(2.7) and len(served) == 33  # 2.7 .. 5.9 s
    assert served == {t: v for t, v in logged.items() if t >= 2.7 - 1e-9}
    order = json.loads(dict(served[min(served)])[ORDER_TOPIC])
    assert order["neighbours"] == {"0": 2, "1": 2, "3": 3} and order["neighbours_min"] == 2


@pytest.mark.parametrize("encoded", [False, True])
def test_dead_cameras_and_a_partition_are_drawn(encoded: bool) -> None:
    """A review: a uvdar fault's dead cameras were drawn seeing (their fields of view as
    any live one's, the blind sector the healthy one), and a partition, a fault on the
    whole swarm whose event names no agent, was not drawn at all. A dead camera's field is
    now grey and the blind sectors are the live cameras'; every agent a partition lists
    carries it in its label, as the dashboard lists it on every row."""
    sc = load(ROOT / "scenarios" / "thesis_uvdar.toml")
    setup = SceneSetup.from_scenario(sc)
    assert setup.camera_names == ("left", "right")
    feed = FoxgloveFeed(setup)
    ids = (0, 1, 2, 3)

    def frame(k: int) -> dict:
        truth = _truth(k, ids)
        return ({t: json.loads(d) for t, d in feed.feed_encoded(truth)} if encoded
                else dict(feed.feed(truth)))

    def fov(out: dict, i: int) -> tuple[list[float], float]:
        """Each camera's wedge alpha, and the blind sectors' total width (deg)."""
        [ent] = [e for e in out[SCENE_TOPIC]["entities"] if e["id"] == f"fov/{i}"]
        wedges = [ln["color"]["a"] for ln in ent["lines"] if ln["thickness"] == 0.02]
        blind = [ln for ln in ent["lines"] if ln["thickness"] == 0.03]
        # (an arc's points: its centre, the arc from start to end, its centre)
        width = sum(sum((math.degrees(math.atan2(q["y"], q["x"]) - math.atan2(p["y"], p["x"]))
                         % 360) for p, q in zip(b["points"][1:-2], b["points"][2:-1]))
                    for b in blind)
        return wedges, width

    def event(fid: int, phase: str, kind: str, agent: int, **data: object) -> Event:
        return Event(t=0.1, kind="fault", id=agent, text=f"fault {fid}: {kind} {phase}",
                     data={"fault": fid, "phase": phase, "kind": kind, **data})

    before = frame(0)
    assert fov(before, 1) == fov(before, 0)
    healthy_wedges, healthy_blind = fov(before, 0)
    assert healthy_wedges == [0.7, 0.7] and 30 < healthy_blind < 50  # 40 deg behind
    feed.feed(event(0, "start", "uvdar", 1, targets=[1], params={"cameras": ["left"],
                                                                "blind": False}))
    feed.feed(event(1, "start", "uvdar", 2, targets=[2], params={"cameras": [],
                                                                "blind": False}))
    out = frame(1)
    assert fov(out, 0) == (healthy_wedges, healthy_blind)
    wedges, blind = fov(out, 1)
    assert wedges == [0.35, 0.7] and 170 < blind < 190  # the right camera's 180 deg alone
    wedges, blind = fov(out, 2)
    assert wedges == [0.35, 0.35] and blind == pytest.approx(360, abs=2)  # all: blind
    assert "FAULT uvdar" in _label(out, 1)
    feed.feed(event(0, "end", "uvdar", 1, targets=[1]))
    # a partition: one event for the whole swarm (id -1), its agents in its targets
    feed.feed(event(2, "start", "partition", -1, targets=[0, 1, 3],
                    params={"groups": [[0, 1], [3]]}))
    out = frame(2)
    assert fov(out, 1) == (healthy_wedges, healthy_blind)  # its fault ended
    assert [_label(out, i) for i in ids] == ["0 FAULT partition", "1 FAULT partition",
                                             "2 FAULT uvdar", "3 FAULT partition"]
    feed.feed(event(2, "end", "partition", -1, targets=[0, 1, 3]))
    out = frame(3)
    assert [_label(out, i) for i in ids] == ["0", "1", "2 FAULT uvdar", "3"]
