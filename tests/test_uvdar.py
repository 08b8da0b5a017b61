"""Tests of the UVDAR sensor model (world/uvdar.py; docs/reference.md section 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import world.uvdar as uv
from emulator.config import UvdarConfig
from emulator.errors import ConfigError
from world import uvdar_bench
from world.uvdar import (
    FrequencyClassifier,
    SensorInputError,
    UvdarSensor,
    camera_table,
    in_fov,
    pairs_within,
)

Z = 2.5  # flight height (m)


def make(n: int = 2, seed: int = 1, **cfg: object) -> UvdarSensor:
    return UvdarSensor(UvdarConfig(**cfg), list(range(n)), np.random.default_rng(seed))


def scene(*xy_yaw: tuple[float, float, float]) -> tuple[list[int], np.ndarray, np.ndarray]:
    """ids, xyz, yaw of UAVs given as (x, y, yaw_deg), all at flight height."""
    ids = list(range(len(xy_yaw)))
    xyz = np.array([[x, y, Z] for x, y, _ in xy_yaw], dtype=float)
    yaw = np.radians([a for _, _, a in xy_yaw])
    return ids, xyz, yaw


def det_key(d: uv.UvdarDetections) -> list[tuple[int, int, int]]:
    """(observer, true source, visible points) of each detection, in order."""
    return list(zip(d.observer.tolist(), d.source.tolist(), d.n_points.tolist(), strict=True))


def seen_by(out: dict[int, list[dict]], observer: int) -> list[int]:
    return sorted(d["id"] for d in out[observer])


# --- geometry -----------------------------------------------------------------------------

@pytest.mark.parametrize("cameras, visible", [("two_sided", False), ("three_sided", True)])
def test_neighbour_straight_behind(cameras: str, visible: bool) -> None:
    ids, xyz, yaw = scene((0, 0, 0), (-5, 0, 0))
    out = make(cameras=cameras).observe(0.0, ids, xyz, yaw)
    assert seen_by(out, 0) == ([1] if visible else [])


def test_blind_sector_of_two_cameras_is_160_to_200_deg() -> None:
    cams = camera_table("two_sided")
    az = np.radians([0, 90, 159, 161, 180, 199, 201, -90])
    assert in_fov(az, np.zeros_like(az), cams).tolist() == [True, True, True, False, False,
                                                             False, True, True]


def test_all_round_camera_sees_every_direction() -> None:
    az = np.radians(np.arange(-180.0, 181.0, 15.0))
    el = np.radians(np.linspace(-90.0, 90.0, len(az)))
    assert in_fov(az, el, camera_table([[0.0, 360.0, 180.0]])).all()


def test_front_neighbour_in_both_cameras_is_reported_once() -> None:
    cams = camera_table("two_sided")
    for c in cams:  # each front-facing camera on its own sees the centre
        assert in_fov(np.array(0.0), np.array(0.0), c[None, :])
    ids, xyz, yaw = scene((0, 0, 0), (5, 0, 0))
    out = make().observe(0.0, ids, xyz, yaw)
    assert len(out[0]) == 1 and out[0][0]["id"] == 1
    d = out[0][0]
    assert set(d) == {"id", "x", "y", "z", "cov", "n", "age"} and type(d["id"]) is int
    assert type(d["cov"]) is tuple and len(d["cov"]) == 9
    assert all(type(v) is float for v in (d["x"], d["y"], d["z"], *d["cov"], d["age"]))
    assert d["n"] >= 2 and d["age"] == 0.0  # ranged (two or more LEDs seen), fresh
    assert d["x"] == pytest.approx(5.0, abs=1.5) and abs(d["y"]) < 0.2


@pytest.mark.parametrize("distance, detected", [(15.0, True), (20.0, True), (21.0, False),
                                                (30.0, False)])
def test_useful_range_is_cut_by_marker_separation(distance: float, detected: bool) -> None:
    sensor = make()
    assert sensor.max_range_m == pytest.approx(0.35 / (4.5 * math.radians(0.22)))
    ids, xyz, yaw = scene((0, 0, 0), (distance, 0, 0))
    assert bool(sensor.measure(ids, xyz, yaw).source.size) is detected


def test_intensity_alone_would_not_cut_at_30_m() -> None:
    # the MRS intensity model tends to 1.34 * cos(theta): a LED facing the camera stays lit
    c0, c1, c2 = uv.INTENSITY_COEFS
    assert round(1.0 * (c0 + c1 / (30.0 + c2) ** 2)) > 0.1


def test_nothing_under_min_range() -> None:
    ids, xyz, yaw = scene((0, 0, 0), (1.0, 0, 0))
    assert make(pixel_noise_px=0.0).observe(0.0, ids, xyz, yaw)[0] == []
    ids, xyz, yaw = scene((0, 0, 0), (2.0, 0, 0))
    assert seen_by(make(pixel_noise_px=0.0).observe(0.0, ids, xyz, yaw), 0) == [1]


def test_nothing_under_min_range_even_as_one_point() -> None:
    """A review: a neighbour 1.07 m away seen as one point (no range to judge) was reported
    on its ray at the bearing-only range, 10.9 m. A one-point detection is cut by the
    UAV's distance; at 2 m it is made."""
    sensor = make(cameras=[[0.0, 2.0, 110.0]])  # a 2-degree camera: one point
    ids, xyz, yaw = scene((0, 0, 0), (1.07, 0, 45))
    assert sensor.measure(ids, xyz, yaw).source.size == 0
    ids, xyz, yaw = scene((0, 0, 0), (2.0, 0, 45))
    det = sensor.measure(ids, xyz, yaw)
    assert det.n_points.tolist() == [1] and det.source.tolist() == [1]


@pytest.mark.parametrize("key, value", [("min_range_m", 30.0), ("min_range_m", 20.3),
                                        ("rad_per_px", 0.1), ("baseline_m", 0.01)])
def test_a_sensor_that_could_detect_nothing_is_refused_at_load(key: str, value: float) -> None:
    """A review: `uvdar.min_range_m = 30` (the cameras resolve up to 20.3 m) flew a run
    blind with 0 detections, `fidelity ok`. Refused at load, naming the key and the
    bound."""
    from emulator.config import from_dict

    with pytest.raises(ConfigError, match=r"uvdar\.min_range_m: .* accepted: min_range_m < "):
        from_dict({"sensing": {"mode": "uvdar"}, "uvdar": {key: value}})
    from_dict({"sensing": {"mode": "uvdar"}, "uvdar": {"min_range_m": 20.2}})  # within
    from_dict({"uvdar": {key: value}})  # an exchange run has no cameras to judge


def test_output_frame_is_body_x_forward_y_left() -> None:
    # observer heading +y (90 deg); a neighbour 6 m north-west-ish is ahead-left
    ids, xyz, yaw = scene((0, 0, 90), (-3, 6, 0))
    (d,) = make(pixel_noise_px=0.0).observe(0.0, ids, xyz, yaw)[0]
    assert (d["x"], d["y"], d["z"]) == pytest.approx((6.0, 3.0, 0.0), abs=1e-9)


def test_neighbour_straight_overhead_is_not_seen_the_leds_face_outward() -> None:
    ids, xyz, yaw = scene((0, 0, 0), (0, 0, 0))
    xyz[1, 2] += 2.0
    assert len(make(cameras=[[0.0, 360.0, 180.0]]).measure(ids, xyz, yaw).source) == 0
    xyz[1, 0] += 1.5  # off to the side, its near tips face the camera
    assert len(make(cameras=[[0.0, 360.0, 180.0]]).measure(ids, xyz, yaw).source) == 2


# --- occlusion ----------------------------------------------------------------------------

def test_blocker_on_the_line_hides_target_and_moving_it_aside_reveals_it() -> None:
    ids, xyz, yaw = scene((0, 0, 0), (2.5, 0, 30), (5, 0, 0))
    sensor = make(3)
    assert seen_by(sensor.observe(0.0, ids, xyz, yaw), 0) == [1]
    xyz[1, 1] = 1.0  # 1 m aside
    assert seen_by(sensor.observe(0.1, ids, xyz, yaw), 0) == [1, 2]


@pytest.mark.parametrize("obstacle", [{"circle": [2.5, 0.0, 0.5]},
                                      {"polygon": [[2, -1], [3, -1], [3, 1], [2, 1]]},
                                      {"polygon": [[2, -1], [3, 0], [2, 1], [2.5, 0]]}])
def test_obstacle_hides_target(obstacle: dict) -> None:
    ids, xyz, yaw = scene((0, 0, 0), (5, 0, 0))
    sensor = UvdarSensor(UvdarConfig(), ids, np.random.default_rng(0), obstacles=[obstacle])
    assert sensor.observe(0.0, ids, xyz, yaw)[0] == []
    xyz[1, 1] = 3.0  # the line of sight now passes beside the obstacle
    assert seen_by(sensor.observe(0.1, ids, xyz, yaw), 0) == [1]


def test_windowed_blocker_search_equals_exhaustive_search(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)
    n = 60
    ids = list(range(n))
    xyz = np.column_stack([rng.uniform(0, 25, n), rng.uniform(0, 25, n),
                           rng.uniform(2.0, 3.0, n)])
    xyz[1] = xyz[0] + [0.3, 0.0, 0.0]  # one colliding couple: blocker overlaps the observer
    yaw = rng.uniform(-math.pi, math.pi, n)

    def exhaustive(self, po, pt, rel, tgt, w, seen):
        """Every ray against every other UAV body (the model's definition, no search)."""
        o, t = po[tgt], pt[tgt]
        c = xyz[None, None, :, :] - xyz[o][:, None, None, :]  # (T, 1, n, 3) from observer
        wx, wy, wz = w  # the rays camera -> tip, one array per axis
        ww = np.stack([wx, wy, np.broadcast_to(wz, wx.shape)], axis=2)[:, :, None, :]
        s = np.clip((c * ww).sum(-1) / (ww * ww).sum(-1), 0.0, 1.0)
        d2 = ((c - s[..., None] * ww) ** 2).sum(-1)  # (T, 4, n)
        others = (np.arange(n)[None, :] != o[:, None]) & (np.arange(n)[None, :] != t[:, None])
        return ((d2 < self.body_radius_m ** 2) & others[:, None, :]).any(-1)

    fast = make(n, seed=0).measure(ids, xyz, yaw)
    with monkeypatch.context() as mp:
        mp.setattr(UvdarSensor, "_occluded_by_bodies", exhaustive)
        slow = make(n, seed=0).measure(ids, xyz, yaw)
    none = UvdarSensor(UvdarConfig(), ids, np.random.default_rng(0), body_radius_m=0.0)
    unblocked = none.measure(ids, xyz, yaw)
    assert det_key(fast) == det_key(slow)
    assert np.array_equal(fast.xyz, slow.xyz)
    assert len(unblocked.source) > len(fast.source)  # occlusion did hide something here


def test_obstacle_search_equals_exhaustive_search(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(8)
    n = 40
    ids = list(range(n))
    xyz = np.column_stack([rng.uniform(0, 30, n), rng.uniform(0, 30, n), np.full(n, Z)])
    yaw = rng.uniform(-math.pi, math.pi, n)
    circles = [(10.0, 10.0, 1.0), (25.0, 20.0, 0.5)]
    polygons = [[[15, 3], [18, 3], [16, 6]], [[5, 20], [9, 20], [9, 21], [5, 21]],
                [[20, 8], [24, 8], [24, 12], [22, 9], [20, 12]]]  # the last is concave
    obstacles = [{"circle": list(c)} for c in circles] + [{"polygon": p} for p in polygons]

    def cross(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    def exhaustive(self, pos, to, rel_t, w, seen):
        """Every ray against every circle and every polygon edge."""
        occ = np.zeros(seen.shape, dtype=bool)
        o = pos[to, :2][:, None, :]  # (T, 1, 2)
        ww = w[..., :2]
        for cx, cy, r in circles:
            c = np.array([cx, cy]) - o
            s = np.clip((c * ww).sum(-1) / (ww * ww).sum(-1), 0.0, 1.0)
            occ |= ((c - s[..., None] * ww) ** 2).sum(-1) < r * r
        for poly in polygons:
            p = np.asarray(poly, dtype=float)
            for e1, e2 in zip(p, np.roll(p, -1, axis=0), strict=True):
                a, b = e1 - o, e2 - o
                occ |= ((cross(ww, a) * cross(ww, b) < 0)
                        & (cross(b - a, -a) * cross(b - a, ww - a) < 0))
        return occ

    fast = UvdarSensor(UvdarConfig(), ids, np.random.default_rng(0), obstacles=obstacles)
    a = fast.measure(ids, xyz, yaw)
    with monkeypatch.context() as mp:
        mp.setattr(UvdarSensor, "_occluded_by_obstacles", exhaustive)
        slow = UvdarSensor(UvdarConfig(), ids, np.random.default_rng(0), obstacles=obstacles)
        b = slow.measure(ids, xyz, yaw)
    c = UvdarSensor(UvdarConfig(), ids, np.random.default_rng(0)).measure(ids, xyz, yaw)
    assert det_key(a) == det_key(b)
    assert len(c.source) > len(a.source)  # the obstacles did hide something


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 40), st.floats(0.5, 30.0), st.integers(0, 2**32 - 1))
def test_pairs_within_equals_brute_force(n: int, radius: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-40, 40, (n, 3))
    i, j = pairs_within(xyz, radius)
    d = np.linalg.norm(xyz[:, None, :] - xyz[None, :, :], axis=2)
    bi, bj = np.nonzero((d <= radius) & ~np.eye(n, dtype=bool))
    assert i.tolist() == bi.tolist() and j.tolist() == bj.tolist()


# --- noise --------------------------------------------------------------------------------

def draws(distance: float, n: int = 2000, az_deg: float = 0.0):
    """n seeded measurements of one neighbour at ``distance`` and azimuth ``az_deg``."""
    a = math.radians(az_deg)
    ids, xyz, yaw = scene((0, 0, 0), (distance * math.cos(a), distance * math.sin(a), 40))
    sensor = make(seed=int(distance * 10))
    out = [sensor.measure(ids, xyz, yaw) for _ in range(n)]
    rows = [np.flatnonzero(o.observer == 0) for o in out]
    assert all(len(r) == 1 for r in rows)
    pts = np.array([o.xyz[r[0]] for o, r in zip(out, rows, strict=True)])
    cov = np.array([o.cov[r[0]] for o, r in zip(out, rows, strict=True)])
    m = {int(o.n_points[r[0]]) for o, r in zip(out, rows, strict=True)}
    assert len(m) == 1
    return sensor, pts, cov, m.pop()


@pytest.fixture(scope="module")
def noise_runs():
    return {d: draws(d) for d in (5.0, 10.0, 15.0)}


def test_range_std_matches_model_and_grows_with_d_squared(noise_runs) -> None:
    stds = {}
    for d, (sensor, pts, _, _) in noise_runs.items():
        model = d * d * sensor.sigma_theta_rad / sensor.cfg.baseline_m
        stds[d] = np.linalg.norm(pts, axis=1).std()
        assert stds[d] == pytest.approx(model, rel=0.2), d
    # docs/reference.md section 4: about 0.3 m at 5 m, 1.1 m at 10 m, 2.5 m at 15 m
    assert [round(stds[d], 1) for d in (5.0, 10.0, 15.0)] == pytest.approx([0.3, 1.1, 2.5],
                                                                            abs=0.15)
    assert stds[10.0] / stds[5.0] == pytest.approx(4.0, rel=0.2)
    assert stds[15.0] / stds[5.0] == pytest.approx(9.0, rel=0.2)


def test_bearing_std_matches_model(noise_runs) -> None:
    for d, (sensor, pts, _, m) in noise_runs.items():
        model = sensor.sigma_theta_rad / math.sqrt(m)
        assert np.arctan2(pts[:, 1], pts[:, 0]).std() == pytest.approx(model, rel=0.2), d
        elev = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
        assert elev.std() == pytest.approx(model, rel=0.2), d


@pytest.mark.parametrize("distance, az_deg", [(5.0, 30.0), (10.0, -50.0), (15.0, 120.0)])
def test_reported_covariance_matches_empirical(distance: float, az_deg: float) -> None:
    _, pts, cov, _ = draws(distance, az_deg=az_deg)
    emp = np.cov(pts.T)
    rep = cov.mean(axis=0)
    assert np.linalg.norm(emp - rep) / np.linalg.norm(rep) < 0.25
    # each principal axis of the reported covariance separately (radial, tangential, z)
    vals, vecs = np.linalg.eigh(rep)
    for k in range(3):
        v = vecs[:, k]
        assert v @ emp @ v == pytest.approx(vals[k], rel=0.25)


def test_single_point_detection_has_no_range() -> None:
    # a 2-degree camera sees only the middle one of the three lit arm tips
    ids, xyz, yaw = scene((0, 0, 0), (5, 0, 45))
    sensor = make(cameras=[[0.0, 2.0, 110.0]])
    det = sensor.measure(ids, xyz, yaw)
    assert det.n_points.tolist() == [1] and det.ranged.tolist() == [False]
    # on the ray at the bearing-only range, to the 1 mm grid of the published positions
    assert np.linalg.norm(det.xyz[0]) == pytest.approx(sensor.bearing_only_range_m, abs=1e-3)
    vals, vecs = np.linalg.eigh(det.cov[0])
    assert math.sqrt(vals[-1]) == pytest.approx(sensor.bearing_only_sigma_m)
    assert abs(vecs[:, -1] @ det.xyz[0]) / np.linalg.norm(det.xyz[0]) > 0.999  # along the ray
    assert math.sqrt(vals[0]) < 0.1


# --- identities ---------------------------------------------------------------------------

def test_classifier_bands_of_the_real_frequency_set() -> None:
    fc = FrequencyClassifier(uv.REAL_FREQUENCIES_HZ)
    got = fc.band([5.0, 5.3, 6.0, 8.0, 10.0, 15.0, 30.0, 2.0, 40.0]).tolist()
    assert got == [0, 0, 1, 2, 3, 4, 5, -1, -1]
    assert fc.target([5.0, 6.0, 8.0, 30.0]).tolist() == [0, 0, 1, 2]


def test_default_identities_are_distinct_and_true() -> None:
    for n in (3, 10, 100):
        sensor = make(n)
        assert [sensor.identity(k) for k in range(n)] == [(k, k) for k in range(n)]


def test_frequencies_sharing_a_band_give_the_same_id() -> None:
    cfg = UvdarConfig(frequencies_hz=[[5.0, 6.0], [5.2, 6.1], [15.0, 30.0]])
    ids, xyz, yaw = scene((5, 2, 0), (5, -2, 0), (0, 0, 0))
    sensor = UvdarSensor(cfg, ids, np.random.default_rng(0))
    assert sensor.identity(0) == sensor.identity(1) == (0, 0)
    out = sensor.observe(0.0, ids, xyz, yaw)
    assert seen_by(out, 2) == [0, 0]


def test_sides_in_bands_of_different_uavs_split_into_two_detections() -> None:
    cfg = UvdarConfig(frequencies_hz=[[5.0, 6.0], [8.0, 30.0], [15.0, 30.0]])
    sensor = UvdarSensor(cfg, [0, 1, 2], np.random.default_rng(0))
    assert sensor.identity(1) == (1, 2)
    ids, xyz, yaw = scene((0, 0, 0), (6, 0, 180), (-6, 0, 0))  # UAV 1 faces the observer
    out = sensor.observe(0.0, ids, xyz, yaw)
    assert seen_by(out, 0) == [1, 2]


def test_frequencies_for_too_few_uavs_is_an_error() -> None:
    with pytest.raises(ConfigError, match="frequencies_hz"):
        UvdarSensor(UvdarConfig(frequencies_hz=[[5.0, 6.0]]), [0, 1], np.random.default_rng(0))


def test_undecodable_side_is_ignored() -> None:
    # UAV 1's right LEDs blink at 50 Hz, outside the classifier's 3..36 Hz: only its
    # left points count, so seen from its left it is detected, from its right it is not
    cfg = UvdarConfig(frequencies_hz=[[5.0, 6.0], [8.0, 50.0]])
    sensor = UvdarSensor(cfg, [0, 1], np.random.default_rng(0))
    assert sensor.identity(1) == (1, -1)
    ids, xyz, yaw = scene((0, 0, 0), (6, 0, 90))  # UAV 1 shows its left side
    assert seen_by(sensor.observe(0.0, ids, xyz, yaw), 0) == [1]
    yaw[1] = math.radians(-90)  # now its right side
    assert seen_by(sensor.observe(0.1, ids, xyz, yaw), 0) == []


# --- determinism, inputs ------------------------------------------------------------------

def test_same_seed_same_detections_bit_for_bit() -> None:
    ids, xyz, yaw = uvdar_bench.grid_swarm(49)
    runs = []
    for seed in (3, 3, 4):
        sensor = make(49, seed=seed)
        runs.append([sensor.observe(0.1 * k, ids, xyz, yaw) for k in range(3)])
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_unknown_id_and_bad_shapes_are_rejected() -> None:
    sensor = make()
    with pytest.raises(SensorInputError, match="unknown agent id 7"):
        sensor.observe(0.0, [0, 7], np.zeros((2, 3)), np.zeros(2))
    with pytest.raises(SensorInputError, match="expected xyz"):
        sensor.observe(0.0, [0, 1], np.zeros((2, 2)), np.zeros(2))
    with pytest.raises(ConfigError, match="uvdar.cameras"):
        make(cameras="fisheye")


def test_zero_or_one_uav_gives_empty_entries() -> None:
    sensor = make(2)
    for _ in range(2):
        assert sensor.observe(0.0, [], np.zeros((0, 3)), np.zeros(0)) == {}
        assert sensor.observe(0.1, [1], np.array([[0.0, 0.0, Z]]), np.zeros(1)) == {1: []}


def test_blind_pairs_counts_neighbours_in_the_blind_sector() -> None:
    ids, xyz, yaw = scene((0, 0, 0), (5, 0, 0), (-5, 0, 0))
    # behind 0: UAV 2; behind 1: UAVs 0 and 2; 2 sees both ahead
    assert make(3).blind_pairs(ids, xyz, yaw, 12.0) == 3
    assert make(3, cameras="three_sided").blind_pairs(ids, xyz, yaw, 12.0) == 0
    assert make(3).blind_pairs(ids, xyz, yaw, 6.0) == 2


# --- filter emulation ---------------------------------------------------------------------

def test_filter_confirms_after_10_updates_and_coasts_5_s() -> None:
    sensor = make(filter=True)
    ids, xyz, yaw = scene((0, 0, 0), (5, 0, 0))
    t = 0.0
    for k in range(9):
        assert sensor.observe(t, ids, xyz, yaw)[0] == [], k
        t += 0.1
    (d,) = sensor.observe(t, ids, xyz, yaw)[0]  # 10th update
    last_t, last = t, d
    # the neighbour moves into the blind spot: the track coasts at its last world position
    xyz[1] = [0.0, -5.0, Z]
    yaw[0] = math.radians(90)  # (the observer turns left: the neighbour is now behind it)
    t += 0.1
    traces = []
    while t <= last_t + 5.0 + 1e-9:
        (c,) = sensor.observe(t, ids, xyz, yaw)[0]
        # the stale estimate stays put in the world, so it turns right in the body frame
        assert (c["x"], c["y"]) == pytest.approx((last["y"], -last["x"]), abs=1e-9)
        traces.append(np.trace(np.reshape(c["cov"], (3, 3))))
        t = round(t + 0.1, 10)
    assert traces[0] > np.trace(np.reshape(last["cov"], (3, 3)))
    assert np.all(np.diff(traces) > 0)
    assert sensor.observe(t, ids, xyz, yaw)[0] == []  # > 5 s: dropped


def test_dead_cameras_measure_nothing_so_the_tracker_coasts_and_confirms_again() -> None:
    """A review: a camera fault only hid the tracker's output, the tracker kept measuring
    through it, and its tracks came back confirmed the frame the fault ended. The dead
    cameras now see no point: the track coasts (reported with its age), is dropped past
    coast_s, and a neighbour seen again is confirmed anew (10 updates)."""
    sensor = make(filter=True)
    ids, xyz, yaw = scene((0, 0, 0), (5, 0, 180))  # face to face
    blind = {0: np.ones(len(sensor.cameras), dtype=bool)}
    t = 0.0
    for _ in range(10):
        out = sensor.observe_arrays(t, ids, xyz, yaw)
        t = round(t + 0.1, 10)
    assert out.observer.tolist() == [0, 1]  # confirmed, both ways
    ages = []
    for _ in range(20):  # 2 s blind: observer 0's track coasts, 1's goes on
        out = sensor.observe_arrays(t, ids, xyz, yaw, dead=blind)
        ages.append(out.age[out.observer == 0].tolist())
        assert out.age[out.observer == 1].tolist() == [0.0]
        t = round(t + 0.1, 10)
    assert ages[0] == [pytest.approx(0.1)] and ages[-1] == [pytest.approx(2.0)]
    for _ in range(40):  # 4 s more: past coast_s (5 s), the track is dropped
        out = sensor.observe_arrays(t, ids, xyz, yaw, dead=blind)
        t = round(t + 0.1, 10)
    assert 0 not in out.observer.tolist()
    first = None
    for k in range(12):  # seen again: confirmed at the 10th update, not at once
        out = sensor.observe_arrays(t, ids, xyz, yaw)
        if first is None and 0 in out.observer.tolist():
            first = k
            assert out.age[out.observer == 0].tolist() == [0.0]
        t = round(t + 0.1, 10)
    assert first == 9


def test_a_dead_camera_sees_no_point_and_counts_its_pairs_blind() -> None:
    """Straight ahead lies in the left and the right cameras' fields (two_sided): one dead,
    the other still sees it; the neighbour on the left (90 deg) only in the left one's."""
    sensor = make(3)
    ids, xyz, yaw = scene((0, 0, 0), (5, 0, 0), (0, 5, 0))
    left = {0: np.array([True, False])}  # two_sided: left, right
    assert det_key(sensor.measure(ids, xyz, yaw))[:2] == [(0, 1, 2), (0, 2, 2)]
    got = [(o, src) for o, src, _ in det_key(sensor.measure(ids, xyz, yaw, dead=left))]
    assert (0, 1) in got and (0, 2) not in got
    assert [(o, src) for o, src, _ in det_key(sensor.measure(ids, xyz, yaw))] != got
    both = {0: np.array([True, True])}
    assert [o for o, _, _ in det_key(sensor.measure(ids, xyz, yaw, dead=both))].count(0) == 0
    base = sensor.blind_pairs(ids, xyz, yaw, 12.0)
    assert sensor.blind_pairs(ids, xyz, yaw, 12.0, dead=left) == base + 1
    assert sensor.blind_pairs(ids, xyz, yaw, 12.0, dead=both) == base + 2


def test_filter_keeps_aliased_neighbours_as_two_tracks() -> None:
    cfg = UvdarConfig(filter=True, frequencies_hz=[[5.0, 6.0], [5.2, 6.1], [15.0, 30.0]])
    ids, xyz, yaw = scene((5, 2, 0), (5, -2, 0), (0, 0, 0))
    sensor = UvdarSensor(cfg, ids, np.random.default_rng(0))
    for k in range(10):
        out = sensor.observe(0.1 * k, ids, xyz, yaw)
    dets = out[2]
    assert [d["id"] for d in dets] == [0, 0]
    assert sorted(round(d["y"]) for d in dets) == [-2, 2]


def test_filter_off_reports_every_measurement() -> None:
    sensor = make()
    ids, xyz, yaw = scene((0, 0, 0), (5, 0, 0))
    assert seen_by(sensor.observe(0.0, ids, xyz, yaw), 0) == [1]


# ---------------------------------------------------------------- the wire form


def _dict_messages(det, ids, k, t):
    from emulator.protocol import Uvdar
    from world.detections import detections_by_observer

    d = detections_by_observer(det, ids)
    return {i: Uvdar(k=k, t=t, id=i, detections=tuple(d[i])).encode() for i in ids}


@pytest.mark.parametrize(("n", "spacing", "filt"), [(2, 50.0, False), (9, 3.0, False),
                                                   (40, 4.0, False), (40, 4.0, True)])
def test_packed_messages_are_the_dict_encodings_byte_for_byte(n: int, spacing: float,
                                                              filt: bool) -> None:
    # observers with no detection (2 UAVs 50 m apart), with fewer and more than 15 (a
    # msgpack fixarray and an array16), the tracker's coasted detections (age > 0)
    from emulator.protocol import Uvdar
    from world.uvdar_wire import packed_messages

    ids, xyz, yaw = uvdar_bench.grid_swarm(n, spacing_m=spacing, seed=3)
    sensor = UvdarSensor(UvdarConfig(filter=filt), ids, np.random.default_rng(5))
    sizes, ages = set(), 0
    for k in range(1, 12):
        xyz = xyz + 0.3 * np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(n)])
        det = sensor.observe_arrays(0.1 * k, ids, xyz, yaw)
        packed = packed_messages(det, ids, k, 0.1 * k)
        assert packed == _dict_messages(det, ids, k, 0.1 * k)
        for i in ids:
            sizes.add(len(Uvdar.decode(packed[i]).detections))
        ages += int(np.count_nonzero(det.age > 0))
    if n == 2:
        assert sizes == {0}
    else:
        assert max(sizes) > 0
    if n == 40 and not filt:
        assert max(sizes) >= 16 and min(sizes) < 16
    assert (ages > 0) is filt


def test_packed_messages_negative_zero_and_the_fallback() -> None:
    # -0.0 is packed as msgpack packs it; an id or n past 127 leaves it to the dicts
    from world.detections import UvdarDetections
    from world.uvdar_wire import packed_messages

    def det(ids, npts):
        m = len(ids)
        xyz = np.tile([-0.0, 1.5, 0.0], (m, 1))
        cov = np.tile(np.diag([0.01, -0.0, 1e300]), (m, 1, 1))
        return UvdarDetections(np.zeros(m, dtype=np.int64), np.array(ids), np.array(ids),
                               xyz, cov, np.array(npts), np.ones(m, bool), np.zeros(m))
    ok = det([1, 2, 127], [1, 4, 127])
    assert packed_messages(ok, [0, 9], 3, 0.5) == _dict_messages(ok, [0, 9], 3, 0.5)
    assert packed_messages(det([1, 128], [1, 2]), [0], 3, 0.5) is None
    assert packed_messages(det([1, 2], [1, 128]), [0], 3, 0.5) is None


def test_row_counts_of_arm_masks_with_and_without_popcount(monkeypatch: pytest.MonkeyPatch) -> None:
    """The (T, 4) arm-tip masks are counted per row by a popcount of their 4 bytes (numpy
    >= 2) or by count_nonzero: the same counts, and "any" the same rows, either way."""
    import world.uvdar as model

    rng = np.random.default_rng(5)
    mask = rng.random((257, 4)) < 0.4
    mask[:3] = [[True] * 4, [False] * 4, [True, False, False, True]]
    want = np.count_nonzero(mask, axis=1)
    for popcount in (model._POPCOUNT, None):
        monkeypatch.setattr(model, "_POPCOUNT", popcount)
        got = model._per_row(mask)
        assert got.dtype == np.int64 and np.array_equal(got, want)
        assert np.array_equal(model._per_row(mask[::2]), want[::2])  # a strided view
    assert np.array_equal(model._any_per_row(mask), mask.any(axis=1))
    assert np.array_equal(model._any_per_row(mask[1::3]), mask[1::3].any(axis=1))
    assert want[:3].tolist() == [4, 0, 2]


def test_inputs_checked_the_same_with_the_ids_remembered() -> None:
    """The sensor remembers the last ids' rows; what it accepts and refuses, and in which
    order it says so, is as without (found in review)."""
    s = make(3)
    xyz = np.array([[0.0, 0.0, 2.5], [-3.0, 0.0, 2.5], [4.0, 0.0, 2.5]])
    yaw = np.zeros(3)
    first = s.measure([0, 1, 2], xyz, yaw)  # remembered now
    assert s.blind_pairs([0, 1, 2], xyz, yaw, 5.0) == 2  # 1 behind 0, and 0 behind 2
    assert s.blind_pairs([0, 1, 2], xyz, yaw, 0.0) == 0
    assert s.blind_pairs([0, 1, 2], xyz, yaw, -5.0) == 0  # as pairs_within: none
    again = s.measure(iter([0, 1, 2]), xyz, yaw)  # an iterator is read once
    assert det_key(again) == det_key(first)
    with pytest.raises(SensorInputError, match=r"expected xyz \(3, 3\)"):
        s.measure([0, 0, 1], xyz[:2], yaw[:2])  # the shape is named before the duplicate
    with pytest.raises(SensorInputError, match=r"ids must be distinct, got \[0, 0, 1\]"):
        s.measure([0, 0, 1], xyz, yaw)
    with pytest.raises(SensorInputError, match="unknown agent id 7"):
        s.measure([0, 1, 7], xyz, yaw)
    assert det_key(s.measure([0, 1, 2], xyz, yaw)) == det_key(first)  # still the same rows
