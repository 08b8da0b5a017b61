"""Tests of emulator/metrics.py: order, steady state, settling time, groups, RunMetrics
(docs/reference.md section 5). Golden vectors: tests/data/metrics.json."""

from __future__ import annotations

import hashlib
import json
import math
import struct

import numpy as np
import pytest
from conftest import golden
from hypothesis import given, settings
from hypothesis import strategies as st

from emulator.metrics import (
    RunMetrics,
    TruthDigest,
    TruthFrame,
    groups,
    headings,
    metrics_from_frames,
    order_parameter,
    pairwise_distances,
    settling_time,
    steady_state,
    thesis_steady_state,
)

TOL = 1e-9
FRAME_S = 0.1  # 10 Hz truth frames


GOLDEN = golden("metrics.json")


# ---------------------------------------------------------------- golden vectors


@pytest.mark.parametrize("case", GOLDEN["order_cases"], ids=lambda c: str(c["headings"]))
def test_golden_order_parameter(case: dict) -> None:
    assert order_parameter(case["headings"]) == pytest.approx(case["psi"], abs=TOL)


@pytest.mark.parametrize("case", GOLDEN["series_cases"], ids=lambda c: c["kind"])
def test_golden_series(case: dict) -> None:
    psi = case["psi"]
    assert len(psi) == 241
    mu = steady_state(psi)
    assert mu == pytest.approx(case["mu"], abs=TOL)
    assert settling_time(psi, mu) == pytest.approx(case["settling_time_s"], abs=TOL)
    assert thesis_steady_state(psi) == pytest.approx(case["thesis_formula_value"], abs=TOL)


# ---------------------------------------------------------------- order parameter


@pytest.mark.parametrize(("headings", "psi"), [
    ([], 0.0),
    ([1.234], 1.0),
    ([0.0, math.pi / 2], math.sqrt(2.0) / 2),
    ([0.0, 2 * math.pi, -2 * math.pi], 1.0),
    ([0.0, 0.0, math.pi], 1.0 / 3.0),
])
def test_order_parameter_table(headings: list[float], psi: float) -> None:
    assert order_parameter(headings) == pytest.approx(psi, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(h=st.lists(st.floats(min_value=-10, max_value=10), min_size=1, max_size=20),
       shift=st.floats(min_value=-10, max_value=10))
def test_order_parameter_bounded_and_rotation_invariant(h: list[float], shift: float) -> None:
    psi = order_parameter(h)
    assert -1e-12 <= psi <= 1.0 + 1e-12
    assert order_parameter([a + shift for a in h]) == pytest.approx(psi, abs=1e-9)
    assert order_parameter([a + 2 * math.pi for a in h]) == pytest.approx(psi, abs=1e-9)


# ---------------------------------------------------------------- steady state, t*


def test_step_series_hand_computed() -> None:
    psi = [0.5] * 50 + [1.0] * 191
    mu = steady_state(psi)
    assert mu == 1.0
    assert settling_time(psi, mu) == 50.0
    assert thesis_steady_state(psi) == pytest.approx(101.0 / 100.0, abs=1e-12)
    # under 101 samples (100 s of swarming) the thesis's formula is not defined
    assert thesis_steady_state(psi[:100]) is None and steady_state(psi[:100]) > 0.5


def test_late_single_dip() -> None:
    psi = [1.0] * 241
    psi[230] = 0.5
    mu = steady_state(psi)
    assert mu == pytest.approx((99 * 1.0 + 0.5) / 100, abs=1e-12)
    # one dip below 0.95 mu resets the settling time to just after it
    assert settling_time(psi, mu) == 231.0
    # a dip before the window changes t* but not mu
    psi2 = [1.0] * 241
    psi2[100] = 0.5
    assert steady_state(psi2) == 1.0
    assert settling_time(psi2, 1.0) == 101.0


def test_dip_in_the_last_sample() -> None:
    psi = [1.0] * 240 + [0.0]
    mu = steady_state(psi)
    assert mu == pytest.approx(0.99, abs=1e-12)
    assert settling_time(psi, mu) == 241.0  # never settles: t* is the end


@pytest.mark.parametrize(("psi", "mu", "kwargs", "expected"), [
    ([1.0] * 10, 1.0, {}, 0.0),                          # all at or above: 0
    ([0.95, 1.0], 1.0, {}, 0.0),                         # exactly 0.95 mu counts as settled
    ([0.9, 1.0, 1.0], 1.0, {"dt_s": 0.5}, 0.5),          # sample k at k * dt_s
    ([0.8, 0.85, 1.0], 1.0, {"fraction": 0.8}, 0.0),
    ([0.8, 0.85, 1.0], 1.0, {"fraction": 0.9}, 2.0),
    ([], 0.0, {}, 0.0),
])
def test_settling_time_table(psi, mu, kwargs, expected) -> None:
    assert settling_time(psi, mu, **kwargs) == expected


def test_steady_state_window() -> None:
    assert steady_state([0.2, 0.4]) == pytest.approx(0.3, abs=1e-12)   # short: all samples
    assert steady_state([]) == 0.0
    assert steady_state([0.0] * 5 + [1.0] * 3, window=3) == 1.0
    assert steady_state(list(range(200))) == pytest.approx(149.5, abs=1e-12)  # 100..199
    # thesis formula: 101 samples / 100
    assert thesis_steady_state(list(range(200))) == pytest.approx(
        sum(range(99, 200)) / 100, abs=1e-12)


# ---------------------------------------------------------------- groups


@pytest.mark.parametrize(("xy", "link", "expected"), [
    (np.zeros((0, 2)), 10.8, 0),
    ([[0.0, 0.0]], 10.8, 1),
    ([[0.0, 0.0], [5.0, 0.0]], 10.8, 1),
    ([[0.0, 0.0], [11.0, 0.0]], 10.8, 2),
    ([[0.0, 0.0], [10.8, 0.0]], 10.8, 1),                          # exactly at range: linked
    ([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]], 10.8, 1),  # chain: transitive
    ([[0.0, 0.0], [6.0, 0.0], [100.0, 0.0], [100.0, 6.0]], 10.8, 2),
    ([[0.0, 0.0], [0.0, 50.0], [50.0, 0.0], [50.0, 50.0]], 10.8, 4),
    ([[0.0, 0.0], [3.0, 4.0], [0.0, 50.0]], 5.0, 2),
])
def test_groups_table(xy, link: float, expected: int) -> None:
    assert groups(xy, link) == expected


@settings(max_examples=100, deadline=None)
@given(pts=st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=1, max_size=12),
       seed=st.integers(0, 2**32 - 1))
def test_groups_bounds_and_permutation_invariance(pts, seed: int) -> None:
    xy = np.array(pts)
    g = groups(xy, 10.8)
    assert 1 <= g <= len(pts)
    perm = np.random.default_rng(seed).permutation(len(pts))
    assert groups(xy[perm], 10.8) == g
    assert groups(xy, 1e6) == 1


def test_pairwise_distances() -> None:
    d = pairwise_distances([[0.0, 0.0], [3.0, 4.0], [0.0, -1.0]])
    np.testing.assert_allclose(d, [[0, 5, 1], [5, 0, math.sqrt(34)], [1, math.sqrt(34), 0]],
                               atol=1e-12)


# ---------------------------------------------------------------- RunMetrics


def frame(k: int, yaw, xy=None, phase: str = "swarming", v=(0.0, 0.0)) -> TruthFrame:
    """A 10 Hz truth frame of len(yaw) UAVs; default positions 5 m apart on the x axis."""
    n = len(yaw)
    if xy is None:
        xy = [(5.0 * i, 0.0) for i in range(n)]
    return TruthFrame(k=k, t=k * FRAME_S, ids=tuple(range(n)),
                      x=tuple(float(p[0]) for p in xy), y=tuple(float(p[1]) for p in xy),
                      z=(2.5,) * n, yaw=tuple(float(a) for a in yaw),
                      vx=(v[0],) * n, vy=(v[1],) * n, phase=phase)


def psi_of_spread(theta: float) -> float:
    """psi of two headings theta apart."""
    return abs(math.cos(theta / 2.0))


def test_order_series_sampled_at_1hz_from_swarming_start() -> None:
    m = RunMetrics(link_range_m=10.8, collision_distance_m=0.5)
    for k in range(0, 100):                      # 10 s hover: not sampled
        m.add(frame(k, [0.0, math.pi], phase="hover"))
    for k in range(100, 151):                    # swarming 10.0 .. 15.0 s
        m.add(frame(k, [0.0, 0.01 * k]))
    times = [t for t, _ in m.order_series]
    assert times == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    for n, (_, psi) in enumerate(m.order_series):
        # sample n is the frame at 10 + n seconds
        assert psi == pytest.approx(psi_of_spread(0.01 * (100 + 10 * n)), abs=1e-12)
    r = m.result()
    assert r["swarming_start_s"] == pytest.approx(10.0, abs=1e-9)
    assert r["swarming_end_s"] == pytest.approx(15.0, abs=1e-9)
    assert r["truth_frames"] == 151
    assert r["order_final"] == pytest.approx(psi_of_spread(1.5), abs=1e-12)


def test_order_series_zero_order_hold_over_missing_frames() -> None:
    m = RunMetrics(link_range_m=10.8, collision_distance_m=0.5)
    aligned, opposite = [0.0, 0.0], [0.0, math.pi]
    for k in range(0, 141):
        if 120 <= k <= 133:        # frames 12.0 .. 13.3 s lost
            continue
        m.add(frame(k, aligned if k < 120 else opposite))
    psi = [p for _, p in m.order_series]
    assert [t for t, _ in m.order_series] == [float(n) for n in range(15)]
    # samples at 12 s and 13 s hold the last frame before them (11.9 s: aligned)
    assert psi[12] == pytest.approx(1.0, abs=1e-12)
    assert psi[13] == pytest.approx(1.0, abs=1e-12)
    assert psi[14] == pytest.approx(0.0, abs=1e-12)


def test_order_over_seconds_of_missing_frames_is_missing_not_held() -> None:
    """A review: a log that lost 39 s of frames held the last psi through the gap, and
    t* (inside the gap) read as the first sample after it. Samples more than HOLD_MAX_S
    after the last frame are None; t* is None when the crossing may be among them."""
    m = RunMetrics(link_range_m=10.8, collision_distance_m=0.5)
    aligned, opposite = [0.0, 0.0], [0.0, math.pi]
    for k in range(0, 601):  # swarming from 0 s: opposite until 30 s, aligned after
        if 200 <= k <= 399:  # frames 20.0 .. 39.9 s lost
            continue
        m.add(frame(k, opposite if k < 300 else aligned))
    psi = [p for _, p in m.order_series]
    assert len(psi) == 61 and psi[19] == pytest.approx(0.0, abs=1e-12)
    # 20 .. 22 s hold the frame at 19.9 s (0.1 .. 2.1 s older); 23 .. 39 s are missing
    assert psi[20] == psi[21] == psi[22] == pytest.approx(0.0, abs=1e-12)
    assert psi[23:40] == [None] * 17 and psi[40] == pytest.approx(1.0, abs=1e-12)
    r = m.result()
    assert r["settling_time_s"] is None  # it crossed at 30 s: in what the log lost
    assert r["order_steady_state"] == pytest.approx(21 / 44)  # over the 44 samples there are
    assert r["order_steady_state_thesis_formula"] is None
    assert json.loads(json.dumps(r["order_series"]))[23] == [23.0, None]  # null in JSON
    assert m.order.settling_time_s() is None
    # with the crossing before the gap, t* stands: every sample after it is known
    assert settling_time([0.0, 1.0, None, 1.0], 1.0) is None
    assert settling_time([0.0, None, 0.0, 1.0, 1.0], 1.0) == 3.0
    assert steady_state([None, None]) is None and steady_state([None, 0.5]) == 0.5


def test_order_series_full_run_reproduces_golden_step() -> None:
    # 240 s of swarming at 10 Hz after a 10 s hover; psi held constant within each second
    case = next(c for c in GOLDEN["series_cases"] if c["kind"] == "step")
    target = case["psi"]
    frames = [frame(k, [0.0, 0.0], phase="hover") for k in range(100)]
    for k in range(100, 100 + 2401):
        n = (k - 100) // 10
        frames.append(frame(k, [0.0, 2.0 * math.acos(target[n])]))
    r = metrics_from_frames(frames, link_range_m=10.8, collision_distance_m=0.5)
    series = r["order_series"]
    assert len(series) == 241
    np.testing.assert_allclose([p for _, p in series], target, atol=1e-12)
    assert r["order_steady_state"] == pytest.approx(case["mu"], abs=TOL)
    assert r["settling_time_s"] == pytest.approx(case["settling_time_s"], abs=TOL)
    assert r["order_steady_state_thesis_formula"] == pytest.approx(
        case["thesis_formula_value"], abs=TOL)


def test_collisions_count_pair_onsets() -> None:
    m = RunMetrics(link_range_m=10.8, collision_distance_m=1.0)
    # distance between the two UAVs frame by frame: two separate contacts
    for k, dist in enumerate([2.0, 0.5, 0.4, 0.8, 2.0, 1.0, 2.0, 0.9, 0.9, 3.0]):
        m.add(frame(k, [0.0, 0.0], xy=[(0.0, 0.0), (dist, 0.0)]))
    assert m.collisions == 2           # 1.0 exactly is not a collision


def test_collisions_count_each_pair() -> None:
    m = RunMetrics(link_range_m=10.8, collision_distance_m=1.0)
    far = [(0.0, 0.0), (5.0, 0.0), (10.0, 0.0)]
    m.add(frame(0, [0.0] * 3, xy=far))
    m.add(frame(1, [0.0] * 3, xy=[(0.0, 0.0), (0.5, 0.0), (1.0, 0.0)]))   # (0,1) and (1,2)
    m.add(frame(2, [0.0] * 3, xy=[(0.0, 0.0), (0.5, 0.0), (0.7, 0.0)]))   # + (0,2) new
    m.add(frame(3, [0.0] * 3, xy=far))
    assert m.collisions == 3


def test_collisions_counted_in_every_phase() -> None:
    m = RunMetrics(link_range_m=10.8, collision_distance_m=1.0)
    m.add(frame(0, [0.0, 0.0], xy=[(0.0, 0.0), (0.3, 0.0)], phase="takeoff"))
    m.add(frame(1, [0.0, 0.0], xy=[(0.0, 0.0), (5.0, 0.0)], phase="takeoff"))
    assert m.collisions == 1
    assert m.result()["min_distance_m"] is None   # no swarming frame


def test_min_distance_only_during_swarming() -> None:
    m = RunMetrics(link_range_m=10.8, collision_distance_m=0.5)
    m.add(frame(0, [0.0, 0.0], xy=[(0.0, 0.0), (0.2, 0.0)], phase="hover"))
    for k, dist in enumerate([4.0, 3.0, 5.0], start=1):
        m.add(frame(k, [0.0, 0.0], xy=[(0.0, 0.0), (0.0, dist)]))
    m.add(frame(4, [0.0, 0.0], xy=[(0.0, 0.0), (0.1, 0.0)], phase="landing"))
    r = m.result()
    assert r["min_distance_m"] == pytest.approx(3.0, abs=1e-12)
    assert r["collisions"] == 2


def test_min_distance_none_for_single_uav() -> None:
    r = metrics_from_frames([frame(k, [0.0]) for k in range(20)], 10.8, 0.5)
    assert r["min_distance_m"] is None
    assert r["order_steady_state"] == 1.0
    assert r["groups_final"] == 1


def test_result_groups_and_speed_from_last_swarming_frame() -> None:
    xy_split = [(0.0, 0.0), (6.0, 0.0), (100.0, 0.0), (106.0, 0.0)]
    frames = [frame(0, [0.0] * 4, v=(0.3, 0.4)),
              frame(1, [0.0] * 4, xy=xy_split, v=(0.6, 0.8)),
              frame(2, [0.0] * 4, phase="landing", v=(0.0, 0.0))]
    r = metrics_from_frames(frames, link_range_m=10.8, collision_distance_m=0.5)
    assert r["groups_final"] == 2
    assert r["flock_speed_mps"] == pytest.approx(1.0, abs=1e-12)


def test_a_swarm_with_nobody_left_has_no_order() -> None:
    """A review: every UAV lost before swarming, the swarming frames without a UAV made
    samples of psi 0: mu 0.0, "settled at 0 s". Frames without a UAV make no sample."""
    r = metrics_from_frames([frame(k, []) for k in range(50)], 10.8, 0.5)
    assert r["order_series"] == [] and r["order_steady_state"] is None
    assert r["settling_time_s"] is None and r["order_final"] is None
    # and the UAVs lost halfway: the series ends at the last frame with one
    frames = [frame(k, [0.0, 0.1]) for k in range(25)] + [frame(k, []) for k in range(25, 50)]
    r = metrics_from_frames(frames, 10.8, 0.5)
    assert len(r["order_series"]) == 3 and r["order_steady_state"] > 0.99


def test_empty_run() -> None:
    r = metrics_from_frames([], 10.8, 0.5)
    # nothing flew: no order, settling, groups or speed (they read 0.0, 0.0, 0 and 0.0)
    assert r["order_series"] == [] and r["order_steady_state"] is None
    assert r["settling_time_s"] is None and r["groups_final"] is None
    assert r["order_final"] is None and r["flock_speed_mps"] is None
    assert r["truth_frames"] == 0 and r["swarming_start_s"] is None
    assert r["truth_digest"] is None  # no frame: no claim (not sha256 of nothing)


# ---------------------------------------------------------------- truth digest


def _frames() -> list[TruthFrame]:
    return [frame(k, [0.1 * k, -0.2 * k, 0.3], xy=[(k, 0.0), (0.0, k), (k, k)])
            for k in range(30)]


def test_same_frames_same_digest() -> None:
    a = metrics_from_frames(_frames(), 10.8, 0.5)["truth_digest"]
    b = metrics_from_frames(_frames(), 10.8, 0.5)["truth_digest"]
    assert a == b
    # the documented layout (docs/decisions.md "truth_digest"): per frame, in order, int64
    # frame index, int64 ids, then float64 x, y, z, yaw, vx, vy (each over the UAVs)
    h = hashlib.sha256()
    for f in _frames():
        h.update(struct.pack("<q", f.k))
        h.update(struct.pack(f"<{len(f.ids)}q", *f.ids))
        for field in (f.x, f.y, f.z, f.yaw, f.vx, f.vy):
            h.update(struct.pack(f"<{len(field)}d", *field))
    assert a == h.hexdigest()


@pytest.mark.parametrize("field", ["x", "y", "z", "yaw", "vx", "vy"])
def test_perturbed_frame_changes_digest(field: str) -> None:
    ref = metrics_from_frames(_frames(), 10.8, 0.5)["truth_digest"]
    frames = _frames()
    f = frames[17]
    values = list(getattr(f, field))
    values[1] = float(np.nextafter(values[1], np.inf))   # one ulp
    setattr(f, field, tuple(values))
    assert metrics_from_frames(frames, 10.8, 0.5)["truth_digest"] != ref


def test_digest_depends_on_frame_index_ids_and_order() -> None:
    ref = metrics_from_frames(_frames(), 10.8, 0.5)["truth_digest"]
    frames = _frames()
    frames[3].k = 99
    assert metrics_from_frames(frames, 10.8, 0.5)["truth_digest"] != ref
    frames = _frames()
    frames[3].ids = (0, 1, 7)
    assert metrics_from_frames(frames, 10.8, 0.5)["truth_digest"] != ref
    frames = _frames()
    frames[3], frames[4] = frames[4], frames[3]
    assert metrics_from_frames(frames, 10.8, 0.5)["truth_digest"] != ref


def test_frames_missing_from_a_log_are_listed_as_gaps() -> None:
    m = RunMetrics(link_range_m=10.0, collision_distance_m=0.5)
    for k in (0, 1, 2, 5, 6, 9, 10):
        m.add(frame(k, (0.0, 0.1)))
    out = m.result()
    assert out["truth_frames"] == 7 and out["truth_gaps"] == [[3, 4], [7, 8]]
    whole = RunMetrics(link_range_m=10.0, collision_distance_m=0.5)
    for k in range(11):
        whole.add(frame(k, (0.0, 0.1)))
    assert whole.result()["truth_gaps"] == []


def _contacts_by_every_pair(ids, xy, limit):
    out = set()
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            if math.dist(xy[a], xy[b]) < limit:
                out.add(tuple(sorted((ids[a], ids[b]))))
    return out


def test_collisions_and_min_distance_equal_a_loop_over_every_pair() -> None:
    rng = np.random.default_rng(7)
    m = RunMetrics(link_range_m=10.8, collision_distance_m=1.0)
    contact: set = set()
    onsets, dmin = 0, math.inf
    for k in range(60):
        n = int(rng.integers(0, 9))
        ids = tuple(int(i) for i in rng.permutation(12)[:n])  # any order, ids not 0..n-1
        xy = [tuple(p) for p in rng.uniform(0.0, 3.0, (n, 2))]
        f = TruthFrame(k=k, t=k * FRAME_S, ids=ids, x=tuple(float(p[0]) for p in xy),
                       y=tuple(float(p[1]) for p in xy), z=(2.5,) * n, yaw=(0.0,) * n,
                       vx=(0.0,) * n, vy=(0.0,) * n, phase="swarming")
        m.add(f)
        now = _contacts_by_every_pair(ids, xy, 1.0)
        onsets += len(now - contact)
        contact = now
        if n >= 2:
            dmin = min(dmin, min(math.dist(xy[a], xy[b]) for a in range(n)
                                 for b in range(a + 1, n)))
    assert onsets > 20  # the case exercises many contacts
    assert m.collisions == onsets
    assert m.result()["min_distance_m"] == pytest.approx(dmin, abs=1e-12)


def test_no_truth_frame_gives_no_digest() -> None:
    """A run stopped before its first frame claims no ground truth: the digest of no
    frames (sha256 of nothing, e3b0c442...) would look like a run's."""
    m = RunMetrics(link_range_m=10.0, collision_distance_m=0.5)
    out = m.result()
    assert out["truth_frames"] == 0 and out["truth_digest"] is None
    m.add(frame(0, (0.0, 0.1)))
    digest = m.result()["truth_digest"]
    assert isinstance(digest, str) and len(digest) == 64 and not digest.startswith("e3b0c442")


def test_order_of_motion_is_over_the_directions_of_travel() -> None:
    """flocking.virtual_heading holds the body's yaw: the run's order is over where the
    UAVs move (their velocities), and says so (``order_heading``)."""
    def two(k: int, yaw: tuple[float, float], vel: tuple[tuple[float, float], ...]
            ) -> TruthFrame:
        f = frame(k, yaw)
        return TruthFrame(k=f.k, t=f.t, ids=f.ids, x=f.x, y=f.y, z=f.z, yaw=f.yaw,
                          vx=tuple(v[0] for v in vel), vy=tuple(v[1] for v in vel),
                          phase=f.phase)

    yaw_apart = (0.0, math.pi)  # bodies held facing away from each other
    parallel = ((0.3, 0.3), (0.2, 0.2))  # both moving at 45 degrees
    crossing = ((0.3, 0.0), (0.0, -0.3))  # 90 degrees apart
    for of_motion, expected in ((False, (0.0, 0.0)),
                                (True, (1.0, psi_of_spread(math.pi / 2)))):
        m = RunMetrics(link_range_m=9.0, collision_distance_m=1.0, duration_s=1.0,
                       order_of_motion=of_motion)
        for k in range(11):
            m.add(two(k, yaw_apart, parallel if k < 10 else crossing))
        r = m.result()
        assert r["order_heading"] == ("motion" if of_motion else "yaw")
        assert [p for _, p in r["order_series"]] == pytest.approx(list(expected), abs=1e-12)
    assert headings(two(0, yaw_apart, parallel), of_motion=True) == pytest.approx(
        [math.pi / 4, math.pi / 4])
    assert headings(two(0, yaw_apart, ((0.0, 0.0), (-1.0, 0.0))), of_motion=True) == \
        pytest.approx([0.0, math.pi])  # at rest: its yaw (0)
    assert headings(two(0, (0.5, 2.0), ((0.0, 0.04), (0.0, 0.05))), of_motion=True) == \
        pytest.approx([0.5, math.pi / 2])  # under AT_REST_MPS: the yaw; at it: the motion


def test_a_fault_entry_leaves_missing_order_samples_unjudged() -> None:
    """Missing samples (None, frames the log lost) neither count in a fault's means nor
    hold a recovery: psi 1.0 known at 33-35 s and 44-59 s, missing at 36-43 s."""
    from emulator.faultreport import fault_entries

    order = [(float(t), None if 36 <= t <= 43 else 1.0 if t < 20 or t >= 33 else 0.5)
             for t in range(0, 60)]
    events = [{"fault": 0, "phase": "start", "kind": "freeze", "targets": [1], "t": 20.0},
              {"fault": 0, "phase": "end", "kind": "freeze", "targets": [1], "t": 30.0}]
    (e,) = fault_entries(events, order, [], [], [], last_t=59.0)
    assert (e["order_before"], e["order_min"]) == (1.0, 0.5)
    # 10 s held from 33 s would cross the missing 36-43 s: the first hold is from 44 s
    assert e["recovered"] is True and e["recovery_s"] == 14.0
    assert e["order_after"] == 1.0  # over 50-60 s, all known
