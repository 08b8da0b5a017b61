"""Tests of emulator/config.py: Table 2 defaults, validation with key paths, --set overrides,
TOML files, vehicle limits."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.flocking import FlockingParams
from emulator.config import (
    SECTIONS,
    VEHICLE_PRESETS,
    ConfigError,
    NetworkConfig,
    Scenario,
    VehicleConfig,
    WorldConfig,
    field_docs,
    from_dict,
    load,
    parse_override,
    replace,
)
from emulator.errors import EmulatorError
from emulator.scene import Obstacle

# ---------------------------------------------------------------- defaults


@pytest.mark.parametrize(("section", "key", "expected"), [
    ("flocking", "d_des_m", 6.0),
    ("flocking", "eps", 6.0),
    ("flocking", "alpha", 2.0),
    ("flocking", "lambda_", 1.8),
    ("flocking", "k1", 0.5),
    ("flocking", "k2", 0.2),
    ("flocking", "bias_speed", 0.3),
    ("flocking", "gamma", 0.95),
    ("flocking", "height_m", 2.5),
    ("flocking", "stale_s", 2.0),
    ("flocking", "smoothing", "thesis"),
    ("run", "duration_s", 240.0),
    ("run", "hover_s", 10.0),
    ("swarm", "n", 4),
    ("network", "rate_hz", 2.0),
    ("sensing", "mode", "exchange"),
])
def test_defaults_are_thesis_table2(section: str, key: str, expected: Any) -> None:
    for scenario in (Scenario(), load(None)):
        value = getattr(getattr(scenario, section), key)
        assert value == expected
        assert type(value) is type(expected)


def test_default_d_p_and_agreement_with_the_law() -> None:
    fl = load(None).flocking
    assert fl.d_p_m == pytest.approx(10.8, abs=1e-12)
    law = FlockingParams()
    for f in dataclasses.fields(FlockingParams):
        assert getattr(fl, f.name) == getattr(law, f.name), f.name


def test_mutable_defaults_are_not_shared() -> None:
    a, b = WorldConfig(), WorldConfig()
    assert a.wind_mps == b.wind_mps == [0.0, 0.0]
    assert a.wind_mps is not b.wind_mps
    a.wind_mps.append(1.0)
    assert WorldConfig().wind_mps == [0.0, 0.0]
    assert NetworkConfig().partitions == ()  # parsed into an immutable tuple


def test_to_dict_round_trip() -> None:
    s = load(None, ["run.seed=9", "network.partitions=[[0, 1], [2, 3]]"])
    d = s.to_dict()
    assert set(d) == {*SECTIONS, "faults"}
    json.dumps(d, allow_nan=False)   # JSON-able (the MCAP header)
    assert from_dict(d) == s


# ---------------------------------------------------------------- validation

BAD_SCENARIOS = [
    # unknown section / key
    ({"bogus": {}}, "bogus"),
    ({"run": {"bogus": 1}}, "run.bogus"),
    ({"flocking": {"lambda": 1.8}}, "flocking.lambda"),
    ({"run": 5}, "run"),
    ({"faults": 3}, "faults"),
    ({"faults": [1]}, "faults"),
    # wrong type
    ({"run": {"seed": "3"}}, "run.seed"),
    ({"run": {"seed": 1.5}}, "run.seed"),
    ({"run": {"seed": True}}, "run.seed"),
    ({"swarm": {"n": 4.0}}, "swarm.n"),
    ({"flocking": {"gamma": "high"}}, "flocking.gamma"),
    ({"flocking": {"k1": True}}, "flocking.k1"),
    ({"flocking": {"virtual_heading": 1}}, "flocking.virtual_heading"),
    ({"run": {"name": 5}}, "run.name"),
    ({"network": {"partitions": {}}}, "network.partitions"),
    ({"world": {"obstacles": "none"}}, "world.obstacles"),
    # out of range (closed and open bounds)
    ({"run": {"duration_s": 0.0}}, "run.duration_s"),
    ({"run": {"duration_s": -1}}, "run.duration_s"),
    ({"run": {"hover_s": -0.5}}, "run.hover_s"),
    ({"flocking": {"gamma": 1.5}}, "flocking.gamma"),
    ({"flocking": {"d_des_m": 0.5}}, "flocking.d_des_m"),
    ({"flocking": {"stale_s": 0}}, "flocking.stale_s"),
    ({"swarm": {"n": 0}}, "swarm.n"),
    ({"swarm": {"n": 1001}}, "swarm.n"),
    ({"network": {"loss": 1.01}}, "network.loss"),
    ({"network": {"reorder_gap": 0}}, "network.reorder_gap"),
    ({"vehicle": {"mass_kg": 0.1}}, "vehicle.mass_kg"),
    # bad choice
    ({"run": {"clock": "fast"}}, "run.clock"),
    ({"sensing": {"mode": "lidar"}}, "sensing.mode"),
    ({"flocking": {"smoothing": "both"}}, "flocking.smoothing"),
    ({"vehicle": {"constraints": "fast"}}, "vehicle.constraints"),
    ({"swarm": {"placement": "circle"}}, "swarm.placement"),
    # NaN / inf
    ({"flocking": {"k1": math.nan}}, "flocking.k1"),
    ({"run": {"duration_s": math.inf}}, "run.duration_s"),
    ({"network": {"delay_s": -math.inf}}, "network.delay_s"),
    # bad obstacles
    ({"world": {"obstacles": [{"square": [0, 0, 1]}]}}, "world.obstacles[0]"),
    ({"world": {"obstacles": [{"circle": [0, 0, 1], "polygon": [[0, 0]]}]}}, "world.obstacles[0]"),
    ({"world": {"obstacles": [[0, 0, 1]]}}, "world.obstacles[0]"),
    ({"world": {"obstacles": [{"circle": [0, 0, 0]}]}}, "world.obstacles[0].circle"),
    ({"world": {"obstacles": [{"circle": [0, 0]}]}}, "world.obstacles[0].circle"),
    ({"world": {"obstacles": [{"circle": [0, 0, math.nan]}]}}, "world.obstacles[0].circle"),
    ({"world": {"obstacles": [{"circle": [0, 0, 1]}, {"polygon": [[0, 0], [1, 0]]}]}},
     "world.obstacles[1].polygon"),
    ({"world": {"obstacles": [{"polygon": [[0, 0], [1, 0], [1]]}]}},
     "world.obstacles[0].polygon"),
    ({"world": {"wind_mps": [1.0]}}, "world.wind_mps"),
    # NaN / inf / bool inside lists of numbers
    ({"world": {"wind_mps": [math.nan, 0.0]}}, "world.wind_mps"),
    ({"world": {"wind_mps": [True, 0.0]}}, "world.wind_mps"),
    # a wind beyond a storm's is a typo (1e300 flew a UAV to x = 6e299 m, "ok")
    ({"world": {"wind_mps": [60.0, 0.0]}}, "world.wind_mps: [60.0, 0.0] is out of range"),
    ({"world": {"wind_mps": [0.0, -1e300]}}, "world.wind_mps"),
    ({"world": {"obstacles": [{"circle": [math.nan, 0, 1]}]}}, "world.obstacles[0].circle"),
    ({"world": {"obstacles": [{"circle": [0, 0, math.inf]}]}}, "world.obstacles[0].circle"),
    ({"world": {"obstacles": [{"polygon": [[0, math.nan], [1, 0], [0, 1]]}]}},
     "world.obstacles[0].polygon"),
    ({"uvdar": {"cameras": [[math.nan, 180, 110]]}}, "uvdar.cameras[0]"),
    ({"uvdar": {"frequencies_hz": [[math.inf, 6.0]]}}, "uvdar.frequencies_hz[0]"),
    ({"uvdar": {"frequencies_hz": [[True, 6.0]]}}, "uvdar.frequencies_hz[0]"),
    # bad partitions
    ({"network": {"partitions": [[0, 4]]}}, "network.partitions[0]"),   # n = 4: ids 0..3
    ({"network": {"partitions": [[-1]]}}, "network.partitions[0]"),
    ({"network": {"partitions": [[0, 1], [1, 2]]}}, "network.partitions[1]"),
    ({"network": {"partitions": [[0, "a"]]}}, "network.partitions[0]"),
    ({"network": {"partitions": [[True]]}}, "network.partitions[0]"),
    ({"network": {"partitions": [0, 1]}}, "network.partitions[0]"),
    ({"swarm": {"n": 2}, "network": {"partitions": [[0], [2]]}}, "network.partitions[1]"),
    # frame_s not a whole multiple of physics_dt_s
    ({"run": {"frame_s": 0.105}}, "run.frame_s"),
    ({"run": {"frame_s": 0.1, "physics_dt_s": 0.03}}, "run.frame_s"),
    # bad camera lists
    ({"uvdar": {"cameras": "one_sided"}}, "uvdar.cameras"),
    ({"uvdar": {"cameras": []}}, "uvdar.cameras"),
    ({"uvdar": {"cameras": 5}}, "uvdar.cameras"),
    ({"uvdar": {"cameras": [[70, 180]]}}, "uvdar.cameras[0]"),
    ({"uvdar": {"cameras": [[70, 400, 110]]}}, "uvdar.cameras[0]"),
    ({"uvdar": {"cameras": [[70, 180, 110], [0, 0, 10]]}}, "uvdar.cameras[1]"),
    ({"uvdar": {"cameras": [[70, 180, 200]]}}, "uvdar.cameras[0]"),
    ({"uvdar": {"cameras": [["a", 180, 110]]}}, "uvdar.cameras[0]"),
    ({"uvdar": {"cameras": [[70, math.nan, 110]]}}, "uvdar.cameras[0]"),
    ({"uvdar": {"cameras": [70, 180, 110]}}, "uvdar.cameras[0]"),
    ({"uvdar": {"frequencies_hz": [[6.0]]}}, "uvdar.frequencies_hz[0]"),
    ({"uvdar": {"frequencies_hz": [[6.0, 10.0], [0, 15.0]]}}, "uvdar.frequencies_hz[1]"),
]


@pytest.mark.parametrize(("raw", "path"), BAD_SCENARIOS, ids=[p for _, p in BAD_SCENARIOS])
def test_bad_scenario_names_the_key_path(raw: dict, path: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(path)) as info:
        from_dict(raw)
    assert isinstance(info.value, EmulatorError)


@pytest.mark.parametrize(("raw", "accepted"), [
    ({"run": {"clock": "fast"}}, "'lockstep', 'realtime'"),
    ({"flocking": {"gamma": 1.5}}, "[0.0, 1.0]"),
    ({"run": {"duration_s": 0.0}}, "(0.0, 1000000.0]"),     # open lower bound shown as "("
    ({"run": {"bogus": 1}}, "duration_s"),                 # lists the accepted keys
    ({"bogus": {}}, "flocking"),                            # lists the accepted sections
    ({"uvdar": {"cameras": "x"}}, "'two_sided'"),
    # across sections, at load (a review: found only when the world placed the swarm)
    ({"flocking": {"d_des_m": 1.0}, "swarm": {"spacing_m": 1.0}},
     "swarm.spacing_m: 1 m is out of range; accepted (d_des, D_p] = (1, 1.8] m"),
    ({"swarm": {"spacing_m": 11.0}}, "accepted (d_des, D_p] = (6, 10.8] m"),
    ({"flocking": {"lambda_": 1.3}}, "swarm.spacing_m: the default spacing (midway between "
     "d_des and D_p / sqrt(2)) is 5.76 m, not in (d_des, D_p] = (6, 7.8] m"),
    ({"swarm": {"placement": "random"}, "flocking": {"lambda_": 1.1}},
     "an empty range at flocking.lambda_ = 1.1; accepted: lambda_ > 1.1053"),
    ({"swarm": {"n": 3}, "sensing": {"mode": "uvdar"},
      "uvdar": {"frequencies_hz": [[5, 6], [8, 10]]}},
     "uvdar.frequencies_hz: 2 pairs for 3 UAVs (swarm.n)"),
])
def test_error_says_what_is_accepted(raw: dict, accepted: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(accepted)):
        from_dict(raw)


@pytest.mark.parametrize("raw", [
    {"run": {"duration_s": 1e6, "hover_s": 0.0}},         # inclusive upper / lower bounds
    {"flocking": {"gamma": 0.0}}, {"flocking": {"gamma": 1.0}},
    {"flocking": {"d_des_m": 5}},                         # an integer for a float key
    {"run": {"frame_s": 0.1, "physics_dt_s": 0.01}},      # 10.000000000000002 steps
    {"run": {"frame_s": 0.05, "physics_dt_s": 0.005}},
    {"uvdar": {"cameras": "three_sided"}},
    {"uvdar": {"cameras": [[0, 360, 180]]}},
    {"network": {"partitions": [[0, 1], [2, 3]]}},
    {"world": {"obstacles": [{"circle": [1, 2, 0.5]}, {"polygon": [[0, 0], [1, 0], [0, 1]]}]}},
    {"faults": [{"kind": "crash", "target": 1, "at_s": 30.0}]},
])
def test_valid_edge_scenarios_load(raw: dict) -> None:
    s = from_dict(raw)
    for section, values in raw.items():
        if section == "faults":
            assert [f.to_dict() for f in s.faults] == [
                {"kind": "crash", "at_s": 30.0, "duration_s": 0.0, "target": [1]}]
            continue
        for key, value in values.items():
            assert s.to_dict()[section][key] == value  # typed values give back their TOML form


def test_int_for_float_key_is_stored_as_float() -> None:
    d = from_dict({"flocking": {"d_des_m": 5}}).flocking.d_des_m
    assert d == 5.0 and type(d) is float


# ---------------------------------------------------------------- --set overrides


def test_set_overrides_typed(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text('[run]\nseed = 7\nname = "file"\n[sensing]\nmode = "exchange"\n')
    s = load(path, ["run.seed=3", "sensing.mode=uvdar"])
    assert s.run.seed == 3 and type(s.run.seed) is int
    assert s.sensing.mode == "uvdar"
    assert s.run.name == "file"                          # untouched keys keep the file's value


@pytest.mark.parametrize(("text", "section", "key", "expected"), [
    ("run.seed=3", "run", "seed", 3),
    ("flocking.gamma=0.9", "flocking", "gamma", 0.9),
    ("flocking.d_des_m=5", "flocking", "d_des_m", 5.0),
    ("flocking.virtual_heading=true", "flocking", "virtual_heading", True),
    ("flocking.smoothing=code", "flocking", "smoothing", "code"),        # bare word: string
    ('flocking.smoothing="code"', "flocking", "smoothing", "code"),      # quoted TOML string
    ("run.name=my swarm", "run", "name", "my swarm"),
    (" run.seed = 11 ", "run", "seed", 11),
    ("network.partitions=[[0, 1], [2, 3]]", "network", "partitions", [[0, 1], [2, 3]]),
    ("uvdar.cameras=[[0, 120, 90]]", "uvdar", "cameras", [[0, 120, 90]]),
    ("vehicle.constraints=slow", "vehicle", "constraints", "slow"),
])
def test_set_override_values(text: str, section: str, key: str, expected: Any) -> None:
    value = load(None, [text]).to_dict()[section][key]  # typed values in their TOML form
    assert value == expected
    assert type(value) is type(expected)


def test_later_override_wins() -> None:
    assert load(None, ["run.seed=1", "run.seed=2"]).run.seed == 2


@pytest.mark.parametrize(("text", "match"), [
    ("run.seed", "--set 'run.seed'"),              # no '='
    ("seed=3", "section.key=value"),               # no section
    ("a.b.c=1", "section.key=value"),
    (".seed=1", "section.key=value"),
    ("run.=1", "section.key=value"),
    ("run.seed=abc", "run.seed"),                  # a string where an integer is expected
    ("run.seed=-1", "run.seed"),
    ("flocking.gamma=nan", "flocking.gamma"),      # TOML nan
    ("bogus.key=1", "bogus"),
    ("run.bogus=1", "run.bogus"),
])
def test_bad_set_text(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(match)):
        load(None, [text])


def test_set_on_a_non_table_section(tmp_path: Path) -> None:
    path = tmp_path / "f.toml"
    path.write_text('[[faults]]\nkind = "crash"\ntarget = 1\nat_s = 1.0\n')
    with pytest.raises(ConfigError, match="faults is not a table"):
        load(path, ["faults.kind=x"])


@pytest.mark.parametrize(("text", "parts", "value"), [
    ("run.seed=3", ["run", "seed"], 3),
    ("run.name=a=b", ["run", "name"], "a=b"),       # only the first '=' splits
    ("x.y=[1, 2.5]", ["x", "y"], [1, 2.5]),
])
def test_parse_override(text: str, parts: list[str], value: Any) -> None:
    assert parse_override(text) == (parts, value)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**63 - 1), gamma=st.floats(0.0, 1.0))
def test_set_numbers_round_trip(seed: int, gamma: float) -> None:
    s = load(None, [f"run.seed={seed}", f"flocking.gamma={gamma!r}"])
    assert s.run.seed == seed
    assert s.flocking.gamma == gamma


@settings(max_examples=50, deadline=None)
@given(gamma=st.floats(1.0, 1e6, exclude_min=True) | st.floats(-1e6, 0.0, exclude_max=True))
def test_set_out_of_range_rejected(gamma: float) -> None:
    with pytest.raises(ConfigError, match=re.escape("flocking.gamma")):
        load(None, [f"flocking.gamma={gamma!r}"])


# ---------------------------------------------------------------- files


def test_toml_file_loads(tmp_path: Path) -> None:
    path = tmp_path / "scenario.toml"
    path.write_text("""
[run]
name = "four in a row"
seed = 42
duration_s = 60

[swarm]
n = 3
placement = "random"

[flocking]
d_des_m = 5.0
smoothing = "code"

[network]
loss = 0.25
partitions = [[0], [1, 2]]

[world]
obstacles = [{circle = [10.0, 0.0, 1.5]}]
wind_mps = [0.5, -0.5]

[[faults]]
kind = "crash"
target = 2
at_s = 30.0
""")
    s = load(path)
    assert (s.run.name, s.run.seed, s.run.duration_s) == ("four in a row", 42, 60.0)
    assert type(s.run.duration_s) is float
    assert (s.swarm.n, s.swarm.placement) == (3, "random")
    assert s.flocking.d_des_m == 5.0 and s.flocking.d_p_m == pytest.approx(9.0, abs=1e-12)
    assert s.flocking.smoothing == "code"
    assert s.network.loss == 0.25 and s.network.partitions == ((0,), (1, 2))
    assert s.world.obstacles == (Obstacle("circle", ((10.0, 0.0),), 1.5),)
    assert s.world.wind_mps == [0.5, -0.5]
    assert [(f.KIND, f.targets, f.at_s) for f in s.faults] == [("crash", (2,), 30.0)]
    assert s.run.hover_s == 10.0                      # unset keys keep Table 2 defaults
    assert load(str(path)) == s                       # str paths too


def test_empty_file_is_the_defaults(tmp_path: Path) -> None:
    path = tmp_path / "empty.toml"
    path.write_text("")
    assert load(path) == Scenario()


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match=re.escape(str(path))):
        load(path)


@pytest.mark.parametrize("text", ["[run\nseed = 1\n", "run.seed = \n",
                                  "[run]\nseed = 1\nseed = 2\n"])
def test_invalid_toml(tmp_path: Path, text: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="not valid TOML") as info:
        load(path)
    assert str(path) in str(info.value)


def test_file_errors_name_the_key_path(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text("[network]\nloss = 2.0\n")
    with pytest.raises(ConfigError, match=re.escape("network.loss")):
        load(path)


# ---------------------------------------------------------------- replace, docs


def test_replace_revalidates() -> None:
    s = Scenario()
    s2 = replace(s, "run", seed=5)
    assert s2.run.seed == 5 and s.run.seed == 1
    assert s2.flocking == s.flocking
    with pytest.raises(ConfigError, match=re.escape("run.seed")):
        replace(s, "run", seed=-5)


def test_field_docs_cover_every_key() -> None:
    rows = field_docs()
    keys = {r[0] for r in rows}
    expected = {f"{name}.{f.name}" for name, cls in SECTIONS.items()
                for f in dataclasses.fields(cls)}
    assert keys == expected
    assert all(doc for *_, doc in rows)
    row = next(r for r in rows if r[0] == "flocking.gamma")
    assert row[2] == 0.95 and row[3] == "[0.0, 1.0]"


# ---------------------------------------------------------------- vehicle limits


@pytest.mark.parametrize("preset", ["slow", "medium"])
def test_vehicle_preset_limits(preset: str) -> None:
    assert VehicleConfig(constraints=preset).limits() == VEHICLE_PRESETS[preset]
    assert load(None, [f"vehicle.constraints={preset}"]).vehicle.limits() == \
        VEHICLE_PRESETS[preset]


def test_vehicle_preset_values() -> None:
    assert VEHICLE_PRESETS["slow"] == {"max_speed_mps": 2.0, "max_accel_mps2": 1.0,
                                       "max_jerk_mps3": 20.0, "heading_rate_radps": 0.5}
    assert VEHICLE_PRESETS["medium"] == {"max_speed_mps": 5.0, "max_accel_mps2": 2.5,
                                         "max_jerk_mps3": 20.0, "heading_rate_radps": 1.0}
    assert load(None).vehicle.limits() == VEHICLE_PRESETS["medium"]


def test_vehicle_explicit_limit_overrides_preset() -> None:
    s = load(None, ["vehicle.constraints=slow", "vehicle.max_speed_mps=3.0",
                    "vehicle.heading_rate_radps=2"])
    assert s.vehicle.limits() == {"max_speed_mps": 3.0, "max_accel_mps2": 1.0,
                                  "max_jerk_mps3": 20.0, "heading_rate_radps": 2.0}
    custom = VehicleConfig(constraints="custom", max_speed_mps=1.0, max_accel_mps2=0.5,
                           max_jerk_mps3=5.0, heading_rate_radps=0.25)
    assert custom.limits() == {"max_speed_mps": 1.0, "max_accel_mps2": 0.5,
                               "max_jerk_mps3": 5.0, "heading_rate_radps": 0.25}


def test_custom_vehicle_needs_every_limit_and_names_the_missing_keys() -> None:
    with pytest.raises(ConfigError) as e:
        load(None, ["vehicle.constraints=custom", "vehicle.max_speed_mps=1.0",
                    "vehicle.max_jerk_mps3=5.0"])
    msg = str(e.value)
    assert "vehicle.max_accel_mps2" in msg and "vehicle.heading_rate_radps" in msg
    assert "vehicle.max_speed_mps" not in msg  # given
    s = load(None, ["vehicle.constraints=custom", "vehicle.max_speed_mps=1.0",
                    "vehicle.max_accel_mps2=0.5", "vehicle.max_jerk_mps3=5.0",
                    "vehicle.heading_rate_radps=0.25"])
    assert s.vehicle.limits() == {"max_speed_mps": 1.0, "max_accel_mps2": 0.5,
                                  "max_jerk_mps3": 5.0, "heading_rate_radps": 0.25}


def test_registered_names_are_the_accepted_values() -> None:
    with pytest.raises(ConfigError, match=r"sensing.mode: 'uwb' is not accepted; expected one "
                                          r"of 'exchange', 'uvdar'"):
        load(None, ["sensing.mode=uwb"])
    with pytest.raises(ConfigError, match=r"'uniform', 'normal', 'pareto', 'paretonormal'"):
        load(None, ["network.jitter_dist=cauchy"])
    with pytest.raises(ConfigError, match=r"vehicle.model: 'rotor' is not accepted; expected "
                                          r"one of 'tracker'"):
        load(None, ["vehicle.model=rotor"])


def test_structured_keys_are_parsed_once_into_typed_values() -> None:
    s = from_dict({"world": {"obstacles": [{"circle": [1, 2, 0.5]},
                                           {"polygon": [[0, 0], [4, 0], [0, 3]]}]},
                   "uvdar": {"cameras": [[0, 90, 60]]},
                   "network": {"partitions": [[0, 1], [3]]}})
    circle, poly = s.world.obstacles
    assert (circle.kind, circle.points, circle.radius_m) == ("circle", ((1.0, 2.0),), 0.5)
    assert poly.edges()[2] == ((0.0, 3.0), (0.0, 0.0))
    assert poly.contains(1.0, 1.0) and not poly.contains(3.0, 2.9)
    assert circle.contains(1.0, 2.4) and not circle.contains(1.0, 2.6)
    assert s.uvdar.cameras.cameras[0].hfov_deg == 90.0 and s.uvdar.cameras.preset is None
    assert Scenario().uvdar.cameras.preset == "two_sided"
    assert len(Scenario().uvdar.cameras.cameras) == 2
    assert s.network.partitions == ((0, 1), (3,))
    assert from_dict(s.to_dict()) == s


# --- what the frames count must be a whole number of frames (a review: rounded in silence,
# control_hz = 4 stepped at 5 Hz and said "ok"; duration 20.05 s ended at 20.0 s, no stop)
@pytest.mark.parametrize("raw, key", [
    ({"run": {"duration_s": 20.05}}, "run.duration_s"),
    ({"run": {"duration_s": 20.15}}, "run.duration_s"),    # 301.4999... frames
    ({"run": {"duration_s": 0.04}}, "run.duration_s"),     # under one frame
    ({"run": {"hover_s": 0.03}}, "run.hover_s"),
    # half a frame of a long run is half a frame (a review: a tolerance relative to the
    # number of frames took 100000.05 s, 1 000 000.5 frames)
    ({"run": {"duration_s": 100000.05}}, "run.duration_s"),
    ({"run": {"duration_s": 999999.95}}, "run.duration_s"),
    ({"run": {"frame_s": 0.01, "physics_dt_s": 0.001, "hover_s": 9999.995}}, "run.hover_s"),
    ({"run": {"frame_s": 0.03, "physics_dt_s": 0.01}}, "run.hover_s"),  # 10 s: 333.3 frames
    ({"flocking": {"control_hz": 4.0}}, "flocking.control_hz"),
    ({"flocking": {"control_hz": 3.0}}, "flocking.control_hz"),
    ({"flocking": {"control_hz": 20.0}}, "flocking.control_hz"),  # faster than the frames
    ({"sensing": {"mode": "uvdar"}, "uvdar": {"rate_hz": 4.0}}, "uvdar.rate_hz"),
])
def test_what_the_frames_count_must_fit_them(raw: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: .*accepted: "):
        from_dict(raw)


def test_the_refusal_lists_rates_that_fit() -> None:
    with pytest.raises(ConfigError) as e:
        from_dict({"flocking": {"control_hz": 4.0}})
    assert "10, 5, 3.333333333, 2.5, 2, ... Hz" in str(e.value)
    # and those load: k frames apart, for k = 1 .. 5 (3.333333333 Hz: 3 frames, to 1e-6)
    for hz in (10.0, 5.0, 3.333333333, 2.5, 2.0):
        assert from_dict({"flocking": {"control_hz": hz}}).flocking.control_hz == hz


@pytest.mark.parametrize("raw", [
    {"run": {"duration_s": 20.1, "hover_s": 0.0}},
    {"run": {"duration_s": 999999.9}},
    {"run": {"frame_s": 0.01, "physics_dt_s": 0.001, "hover_s": 9999.99}},
    {"run": {"frame_s": 0.05, "physics_dt_s": 0.01, "duration_s": 0.15, "hover_s": 0.35}},
    {"run": {"frame_s": 0.2, "physics_dt_s": 0.01}, "flocking": {"control_hz": 2.5}},
    {"uvdar": {"rate_hz": 4.0}},  # not a UVDAR run: the cameras' rate is not used
    {"sensing": {"mode": "uvdar"}, "uvdar": {"rate_hz": 5.0}},
])
def test_times_and_rates_on_whole_frames_load(raw: dict) -> None:
    from_dict(raw)
