"""The agent stack without I/O: mission, 5 Hz control, pose broadcast, staleness, bad input."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies

from agent.stack import AgentStack
from emulator import config
from emulator.protocol import Odom, Pose


def _odom(k: int, mission: str, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> Odom:
    return Odom(k=k, t=k * 0.1, id=0, x=x, y=y, z=2.5, yaw=yaw, vx=0, vy=0, mission=mission,
                rx=True, uvdar=False)


def _pose(src: int, t: float, x: float, y: float) -> bytes:
    return Pose(src=src, seq=0, t=t, x=x, y=y, z=2.5, yaw=0.0).encode()


def test_mission_states_and_hold() -> None:
    st = AgentStack(0, config.load(None))
    ref = tx = st.step(_odom(0, "none"))
    assert ref.state == "idle" and tx.payloads == ()
    ref = tx = st.step(_odom(1, "takeoff", x=1.0, y=2.0, yaw=0.5))
    assert ref.state == "hover" and (ref.x, ref.y, ref.z, ref.yaw) == (1.0, 2.0, 2.5, 0.5)
    ref = st.step(_odom(2, "start", x=1.0, y=2.0, yaw=0.5))
    assert ref.state == "swarming"
    assert ref.x == pytest.approx(1.0 + 0.3 * 0.8775825618903728)  # u = B_s along yaw 0.5
    ref = st.step(_odom(4, "stop", x=3.0, y=2.0))
    assert ref.state == "stopped" and (ref.x, ref.y) == (3.0, 2.0)


def test_control_runs_at_5_hz_and_broadcasts_on_control_steps() -> None:
    st = AgentStack(0, config.load(None))
    st.step(_odom(0, "takeoff"))
    refs, sent = [], []
    for k in range(1, 11):
        ref = tx = st.step(_odom(k, "start", x=0.01 * k))
        refs.append(ref.x)
        sent.append(len(tx.payloads))
    assert sent == [0, 1] * 5  # every other 0.1 s frame: 5 Hz
    assert refs[1] != refs[0] and refs[2] == refs[1]  # reference held between control steps
    assert Pose.decode(st.step(_odom(12, "start")).payloads[0]).src == 0


def test_neighbour_attracts_and_goes_stale_after_2_s() -> None:
    st = AgentStack(0, config.load(None))
    st.step(_odom(0, "takeoff"))
    st.step(_odom(1, "start"))
    ref = st.step(_odom(2, "start"), rx=(_pose(1, 0.2, 0.0, 8.0),))  # 8 m to the left
    assert ref.neighbours == 1
    assert ref.yaw > 0  # turns toward attraction (code's bearing sign)
    ref = st.step(_odom(22, "start"))  # 2.0 s later: still fresh (> 2 s drops)
    assert ref.neighbours == 1
    ref = st.step(_odom(24, "start"))
    assert ref.neighbours == 0 and ref.input_age_s == -1.0


def test_bad_payloads_are_counted_not_fatal() -> None:
    st = AgentStack(0, config.load(None))
    st.step(_odom(0, "takeoff"))
    ref = st.step(_odom(2, "start"), rx=(b"\x00garbage", _pose(1, 0.2, 0.0, 8.0)[:-3]))
    assert ref.invalid == 2 and ref.neighbours == 0
    assert st.drops.by_source == {"rx": 2}


def test_own_and_older_poses_are_ignored() -> None:
    st = AgentStack(0, config.load(None))
    st.receive(1.0, (_pose(0, 1.0, 5.0, 5.0), _pose(1, 1.0, 7.0, 0.0), _pose(1, 0.5, 99.0, 0.0)))
    assert list(st.neighbours) == [1] and st.neighbours[1].pose.x == 7.0


def _reference_table(events: list[tuple[float, int, float]], stale_s: float, t_end: float
                     ) -> dict[int, tuple[float, float]]:
    """The neighbour table by the plain rules (keep the newest pose of each source, drop
    one heard more than stale_s ago), scanning everything: src -> (pose t, received t)."""
    table: dict[int, tuple[float, float]] = {}
    for t, src, pose_t in events:
        for s in [s for s, (_, r) in table.items() if t - r > stale_s]:
            del table[s]
        old = table.get(src)
        if old is None or pose_t >= old[0]:
            table[src] = (pose_t, t)
    return {s: v for s, v in table.items() if t_end - v[1] <= stale_s}


@settings(max_examples=200, deadline=None)
@given(strategies.lists(strategies.tuples(strategies.integers(0, 60), strategies.integers(1, 6),
                                          strategies.integers(-30, 30)), max_size=40),
       strategies.booleans())
def test_the_table_in_arrival_order_expires_and_ages_as_a_full_scan(
        arrivals: list[tuple[int, int, int]], back_in_time: bool) -> None:
    """The table kept in arrival order (stale ones a prefix, the newest last) gives the
    same entries, smallest input age and oldest pose age as scanning every entry; also
    when a caller steps back in time, which turns the ordered short cuts off."""
    sc = config.load(None)
    stale = sc.flocking.stale_s
    stack = AgentStack(0, sc)
    frames = sorted(arrivals) if not back_in_time else arrivals
    events = []
    for k, src, dt in frames:
        t = k * 0.1
        pose_t = max(0.0, t + dt * 0.01)
        stack._expire(t)
        stack.receive(t, (_pose(src, pose_t, float(src), 0.0),))
        events.append((t, src, pose_t))
    t_end = (max((k for k, _, _ in frames), default=0) + 25) * 0.1
    edges = [t + stale for t, _, _ in events[-3:]]  # on the boundary: kept (> stale drops)
    for t_check in sorted({*edges, t_end - 2.4, t_end}):
        stack._expire(t_check)
        want = _reference_table(events, stale, t_check)
        assert {s: (nb.pose.t, nb.received_t) for s, nb in stack.neighbours.items()} == want
        ages = [t_check - nb.received_t for nb in stack.neighbours.values()]
        assert stack.sensing.input_age_min(stack, t_check) == (min(ages) if ages else -1.0)
        oldest = [t_check - nb.pose.t for nb in stack.neighbours.values()]
        assert stack.sensing.input_age_max(stack, t_check) == (
            max(0.0, max(oldest)) if oldest else -1.0)
    if not back_in_time:
        assert stack._arrival_order
        received = [nb.received_t for nb in stack.neighbours.values()]
        assert received == sorted(received)


def test_uvdar_neighbour_out_of_sight_is_held_for_stale_s_then_dropped() -> None:
    """docs/reference.md 1.8: a UVDAR neighbour not detected again is kept at its last
    detection until ``flocking.stale_s`` (2 s) has passed, then dropped; one that is seen
    again is replaced. (It used to vanish at the next 10 Hz message.)"""
    from emulator.protocol import Uvdar

    sc = config.load(None, ["sensing.mode=uvdar", "flocking.d_des_m=5.0"])
    stack = AgentStack(0, sc)

    def det(ident: int, x: float) -> dict:
        return {"id": ident, "x": x, "y": 0.0, "z": 0.0,
                "cov": (0.1, 0, 0, 0, 0.1, 0, 0, 0, 0.1), "n": 3, "age": 0.0}

    used, age_max = [], []
    for k in range(40):
        t = round(k * 0.1, 6)
        # UAV 1 seen until t = 0.3 s, then in the blind spot; UAV 2 always seen
        dets = (det(1, 7.0), det(2, -6.0 - 0.01 * k)) if k < 4 else (det(2, -6.0 - 0.01 * k),)
        odom = Odom(k=k, t=t, id=0, x=0.0, y=0.0, z=2.5, yaw=0.0, vx=0.0, vy=0.0,
                    mission="start", rx=False, uvdar=True)
        ref = stack.step(odom, (), Uvdar(k=k, t=t, id=0, detections=dets))
        if k % 2 == 0:  # control steps at 5 Hz
            used.append((t, ref.neighbours))
            age_max.append((t, ref.input_age_max_s))
    assert [n for t, n in used if t <= 2.3] == [2] * 12  # 0.3 s + 2 s: still held
    assert [n for t, n in used if t >= 2.4] == [1] * 8  # then dropped
    assert dict(age_max)[2.2] == pytest.approx(1.9)  # the held one is the oldest input
    assert dict(age_max)[2.4] == 0.0
    assert set(stack.held_detections) == {2}
    assert stack.held_detections[2][1][0]["x"] == pytest.approx(-6.39)  # replaced each time
