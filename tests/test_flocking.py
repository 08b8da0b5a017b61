"""Tests of agent/flocking.py: the thesis's flocking law (docs/reference.md section 1).

Golden vectors come from an independent implementation (tests/data/flocking_law.json,
provenance in tests/data/README.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import golden
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from agent.flocking import (
    FlockingParams,
    flocking_step,
    lj_magnitude,
    proximal_vector,
    quaternion_yaw,
    range_bearing_body,
    range_bearing_exchange,
    slerp,
    smooth_heading,
    virtual_heading_step,
    wrap,
    yaw_quaternion,
)

TOL = 1e-9
TABLE2 = FlockingParams()  # thesis Table 2 defaults


GOLDEN = golden("flocking_law.json")
CASES = GOLDEN["cases"]


def angle_diff(a: float, b: float) -> float:
    """|a - b| modulo 2 pi, in [0, pi]."""
    return abs(math.remainder(a - b, 2.0 * math.pi))


def params_for(form: str) -> FlockingParams:
    return FlockingParams(**GOLDEN["params"], smoothing=form)


# ---------------------------------------------------------------- golden vectors


def test_golden_file_has_24_cases_and_table2_params() -> None:
    assert len(CASES) == 24
    p = GOLDEN["params"]
    assert (p["d_des_m"], p["eps"], p["alpha"], p["lambda_"]) == (6.0, 6.0, 2.0, 1.8)
    assert (p["k1"], p["k2"], p["bias_speed"], p["gamma"], p["height_m"]) == (
        0.5, 0.2, 0.3, 0.95, 2.5)
    # the project's defaults are the golden parameters
    assert params_for("thesis") == TABLE2


@pytest.mark.parametrize("case", CASES, ids=[f"case{i:02d}" for i in range(len(CASES))])
def test_golden_range_bearing(case: dict) -> None:
    inp, exp = case["input"], case["expected"]
    d, phi = range_bearing_exchange(inp["position"], inp["eta_p"], inp["neighbours_world"])
    assert d.shape == phi.shape == (len(exp["neighbours"]),)
    for i, nb in enumerate(exp["neighbours"]):
        assert d[i] == pytest.approx(nb["range_m"], abs=TOL)
        assert angle_diff(phi[i], nb["bearing_rad"]) <= TOL
        assert -math.pi <= phi[i] < math.pi


@pytest.mark.parametrize("form", ["thesis", "code"])
@pytest.mark.parametrize("case", CASES, ids=[f"case{i:02d}" for i in range(len(CASES))])
def test_golden_flocking_step(case: dict, form: str) -> None:
    inp, exp = case["input"], case["expected"]
    x, y = inp["position"]
    d, phi = range_bearing_exchange(inp["position"], inp["eta_p"], inp["neighbours_world"])
    out = flocking_step(params_for(form), x, y, inp["eta_p"], inp["eta_s_prev"], d, phi)

    assert out.used.tolist() == [nb["used"] for nb in exp["neighbours"]]
    np.testing.assert_allclose(out.force, [nb["force"] for nb in exp["neighbours"]],
                               rtol=0, atol=TOL)
    for name in ("f_x", "f_y", "u", "v", "x_d", "y_d", "z_d"):
        assert getattr(out, name) == pytest.approx(exp[name], abs=TOL), name
    assert angle_diff(out.eta_s, exp["eta_s"][form]) <= TOL
    assert angle_diff(out.eta_d, exp["eta_d"][form]) <= TOL
    assert -math.pi <= out.eta_d < math.pi


@pytest.mark.parametrize("row", GOLDEN["lj_table"], ids=lambda r: f"d={r['d_m']}")
def test_golden_lj_table(row: dict) -> None:
    p = GOLDEN["params"]
    got = float(lj_magnitude(row["d_m"], p["d_des_m"], p["eps"], p["alpha"]))
    assert got == pytest.approx(row["p"], abs=TOL)


def test_golden_smoothing_forms_differ() -> None:
    # the two forms really are different laws on these cases (guards a mixed-up flag)
    differing = sum(angle_diff(c["expected"]["eta_s"]["thesis"], c["expected"]["eta_s"]["code"])
                    > 1e-3 for c in CASES)
    assert differing >= 20


# ---------------------------------------------------------------- Lennard-Jones magnitude


@pytest.mark.parametrize(("d", "expected", "places"), [
    (6.0, 0.0, 12),      # p(d_des) = 0 by eq. 2.4
    (3.0, -96.0, 9),     # strong repulsion
    (7.75, 0.744, 3),    # maximum attraction (docs/reference.md 1.1)
    (7.5, 0.737, 3),
    (4.5, -7.374, 3),
    (10.8, 0.474, 3),    # at D_p
])
def test_lj_table2_values(d: float, expected: float, places: int) -> None:
    got = float(lj_magnitude(d, TABLE2.d_des_m, TABLE2.eps, TABLE2.alpha))
    assert round(got, places) == pytest.approx(expected, abs=10.0 ** -places)


def test_lj_sign_and_maximum() -> None:
    d = np.linspace(1.0, 20.0, 190_001)
    p = lj_magnitude(d, 6.0, 6.0, 2.0)
    assert np.all(p[d < 6.0 - 1e-9] < 0)   # repels inside d_des
    assert np.all(p[d > 6.0 + 1e-9] > 0)   # attracts outside
    # (sigma/d)^alpha = (alpha+1) / (2 (2 alpha + 1)) at the maximum: d* = sqrt(60) for Table 2
    assert d[np.argmax(p)] == pytest.approx(math.sqrt(60.0), abs=1e-3)
    assert float(p.max()) == pytest.approx(0.7436, abs=1e-4)


@pytest.mark.parametrize("d_des", [1.0, 5.0, 6.0, 13.0])
@pytest.mark.parametrize("alpha", [1.0, 2.0, 3.5])
def test_lj_zero_at_d_des_for_any_parameters(d_des: float, alpha: float) -> None:
    assert float(lj_magnitude(d_des, d_des, 6.0, alpha)) == pytest.approx(0.0, abs=1e-12)


def test_lj_keeps_shape() -> None:
    d = np.array([[3.0, 6.0], [7.75, 10.8]])
    assert lj_magnitude(d, 6.0, 6.0, 2.0).shape == (2, 2)


# ---------------------------------------------------------------- proximal vector and MDMC


def test_d_p_is_lambda_times_d_des() -> None:
    assert TABLE2.d_p_m == pytest.approx(10.8, abs=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0, math.pi - 1e-3])
def test_neighbour_on_the_left_turns_left(yaw: float) -> None:
    # a neighbour 8 m on the left (body +y): attracting distance
    own = np.array([3.0, -4.0])
    nb = own + 8.0 * np.array([math.cos(yaw + math.pi / 2), math.sin(yaw + math.pi / 2)])
    d, phi = range_bearing_exchange(own, yaw, [nb])
    assert d[0] == pytest.approx(8.0, abs=1e-12)
    assert phi[0] == pytest.approx(math.pi / 2, abs=1e-12)
    out = flocking_step(TABLE2, own[0], own[1], yaw, yaw, d, phi)
    p8 = float(lj_magnitude(8.0, 6.0, 6.0, 2.0))
    assert p8 > 0
    assert out.v > 0
    assert out.v == pytest.approx(TABLE2.k2 * p8, abs=1e-12)
    assert out.u == pytest.approx(TABLE2.bias_speed, abs=1e-12)  # no forward component


def test_neighbour_ahead_too_close_slows_down() -> None:
    d, phi = np.array([3.0]), np.array([0.0])
    out = flocking_step(TABLE2, 0.0, 0.0, 0.0, 0.0, d, phi)
    assert out.f_x == pytest.approx(-96.0, abs=1e-9)
    assert out.u == pytest.approx(0.5 * -96.0 + 0.3, abs=1e-9)
    assert out.v == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("d", [
    np.zeros(0),
    np.array([10.8 + 1e-9, 50.0]),  # beyond D_p only
    np.array([0.0]),                # a degenerate zero range is ignored, not infinite
])
@pytest.mark.parametrize("form", ["thesis", "code"])
def test_no_usable_neighbours_gives_bias_speed(d: np.ndarray, form: str) -> None:
    params = FlockingParams(smoothing=form)
    phi = np.full(d.shape, 0.3)
    out = flocking_step(params, 1.0, 2.0, 0.4, 0.1, d, phi)
    assert out.u == params.bias_speed
    assert out.v == 0.0
    assert (out.f_x, out.f_y) == (0.0, 0.0)
    assert not out.used.any()
    assert out.x_d == pytest.approx(1.0 + 0.3 * math.cos(0.4), abs=1e-12)
    assert out.y_d == pytest.approx(2.0 + 0.3 * math.sin(0.4), abs=1e-12)
    assert out.z_d == 2.5
    assert angle_diff(out.eta_d, out.eta_s) <= 1e-12


def test_neighbour_exactly_at_d_p_is_used() -> None:
    f_x, f_y, used, force = proximal_vector([10.8], [0.0], TABLE2)
    assert used.tolist() == [True]
    assert f_x == pytest.approx(0.47418245863604785, abs=1e-12)
    assert f_y == pytest.approx(0.0, abs=1e-12)


def test_forces_are_summed_not_averaged() -> None:
    one = proximal_vector([7.75], [0.0], TABLE2)[0]
    three = proximal_vector([7.75, 7.75, 7.75], [0.0, 0.0, 0.0], TABLE2)[0]
    assert three == pytest.approx(3.0 * one, abs=1e-12)
    # symmetric neighbours cancel
    f_x, f_y, _, _ = proximal_vector([5.0, 5.0], [math.pi / 2, -math.pi / 2], TABLE2)
    assert f_y == pytest.approx(0.0, abs=1e-12)


# ---------------------------------------------------------------- invariance


coord = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)
angle = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)
neighbour_rel = st.tuples(st.floats(min_value=1.0, max_value=15.0),        # distance (m)
                          st.floats(min_value=-math.pi, max_value=math.pi))  # world bearing


@settings(max_examples=200, deadline=None)
@given(x=coord, y=coord, yaw=angle, eta_s_prev=angle,
       rel=st.lists(neighbour_rel, min_size=0, max_size=6),
       tx=coord, ty=coord, theta=angle)
def test_u_v_invariant_under_translation_and_rotation(x, y, yaw, eta_s_prev, rel, tx, ty,
                                                      theta) -> None:
    # keep away from the D_p cut-off so rounding cannot flip a neighbour in or out
    assume(all(abs(r - TABLE2.d_p_m) > 1e-6 for r, _ in rel))
    own = np.array([x, y])
    nbs = np.array([own + r * np.array([math.cos(b), math.sin(b)]) for r, b in rel]).reshape(-1, 2)

    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    own2 = rot @ own + [tx, ty]
    nbs2 = nbs @ rot.T + [tx, ty]

    d1, phi1 = range_bearing_exchange(own, yaw, nbs)
    d2, phi2 = range_bearing_exchange(own2, yaw + theta, nbs2)
    out1 = flocking_step(TABLE2, x, y, yaw, eta_s_prev, d1, phi1)
    out2 = flocking_step(TABLE2, own2[0], own2[1], yaw + theta, eta_s_prev + theta, d2, phi2)

    assert out1.used.tolist() == out2.used.tolist()
    scale = 1.0 + float(np.sum(np.abs(out1.force)))
    assert abs(out1.u - out2.u) <= 1e-9 * scale
    assert abs(out1.v - out2.v) <= 1e-9 * scale
    # the smoothed heading rotates with the scene
    assert angle_diff(out2.eta_s, out1.eta_s + theta) <= 1e-9


# ---------------------------------------------------------------- heading smoothing


@settings(max_examples=300, deadline=None)
@given(eta_p=angle, eta_s_prev=angle, gamma=st.floats(min_value=0.0, max_value=1.0))
def test_slerp_equals_angle_form(eta_p: float, eta_s_prev: float, gamma: float) -> None:
    # exactly opposite headings have two shortest arcs
    assume(angle_diff(eta_s_prev, eta_p) < math.pi - 1e-3)
    q = slerp(yaw_quaternion(eta_p), yaw_quaternion(eta_s_prev), gamma)
    assert float(np.linalg.norm(q)) == pytest.approx(1.0, abs=1e-12)
    got = quaternion_yaw(q)
    assert angle_diff(got, smooth_heading(eta_p, eta_s_prev, gamma, "thesis")) <= 1e-9


@pytest.mark.parametrize(("eta_p", "eta_s_prev", "gamma", "form", "expected"), [
    (0.0, 1.0, 0.95, "thesis", 0.95),            # weight gamma on the previous smoothed
    (0.0, 1.0, 0.95, "code", 0.05),              # weight gamma on the current heading
    (0.0, 1.0, 0.0, "thesis", 0.0),
    (0.0, 1.0, 1.0, "thesis", 1.0),
    (3.0, -3.0, 0.5, "thesis", math.pi),         # shortest arc through +-pi
    (3.0, -3.0, 0.5, "code", math.pi),
    (-3.0, 3.0, 0.25, "thesis", -3.0 - 0.25 * (2 * math.pi - 6.0)),
])
def test_smooth_heading_table(eta_p, eta_s_prev, gamma, form, expected) -> None:
    got = smooth_heading(eta_p, eta_s_prev, gamma, form)
    assert angle_diff(got, expected) <= 1e-12
    assert -math.pi <= got < math.pi


def test_smooth_heading_rejects_unknown_form() -> None:
    with pytest.raises(ValueError, match="'thesis' or 'code'"):
        smooth_heading(0.0, 0.0, 0.5, "average")


@pytest.mark.parametrize(("a", "expected"), [
    (0.0, 0.0), (math.pi, -math.pi), (-math.pi, -math.pi), (3 * math.pi / 2, -math.pi / 2),
    (-7.0, -7.0 + 2 * math.pi), (4 * math.pi + 0.25, 0.25),
])
def test_wrap(a: float, expected: float) -> None:
    assert wrap(a) == pytest.approx(expected, abs=1e-12)
    np.testing.assert_allclose(wrap(np.array([a, a])), [expected, expected], atol=1e-12)


@pytest.mark.parametrize("eta", [0.0, 1.0, -2.5, math.pi - 1e-9, 7.0])
def test_yaw_quaternion_round_trip(eta: float) -> None:
    q = yaw_quaternion(eta)
    assert float(np.linalg.norm(q)) == pytest.approx(1.0, abs=1e-15)
    assert (q[1], q[2]) == (0.0, 0.0)
    assert angle_diff(quaternion_yaw(q), eta) <= 1e-12


# ---------------------------------------------------------------- sensing geometry


@pytest.mark.parametrize(("body_xy", "d", "phi"), [
    ([1.0, 0.0], 1.0, 0.0),
    ([0.0, 2.0], 2.0, math.pi / 2),       # left
    ([0.0, -2.0], 2.0, -math.pi / 2),     # right
    ([-3.0, 0.0], 3.0, math.pi),          # behind
    ([3.0, -4.0], 5.0, math.atan2(-4.0, 3.0)),
])
def test_range_bearing_body(body_xy, d, phi) -> None:
    rng, bearing = range_bearing_body([body_xy])
    assert rng.shape == bearing.shape == (1,)
    assert rng[0] == pytest.approx(d, abs=1e-12)
    assert angle_diff(bearing[0], phi) <= 1e-12


def test_range_bearing_body_empty_and_many() -> None:
    d, phi = range_bearing_body(np.zeros((0, 2)))
    assert d.shape == phi.shape == (0,)
    d, phi = range_bearing_body([[1.0, 1.0], [0.0, -5.0]])
    np.testing.assert_allclose(d, [math.sqrt(2.0), 5.0], atol=1e-12)
    np.testing.assert_allclose(phi, [math.pi / 4, -math.pi / 2], atol=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.0, 3.0])
def test_exchange_matches_body_frame(yaw: float) -> None:
    # a world-frame neighbour rotated into the body frame gives the same range and bearing
    own = np.array([10.0, -5.0])
    nb = np.array([[14.0, -2.0], [7.0, -9.0]])
    d_w, phi_w = range_bearing_exchange(own, yaw, nb)
    c, s = math.cos(-yaw), math.sin(-yaw)
    body = (nb - own) @ np.array([[c, -s], [s, c]]).T
    d_b, phi_b = range_bearing_body(body)
    np.testing.assert_allclose(d_w, d_b, atol=1e-12)
    assert max(angle_diff(a, b) for a, b in zip(phi_w, phi_b, strict=True)) <= 1e-12


@pytest.mark.parametrize(("own_xy", "yaw", "nb", "d", "phi"), [
    ([0.0, 0.0], 0.0, [5.0, 0.0], 5.0, 0.0),
    ([0.0, 0.0], math.pi / 2, [5.0, 0.0], 5.0, -math.pi / 2),   # CCW positive: on the right
    ([1.0, 1.0], 0.0, [1.0, 4.0], 3.0, math.pi / 2),
    ([0.0, 0.0, 2.5], 0.0, [0.0, -2.0], 2.0, -math.pi / 2),      # z of own pose ignored
])
def test_range_bearing_exchange_table(own_xy, yaw, nb, d, phi) -> None:
    rng, bearing = range_bearing_exchange(own_xy, yaw, [nb])
    assert rng[0] == pytest.approx(d, abs=1e-12)
    assert angle_diff(bearing[0], phi) <= 1e-12


# ---------------------------------------------------------------- virtual heading


@pytest.mark.parametrize(("eta_p", "h_v_prev", "eta_s_prev", "eta_hold"), [
    (0.0, 0.0, 0.0, 0.0), (0.5, -0.5, -0.4, 1.2), (3.0, -3.0, 3.1, 7.0), (-1.0, 2.0, 1.0, -0.3),
])
def test_virtual_heading_no_neighbours(eta_p, h_v_prev, eta_s_prev, eta_hold) -> None:
    out, h_v = virtual_heading_step(TABLE2, 4.0, -1.0, eta_p, h_v_prev, eta_s_prev, eta_hold,
                                    np.zeros(0), np.zeros(0))
    assert angle_diff(out.eta_d, eta_hold) <= 1e-12       # heading reference held
    assert -math.pi <= out.eta_d < math.pi
    assert out.u == TABLE2.bias_speed and out.v == 0.0
    # the virtual heading is smoothed as the body's is, with itself as the "physical" one
    # (the scenario's form: the thesis's by default), and the body's own yaw plays no part
    assert out.eta_s == smooth_heading(h_v_prev, eta_s_prev, TABLE2.gamma, TABLE2.smoothing)
    assert h_v == out.eta_s  # v = 0
    step = np.array([out.x_d - 4.0, out.y_d + 1.0])
    assert float(np.hypot(*step)) == pytest.approx(TABLE2.bias_speed, abs=1e-12)
    assert angle_diff(math.atan2(step[1], step[0]), h_v) <= 1e-9
    assert out.z_d == TABLE2.height_m


def test_virtual_heading_rotates_bearings_into_virtual_frame() -> None:
    # neighbour straight ahead along the virtual heading, 3 m: pure braking, no turn
    eta_p, h_v_prev = 0.4, -0.6
    phi_body = h_v_prev - eta_p
    out, h_v = virtual_heading_step(TABLE2, 0.0, 0.0, eta_p, h_v_prev, h_v_prev, 0.0,
                                    np.array([3.0]), np.array([phi_body]))
    assert out.f_x == pytest.approx(-96.0, abs=1e-9)
    assert out.f_y == pytest.approx(0.0, abs=1e-9)
    assert out.v == pytest.approx(0.0, abs=1e-9)
    assert out.u == pytest.approx(0.5 * -96.0 + 0.3, abs=1e-9)
    assert angle_diff(h_v, h_v_prev) <= 1e-12  # smoothed onto itself, not turned
    # a neighbour 8 m to the left of the virtual heading turns the virtual heading left
    out2, h_v2 = virtual_heading_step(TABLE2, 0.0, 0.0, eta_p, h_v_prev, h_v_prev, 0.0,
                                      np.array([8.0]), np.array([phi_body + math.pi / 2]))
    assert out2.v == pytest.approx(0.2 * float(lj_magnitude(8.0, 6.0, 6.0, 2.0)), abs=1e-12)
    assert angle_diff(h_v2, h_v + out2.v) <= 1e-12


def test_virtual_heading_turns_add_up_while_the_body_is_held() -> None:
    """The body's yaw never moves (it tracks the held reference), yet the virtual heading
    turns toward an attracting neighbour until it is straight ahead, as the body does in
    the plain law. (It used to be pulled back to the body's yaw every step: 0.18 rad after
    200 steps, never a turn.)"""
    params = FlockingParams(d_des_m=5.0)
    eta_p, neighbour = 0.0, math.pi / 2  # fixed in the body frame, at 7 m: attraction
    h_v = eta_s = eta_p
    trace = []
    for _ in range(800):  # the thesis's smoothing: eta_s gains (1 - gamma) v a step
        out, h_v = virtual_heading_step(params, 0.0, 0.0, eta_p, h_v, eta_s, eta_p,
                                        np.array([7.0]), np.array([neighbour]))
        eta_s = out.eta_s
        trace.append(h_v)
        assert out.eta_d == eta_p
    assert all(b > a for a, b in zip(trace, trace[1:], strict=False))  # a turn that adds up
    assert trace[199] > 1.0  # the old step: 0.18 rad, where it stayed
    assert angle_diff(h_v, neighbour) < 0.01
    assert out.f_y == pytest.approx(0.0, abs=0.05) and out.u > params.bias_speed
    ref_dir = math.atan2(out.y_d, out.x_d)
    assert angle_diff(ref_dir, neighbour) < 0.01  # and the UAV moves toward it
