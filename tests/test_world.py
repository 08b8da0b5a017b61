"""World model: placement, vehicle tracker, pymunk contacts, odometry noise."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emulator import config
from emulator.angles import wrap
from emulator.errors import ConfigError
from emulator.metrics import pairwise_distances
from world.model import WorldModel
from world.placement import default_spacing, place


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32), n=st.integers(2, 30), kind=st.sampled_from(["grid", "random"]))
def test_placement_respects_the_thesis_constraints(seed: int, n: int, kind: str) -> None:
    xy, headings = place(n, kind, 6.0, 10.8, np.random.default_rng(seed))
    d = pairwise_distances(xy)
    np.fill_diagonal(d, np.inf)
    assert d.min() > 6.0  # every initial distance above d_des
    assert (d.min(axis=1) <= 10.8).all()  # everyone has a neighbour within D_p
    assert headings.shape == (n,) and (np.abs(headings) <= math.pi).all()


def test_grid_spacing_default_and_bad_spacing() -> None:
    assert default_spacing(6.0, 10.8) == pytest.approx(0.5 * (6.0 + 10.8 / math.sqrt(2)))
    with pytest.raises(ConfigError, match="swarm.spacing_m"):
        place(4, "grid", 6.0, 10.8, np.random.default_rng(0), spacing_m=5.0)


def test_placement_is_seeded() -> None:
    a = place(4, "grid", 6.0, 10.8, np.random.default_rng(3))
    b = place(4, "grid", 6.0, 10.8, np.random.default_rng(3))
    c = place(4, "grid", 6.0, 10.8, np.random.default_rng(4))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[1], c[1])


def _model(**sets: str) -> WorldModel:
    overrides = [f"{k}={v}" for k, v in sets.items()]
    return WorldModel(config.load(None, overrides), np.random.SeedSequence(0))


def _fly(m: WorldModel, seconds: float, ref_fn) -> None:
    for _ in range(round(seconds / 0.01)):
        for i in m.alive_ids():
            m.set_reference(i, *ref_fn(m, i))
        m.step(0.01)


def test_tracker_flies_a_reference_u_ahead_at_about_u_mps() -> None:
    m = _model(**{"swarm.n": "1"})
    m.z[:] = 2.5
    u = 0.3
    _fly(m, 20.0, lambda m, i: (m.positions()[i, 0] + u, m.positions()[i, 1], 2.5, 0.0))
    speed = float(np.hypot(*m.velocities()[0]))
    assert speed == pytest.approx(u, rel=0.15)  # thesis: ~0.3 m/s forward flocking speed


@pytest.mark.parametrize("preset,vmax,amax,rate", [("slow", 2.0, 1.0, 0.5), ("medium", 5.0, 2.5, 1.0)])
def test_tracker_limits(preset: str, vmax: float, amax: float, rate: float) -> None:
    m = _model(**{"swarm.n": "1", "vehicle.constraints": f'"{preset}"', "vehicle.drag_per_s": "0"})
    m.z[:] = 2.5
    yaw0 = float(m.yaw[0])
    speeds, accels, prev = [], [], np.zeros(2)
    for _ in range(1000):
        p = m.positions()[0]
        m.set_reference(0, p[0] + 100.0, p[1], 2.5, yaw0 + math.pi / 2)
        m.step(0.01)
        v = m.velocities()[0]
        speeds.append(float(np.hypot(*v)))
        accels.append(float(np.hypot(*(v - prev))) / 0.01)
        prev = v
    assert max(speeds) <= vmax + 1e-6 and max(speeds) > 0.95 * vmax
    assert max(accels) <= amax * 1.001
    turned = abs(float(wrap(np.array(m.yaw[0] - yaw0))))
    assert turned == pytest.approx(math.pi / 2, abs=0.01)  # done in 10 s at <= rate
    m2 = _model(**{"swarm.n": "1", "vehicle.constraints": f'"{preset}"'})
    m2.z[:] = 2.5
    y0 = float(m2.yaw[0])
    for _ in range(100):  # 1 s
        m2.set_reference(0, *m2.positions()[0], 2.5, y0 + 3.0)
        m2.step(0.01)
    assert abs(float(wrap(np.array(m2.yaw[0] - y0)))) == pytest.approx(rate * 1.0, rel=0.02)


def test_bodies_collide_and_are_counted() -> None:
    m = _model(**{"swarm.n": "2"})
    m.z[:] = 2.5
    mid = m.positions().mean(axis=0)
    _fly(m, 10.0, lambda m, i: (mid[0], mid[1], 2.5, 0.0))
    d = float(np.hypot(*(m.positions()[0] - m.positions()[1])))
    assert m.contacts >= 1
    # in contact, and pymunk keeps them from passing through each other (the trackers
    # keep pushing, so the soft contact overlaps a few cm)
    assert 0.35 < d < 0.5


def test_a_uav_touching_an_obstacle_is_counted_apart_and_the_physics_is_the_same(
        monkeypatch) -> None:
    """A review: a UAV that scraped an obstacle for 3.8 s read `body_contacts 0`. Contacts
    with obstacles are counted apart (``obstacle_contacts``); counting them changes no
    body's path (the same positions as a model whose callback is never called)."""
    sets = {"swarm.n": "2", "world.obstacles": "[{circle=[0.0, 20.0, 1.0]}]"}
    m = _model(**sets)
    monkeypatch.setattr(WorldModel, "_on_obstacle_contact", lambda self, *a: None)
    plain = _model(**sets)
    for w in (m, plain):
        w.z[:] = 2.5
        _fly(w, 15.0, lambda w, i: (0.0, 20.0 if i == 0 else -20.0, 2.5, 0.0))
    assert m.obstacle_contacts >= 1 and m.contacts == 0
    assert plain.obstacle_contacts == 0
    assert np.array_equal(m.positions(), plain.positions())
    assert float(np.hypot(*(m.positions()[0] - (0.0, 20.0)))) >= 1.1  # held outside it (r 1 + 0.25)


def test_a_uav_cannot_start_inside_an_obstacle() -> None:
    from emulator.errors import ConfigError

    with pytest.raises(ConfigError, match=r"world\.obstacles\[1\]: UAV \d+ would start inside"):
        _model(**{"swarm.n": "4", "swarm.jitter_m": "0",
                  "world.obstacles": "[{circle=[50.0, 0.0, 1.0]}, "
                                     "{polygon=[[-99.0, -99.0], [99.0, -99.0], [99.0, 99.0]]}]"})


def test_a_start_within_a_body_radius_of_an_obstacle_overlaps_it() -> None:
    """Inside, or outside but nearer than the body's radius (a polygon's edge, a circle's
    rim): an overlap; farther: clear."""
    from emulator.scene import Obstacle
    from world.placement import starts_in_obstacles

    square = Obstacle.parse({"polygon": [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]})
    circle = Obstacle.parse({"circle": [10.0, 0.0, 1.0]})
    xy = np.array([[1.0, 1.0], [2.2, 1.0], [2.3, 1.0], [10.0, 1.2], [10.0, 1.3], [5.0, 5.0]])
    assert starts_in_obstacles(xy, [square, circle], 0.25) == [(0, 0), (1, 0), (3, 1)]


def test_grounded_uav_does_not_move_and_climbs_at_the_climb_rate() -> None:
    m = _model(**{"swarm.n": "1"})
    p0 = m.positions()[0].copy()
    _fly(m, 0.15, lambda m, i: (p0[0] + 5, p0[1], 2.5, 0.0))
    assert float(np.hypot(*(m.positions()[0] - p0))) == 0.0  # on the ground (z <= 0.2 m)
    _fly(m, 0.85, lambda m, i: (p0[0] + 5, p0[1], 2.5, 0.0))
    assert m.z[0] == pytest.approx(1.0, abs=0.02)  # 1 m/s climb
    moved = float(np.hypot(*(m.positions()[0] - p0)))
    assert 0.3 < moved < 0.5 * 2.5 * 0.8**2 + 0.01  # airborne from 0.2 s, a <= 2.5 m/s^2


def test_odometry_noise_matches_config() -> None:
    m = _model(**{"swarm.n": "1", "odometry.position_noise_m": "0.5",
                  "odometry.heading_noise_rad": "0.1"})
    samples = np.array([[o.x, o.y, o.yaw] for o in (m.odometry(0) for _ in range(4000))])
    p = m.positions()[0]
    assert np.std(samples[:, 0] - p[0]) == pytest.approx(0.5, rel=0.05)
    assert np.std(samples[:, 1] - p[1]) == pytest.approx(0.5, rel=0.05)
    assert np.std(wrap(samples[:, 2] - m.yaw[0])) == pytest.approx(0.1, rel=0.05)
    clean = _model(**{"swarm.n": "1"}).odometry(0)
    assert (clean.x, clean.y) == tuple(_model(**{"swarm.n": "1"}).positions()[0])


def test_removed_uav_leaves_the_world() -> None:
    m = _model()
    m.remove(2)
    assert m.alive_ids() == [0, 1, 3]
    assert len(m.space.bodies) == 3
    m.step(0.01)  # still steps


def test_obstacles_collide() -> None:
    """A UAV driven through a circular obstacle stops at its surface."""
    # (clear of the UAV's start at the origin: a start inside an obstacle is refused)
    m = _model(**{"swarm.n": "1", "world.obstacles": "[{circle=[10.0, 0.0, 1.0]}]"})
    m.bodies[0].position = (5.0, 0.0)
    m.z[:] = 2.5
    _fly(m, 15.0, lambda m, i: (15.0, 0.0, 2.5, 0.0))
    x, y = m.positions()[0]
    # stopped at the surface (1 m + 0.25 m body), not through it; the tracker keeps
    # pushing at full speed, so the soft contact overlaps about 0.1 m
    assert x < 10.0 and 1.25 - 0.15 <= math.hypot(x - 10.0, y) <= 1.25 + 0.05
    assert m.obstacle_contacts == 1 and m.contacts == 0
    assert float(np.hypot(*m.velocities()[0])) < 0.2


def _fly_on_odometry(m: WorldModel, seconds: float, ahead_mps: float) -> None:
    """An agent's loop at 10 Hz: read odometry, send a reference ``ahead_mps`` x 1 s ahead
    of where the odometry says it is (the flocking law's displacement form)."""
    for _ in range(round(seconds / 0.1)):
        for i in m.alive_ids():
            o = m.odometry(i)
            m.note_odometry(i, o)
            m.set_reference(i, o.x + ahead_mps, o.y, 2.5, 0.0)
        for _ in range(10):
            m.step(0.01)


def test_a_gnss_bias_shifts_the_frame_it_does_not_make_the_uav_drift() -> None:
    """Each UAV steers its *estimate* onto its reference: with a 3 m GNSS bias, holding
    where the odometry says it is keeps the body where it was (the bias does not become
    a 3 m-per-step drift), and a displacement ahead flies at the commanded speed."""
    m = _model(**{"swarm.n": "3", "odometry.position_bias_m": "3.0"})
    m.z[:] = 2.5
    assert np.abs(m.gnss_bias).max() > 1.0  # the bias is there
    start = m.positions().copy()
    _fly_on_odometry(m, 5.0, 0.0)
    assert np.abs(m.positions() - start).max() < 0.05
    _fly_on_odometry(m, 10.0, 0.3)
    moved = m.positions()[:, 0] - start[:, 0]
    assert np.allclose(moved, 0.3 * 10.0, atol=0.6)  # ~3 m in 10 s, not 10 x 3 m per step
    assert np.abs(m.positions()[:, 1] - start[:, 1]).max() < 0.05


def test_a_world_frame_reference_ignores_the_estimate_offset() -> None:
    m = _model(**{"swarm.n": "1", "odometry.position_bias_m": "3.0"})
    m.note_odometry(0, m.odometry(0))
    p = m.positions()[0]
    m.set_reference(0, float(p[0]), float(p[1]), 0.0, 0.0, world_frame=True)
    assert np.allclose(m.ref_xy[0], p)
    m.set_reference(0, float(p[0]), float(p[1]), 0.0, 0.0)
    assert np.allclose(m.ref_xy[0], p - m.gnss_bias[0])


def _state_digest(m: WorldModel, frames: int, rng: np.random.Generator, remove_at: int) -> str:
    """sha256 of the bodies' state, trackers' memory and odometry over ``frames`` frames of
    random references about the origin (contacts among the bodies and with an obstacle
    there; one UAV removed at ``remove_at``)."""
    import hashlib

    h = hashlib.sha256()
    for f in range(frames):
        if f % 5 == 0:
            for i in m.alive_ids():
                x, y = rng.normal(0.0, 1.5, 2)  # all about the obstacle: contacts
                m.set_reference(i, float(x), float(y), 2.0, float(rng.uniform(-3, 3)))
        if f == remove_at:
            m.remove(1)
        for _ in range(10):
            m.step(0.01)
        for i in m.alive_ids():
            o = m.odometry(i)
            m.note_odometry(i, o)
            h.update(np.array([o.x, o.y, o.yaw, o.vx, o.vy]).tobytes())
        for a in (m.positions(), m.velocities(), m.acc, m.yaw, m.z, m.est_err):
            h.update(a.tobytes())
    h.update(str(m.contacts).encode())
    return h.hexdigest()


@pytest.mark.parametrize("n", [3, 40])
def test_the_batched_body_state_is_the_per_body_state_bit_for_bit(n: int, monkeypatch) -> None:
    """The bodies read and written in one pymunk.batch call give the same run, to the bit,
    as pymunk's per-body accessors (the path taken when the batch API is missing or
    disagrees), with contacts, an obstacle, odometry noise and a UAV removed mid-run."""
    from world import model as world_model

    sets = {"swarm.n": str(n), "odometry.position_noise_m": "0.1",
            "world.obstacles": "[{circle=[0.0, 0.0, 0.5]}]"}
    fast = _model(**sets)
    assert fast._batch is not None  # the installed pymunk's batch API passed its check
    want = _state_digest(fast, 150, np.random.default_rng(5), remove_at=75)
    monkeypatch.setattr(world_model._BatchIO, "make", classmethod(lambda cls, *a: None))
    slow = _model(**sets)
    assert slow._batch is None
    assert _state_digest(slow, 150, np.random.default_rng(5), remove_at=75) == want
    assert fast.contacts > 0  # the digest covers contacts


def test_a_batch_api_that_disagrees_is_not_used(monkeypatch) -> None:
    """_BatchIO.make compares the batch API with the per-body accessors and refuses one
    whose order, positions or velocity writes differ (pymunk.batch is experimental)."""
    from world import model as world_model

    m = _model(**{"swarm.n": "5"})
    read = world_model._BatchIO.read

    def shuffled(self):
        rows, state = read(self)
        return rows, state[::-1].copy()

    monkeypatch.setattr(world_model._BatchIO, "read", shuffled)
    assert world_model._BatchIO.make(m.space, m.bodies) is None
    monkeypatch.setattr(world_model._BatchIO, "read", read)
    monkeypatch.setattr(world_model._BatchIO, "set_velocities", lambda self, vel: None)
    assert world_model._BatchIO.make(m.space, m.bodies) is None
    monkeypatch.undo()
    assert world_model._BatchIO.make(m.space, m.bodies) is not None


@pytest.mark.parametrize("n", [3, 16])
def test_a_small_swarm_is_stepped_on_floats_to_the_same_bits(n: int, monkeypatch) -> None:
    """Up to vehicle.SCALAR_MAX_N UAVs the tracker steps on Python floats: the same run,
    to the bit, as its numpy path, through take-off (grounded rows), contacts, an
    obstacle, odometry noise and a removal (before it, WorldModel._step_all, which steps
    the whole arrays; after it, the live rows)."""
    from world import vehicle

    calls = []
    scalar = vehicle._step_scalar
    monkeypatch.setattr(vehicle, "_step_scalar", lambda *a: calls.append(1) or scalar(*a))
    sets = {"swarm.n": str(n), "odometry.position_noise_m": "0.1",
            "world.obstacles": "[{circle=[0.0, 0.0, 0.5]}]"}
    floats = _model(**sets)
    want = _state_digest(floats, 150, np.random.default_rng(7), remove_at=75)
    assert len(calls) == 1500 and n <= vehicle.SCALAR_MAX_N  # every step took the float path
    monkeypatch.setattr(vehicle, "SCALAR_MAX_N", 0)
    arrays = _model(**sets)
    assert _state_digest(arrays, 150, np.random.default_rng(7), remove_at=75) == want
    assert len(calls) == 1500 and floats.contacts > 0


def test_the_tracker_float_path_is_its_numpy_path_on_any_state(monkeypatch) -> None:
    """Random states, limits and gains, with the jerk limit on and off, grounded rows,
    zero vectors and norms at their limits: the float path's outputs are the numpy
    path's, bit for bit."""
    from world import vehicle

    rng = np.random.default_rng(11)
    for trial in range(3000):
        n = int(rng.integers(1, vehicle.SCALAR_MAX_N + 1))
        lim = vehicle.TrackerLimits(
            max_speed_mps=float(rng.uniform(0.5, 5)), max_accel_mps2=float(rng.uniform(0.5, 5)),
            max_jerk_mps3=float(rng.choice([0.0, rng.uniform(1, 30)])),
            heading_rate_radps=float(rng.uniform(0.1, 3)), position_gain=float(rng.uniform(0.2, 2)),
            heading_gain=float(rng.uniform(0.5, 3)), drag_per_s=float(rng.uniform(0, 0.5)),
            velocity_time_constant_s=float(rng.uniform(0.2, 1)),
            climb_rate_mps=float(rng.uniform(0.2, 2)))
        scale = 10.0 ** rng.uniform(-3, 2)
        pos = rng.normal(0, 20, (n, 2))
        ref = pos + rng.normal(0, scale, (n, 2))
        vel = rng.normal(0, scale, (n, 2))
        acc = rng.normal(0, scale, (n, 2))
        if trial % 7 == 0:  # exact zeros and a norm right at the speed limit
            ref[0] = pos[0]
            vel[0] = acc[0] = 0.0
            ref[-1] = pos[-1] + (lim.max_speed_mps / lim.position_gain, 0.0)
        args = (pos, vel, acc, rng.uniform(-4, 4, n), rng.choice([0.0, 0.2, 0.2000001, 2.0], n),
                ref, rng.uniform(-4, 4, n), rng.uniform(0, 3, n),
                np.broadcast_to(rng.normal(0, 1, 2), (n, 2)) + rng.normal(0, 0.1, (n, 2)),
                float(rng.choice([0.01, 0.005, 0.1])))
        model = vehicle.TrackerModel(lim)
        got = model.step(*args)
        monkeypatch.setattr(vehicle, "SCALAR_MAX_N", 0)
        want = model.step(*args)
        monkeypatch.undo()
        for a, b in zip(got, want, strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape, trial
            assert a.tobytes() == b.tobytes(), trial


def test_the_world_tells_each_join_as_the_agent_joins_once_the_recorder_is_up() -> None:
    """world/server.py: an agent's "join" event goes out while the swarm gathers, once the
    roles that log it are up, not all N at frame 0 (where N events to N agents made the
    answers to frames 1-3 late). Each agent's is told once, at t = 0."""
    import threading
    import time

    from emulator.protocol import Event
    from world.server import WorldOptions, WorldServer

    sc = config.load(None, ["swarm.n=4"])
    stop = threading.Event()
    world = WorldServer(sc, WorldOptions(run_id="t", wait_roles=("recorder",)), stop)
    told: list[tuple[float, Event]] = []

    class Pub:
        def put(self, data: bytes) -> None:
            told.append((time.monotonic(), Event.decode(data)))

    world.pub = {"event": Pub()}
    waiter = threading.Thread(target=world._wait_for_swarm, daemon=True)
    waiter.start()
    world.barrier.add(0)
    time.sleep(0.3)
    assert told == []  # no recorder yet: a join told now would be missing from the log
    with world._lock:
        world.roles_alive.add("recorder")
    deadline = time.monotonic() + 5.0
    while not told and time.monotonic() < deadline:
        time.sleep(0.01)
    world.barrier.add(2)
    time.sleep(0.3)
    assert [(e.kind, e.id, e.t) for _, e in told] == [("join", 0, 0.0)]  # 2 waits for 1
    for agent in (3, 1):
        world.barrier.add(agent)
        time.sleep(0.2)
    waiter.join(5.0)
    assert not waiter.is_alive()
    assert [(e.kind, e.id, e.t) for _, e in told] == [("join", a, 0.0) for a in range(4)]
    world._tell_joins(world.model.ids)  # what the loop does at frame 0: none twice
    assert len(told) == 4


def test_a_join_query_whose_payload_is_not_text_is_refused_and_counted() -> None:
    """A review: b"\xff\xfe" on the join queryable raised in the world's callback (a
    traceback in world.log), the client got no reply and waited its timeout, and nothing
    counted it. Now: an error reply, one drop."""
    import threading

    from world.server import WorldOptions, WorldServer

    sc = config.load(None, ["swarm.n=2"])
    world = WorldServer(sc, WorldOptions(run_id="t"), threading.Event())

    class Query:
        replies: list[tuple[str, object]] = []

        class payload:  # noqa: N801
            @staticmethod
            def to_string() -> str:
                return b"\xff\xfe".decode("utf-8", errors="strict")

        def reply_err(self, data: bytes) -> None:
            self.replies.append(("err", data))

        def reply(self, key: str, data: bytes) -> None:
            self.replies.append(("ok", data))

    q = Query()
    world._on_join(q)  # type: ignore[arg-type]
    assert [kind for kind, _ in q.replies] == ["err"]
    assert world.drops.total == 1


def test_run_connect_gives_up_on_an_outside_router_after_run_connect_timeout_s(
        tmp_path) -> None:
    """A review: `swarmemu run --connect` waited 20 s for a router that is not there,
    whatever run.connect_timeout_s said (0, 1 or 10). It now waits that long: with 1 s it
    has given up well before 20 s (the subprocess's own limit here)."""
    import subprocess

    from conftest import ROOT, swarmemu_cmd

    out = subprocess.run(swarmemu_cmd("run", "scenarios/thesis_exchange.toml", "--connect",
                                      "tcp/127.0.0.1:1", "--set", "run.connect_timeout_s=1",
                                      "--out", str(tmp_path / "o"), "--no-dashboard"),
                         cwd=ROOT, capture_output=True, text=True, timeout=15)
    assert out.returncode == 2, out.stderr[-500:]
    assert "no Zenoh router answered at tcp/127.0.0.1:1" in out.stderr


def test_a_concave_obstacle_collides_as_drawn_not_as_its_hull() -> None:
    """A review found concave polygons accepted (and the UVDAR model and netem's line of
    sight take them as given), while pymunk.Poly collides as the points' convex hull: a
    UAV could not fly into a U-shaped obstacle's notch its sensors saw as open. A concave
    obstacle is now its edges: the UAV reaches the notch's end wall."""
    # a U open to -x: arms y in [-3, -2] and [2, 3], the base x in [9, 10]; notch x < 9
    u = "[[0.0, -3.0], [10.0, -3.0], [10.0, 3.0], [0.0, 3.0], [0.0, 2.0], [9.0, 2.0], " \
        "[9.0, -2.0], [0.0, -2.0]]"
    m = _model(**{"swarm.n": "1", "world.obstacles": f"[{{polygon={u}}}]"})
    m.bodies[0].position = (-5.0, 0.0)
    m.z[:] = 2.5
    _fly(m, 25.0, lambda m, i: (12.0, 0.0, 2.5, 0.0))
    x, y = m.positions()[0]
    assert 8.5 < x < 9.0 and abs(y) < 0.2, (x, y)  # at the base, inside the notch
    assert m.obstacle_contacts >= 1


def test_a_polygon_whose_edges_cross_is_refused_and_a_bad_point_named() -> None:
    from emulator.errors import ConfigError
    from emulator.scene import Obstacle

    with pytest.raises(ConfigError, match=r"world\.obstacles\[0\]\.polygon: edges 0 and 2 "
                                          r"cross or touch"):
        Obstacle.parse({"polygon": [[0, 0], [1, 1], [1, 0], [0, 1]]})
    with pytest.raises(ConfigError, match=r"polygon\[2\]: expected a point \[x, y\] of two "
                                          r"finite numbers, got \[1, 'a'\]"):
        Obstacle.parse({"polygon": [[0, 0], [1, 0], [1, "a"]]})
    with pytest.raises(ConfigError, match=r"it has no area"):
        Obstacle.parse({"polygon": [[0, 0], [1, 0], [2, 0]]})
    assert not Obstacle.parse({"polygon": [[0, 0], [2, 0], [2, 2], [1, 1], [0, 2]]}).convex
    assert Obstacle.parse({"polygon": [[0, 0], [2, 0], [2, 2], [0, 2]]}).convex
