"""docs/extending.md works: each of its examples, run as written, registers a toy part
(sensing mode, loss model, delay distribution, vehicle model, fault kinds) that the
configuration accepts and the emulator then uses."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import ROOT

from agent.stack import AgentStack
from emulator.config import NetworkConfig, from_dict, load
from emulator.errors import ConfigError
from emulator.protocol import Odom, Uvdar
from emulator.registry import Registry
from netem.jitter import DELAY_DISTRIBUTIONS
from netem.links import Netem
from netem.loss import LOSS_MODELS, enabled_loss_models
from sensing import SENSING_MODES, sensing_mode
from world.model import WorldModel
from world.vehicle import VEHICLE_MODELS

DOC = (ROOT / "docs/extending.md").read_text()


def _example(heading: str) -> str:
    """The python block of the section ``## <heading>``."""
    section = DOC.split(f"\n## {heading}\n", 1)[1].split("\n## ", 1)[0]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture
def example(request: pytest.FixtureRequest) -> Iterator[dict[str, Any]]:
    """Runs the example of the section named by the test's parameter; unregisters it after."""
    heading, registry, name = request.param
    assert name not in registry
    namespace: dict[str, Any] = {}
    exec(compile(_example(heading), f"docs/extending.md: {heading}", "exec"), namespace)
    assert name in registry
    yield namespace
    registry.unregister(name)
    assert name not in registry


def _odom(k: int, mission: str, rx: bool, uvdar: bool) -> Odom:
    return Odom(k=k, t=k * 0.1, id=0, x=0.0, y=0.0, z=2.5, yaw=0.0, vx=0, vy=0,
                mission=mission, rx=rx, uvdar=uvdar)


@pytest.mark.parametrize("example", [("A sensing mode", SENSING_MODES, "oracle")],
                         indirect=True)
def test_a_new_sensing_mode_drives_world_and_agent(example: dict[str, Any]) -> None:
    sc = load(None, ["sensing.mode=oracle"])
    mode = sensing_mode(sc)
    assert mode.uses_radio is False
    sensor = mode.world_sensor(sc, [0, 1, 2], np.random.default_rng(0))
    assert sensor is not None and sensor.rate_hz == 10.0
    xyz = np.array([[0.0, 0.0, 2.5], [5.0, 0.0, 2.5], [0.0, 50.0, 2.5]])
    dets = sensor.observe(0.2, [0, 1, 2], xyz, np.array([math.pi / 2, 0.0, 0.0]))
    # UAV 0 faces +y: UAV 1, 5 m east, is 5 m to its right; UAV 2 is beyond D_p = 10.8 m
    assert [(d["id"], round(d["x"], 9), round(d["y"], 9)) for d in dets[0]] == [(1, 0.0, -5.0)]
    stack = AgentStack(0, sc)
    stack.step(_odom(0, "takeoff", rx=False, uvdar=False))
    stack.step(_odom(1, "start", rx=False, uvdar=False))
    ref = stack.step(_odom(2, "start", rx=False, uvdar=True),
                     uvdar=Uvdar(k=2, t=0.2, id=0, detections=tuple(dets[0])))
    assert ref.neighbours == 1 and ref.input_age_s == 0.0
    assert ref.payloads == ()  # no radio: the agent does not broadcast its pose
    exchange = AgentStack(0, load(None))
    exchange.step(_odom(0, "takeoff", rx=True, uvdar=False))
    exchange.step(_odom(1, "start", rx=True, uvdar=False))
    assert len(exchange.step(_odom(2, "start", rx=True, uvdar=False)).payloads) == 1


@pytest.mark.parametrize("example", [("A loss model", LOSS_MODELS, "periodic")], indirect=True)
def test_a_new_loss_model_drops_in_netem(example: dict[str, Any]) -> None:
    # its parameter is a [network] key: here a NetworkConfig with that one more field
    cfg_cls = dataclasses.make_dataclass("WithPeriodicLoss", [("periodic_loss", int, 3)],
                                         bases=(NetworkConfig,), frozen=True)
    cfg = cfg_cls(rate_hz=0.0)
    assert enabled_loss_models(cfg) == ("periodic",)
    net = Netem(cfg, [0, 1], np.random.SeedSequence(1))
    for i in range(30):
        net.send(0.01 * i, 0, bytes([i]))
    got = [p[0] for p in net.step(1.0, {}).get(1, [])]
    assert got == [i for i in range(30) if (i + 1) % 3 != 0]  # every 3rd packet lost
    totals = net.stats()["totals"]
    assert (totals["delivered"], totals["lost_loss"]) == (20, 10)
    assert enabled_loss_models(cfg_cls(periodic_loss=0)) == ()  # off unless its key is set


@pytest.mark.parametrize("example", [("A delay (jitter) distribution", DELAY_DISTRIBUTIONS,
                                      "exponential")], indirect=True)
def test_a_new_delay_distribution_is_accepted_and_shapes_the_delay(
        example: dict[str, Any]) -> None:
    cfg = from_dict({"network": {"jitter_dist": "exponential", "delay_s": 0.1,
                                 "jitter_s": 0.05, "rate_hz": 0.0}}).network
    net = Netem(cfg, [0, 1], np.random.SeedSequence(3))
    n = 4000
    for i in range(n):  # 0.5 s apart: longer than any delay, so FIFO never holds one back
        net.send(0.5 * i, 0, b"p")
    lat = np.array([d.latency_s for d in net.step_deliveries(0.5 * n + 1.0, {})])
    assert len(lat) == n
    assert lat.min() >= 0.1 - 0.05 - 1e-12  # the offset is >= -1
    # exponential offsets: mean 0 (minus e^-5 from the clip), median ln 2 - 1
    assert lat.mean() == pytest.approx(0.1 - 0.05 * math.exp(-5), abs=0.003)
    assert np.median(lat) == pytest.approx(0.1 + 0.05 * (math.log(2) - 1), abs=0.003)


def test_a_removed_distribution_is_no_longer_accepted() -> None:
    with pytest.raises(ConfigError, match=r"network.jitter_dist: 'exponential' is not "
                                          r"accepted; expected one of 'uniform'"):
        from_dict({"network": {"jitter_dist": "exponential"}})


@pytest.mark.parametrize("example", [("A vehicle model", VEHICLE_MODELS, "first_order")],
                         indirect=True)
def test_a_new_vehicle_model_moves_the_world(example: dict[str, Any]) -> None:
    sc = load(None, ["vehicle.model=first_order", "swarm.n=1"])
    world = WorldModel(sc, np.random.SeedSequence(1))
    assert type(world.vehicle).__name__ == "FirstOrderModel"
    x0, y0 = world.positions()[0]
    world.set_reference(0, x0 + 5.0, y0, 2.5, float(world.yaw[0]))
    for _ in range(100):  # 1 s of 10 ms steps
        world.step(0.01)
    # first order with tau = 1 s: 5 m * (1 - 0.99^100); the tracker would climb at 1 m/s
    assert world.positions()[0, 0] - x0 == pytest.approx(5.0 * (1 - 0.99**100), abs=1e-6)
    assert world.z[0] == 2.5


def test_registry_errors_list_the_valid_names() -> None:
    reg: Registry[int] = Registry("demo.kind")
    reg.register("a", 1)
    reg.register("b", 2)
    assert reg.get("b") == 2 and reg.names() == ("a", "b")
    with pytest.raises(ConfigError, match=r"demo.kind: 'c' is not accepted; expected one of "
                                          r"'a', 'b'"):
        reg.get("c")
    with pytest.raises(ConfigError, match="already registered"):
        reg.register("a", 3)


def test_new_fault_kinds_act_through_their_hooks(tmp_path: Path) -> None:
    """docs/extending.md's fault kinds, run as written: a world-owned kind that bends the
    odometry and a netem-owned one that drops deliveries, scripted in a scenario and run
    (in-process: the same parts as the distributed engine)."""
    from emulator import inprocess
    from emulator.angles import wrap
    from emulator.faults import FAULT_KINDS
    from emulator.report import read_mcap

    namespace: dict[str, Any] = {}
    # as a module of its own (not under this file's `from __future__ import annotations`)
    exec(compile(_example("A fault kind"), "docs/extending.md: A fault kind", "exec",
                 dont_inherit=True), namespace)
    try:
        assert "compass" in FAULT_KINDS and "jammer" in FAULT_KINDS
        with pytest.raises(ConfigError, match=r"faults\[0\]\.offset_rad: .*\[-3.14, 3.14\]"):
            from_dict({"faults": [{"kind": "compass", "at_s": 1, "target": 0,
                                   "offset_rad": 9}]})
        path = tmp_path / "s.toml"
        path.write_text((ROOT / "scenarios/thesis_exchange.toml").read_text() + """
[[faults]]
kind = "compass"
at_s = 4.0
duration_s = 3.0
target = 1
offset_rad = 0.5

[[faults]]
kind = "jammer"
at_s = 4.0
duration_s = 3.0
target = 2
p = 1.0
""")
        sc = load(path, ["run.duration_s=10", "run.hover_s=2"])
        report = inprocess.run(sc, tmp_path, "ext", figures=False)
    finally:
        for name in ("compass", "jammer"):
            if name in FAULT_KINDS:
                FAULT_KINDS.unregister(name)
    _, records, complete = read_mcap(tmp_path / "run.mcap")
    assert complete
    truth_yaw = {o["k"]: dict(zip(o["ids"], o["yaw"])) for _, ty, o in records if ty == "truth"}
    off = {o["k"]: wrap(o["yaw"] - truth_yaw[o["k"]][1])
           for _, ty, o in records if ty == "odom" and o["id"] == 1}
    assert all(off[k] == pytest.approx(0.5, abs=1e-9) for k in range(40, 70)), off
    assert all(abs(off[k]) < 1e-9 for k in (*range(0, 40), *range(70, 120)))
    # the jammer: every delivery from or to agent 2 lost while it jams, counted by netem
    heard = [(o["k"], src) for _, ty, o in records if ty == "rx"
             for src in o["src"] if o["id"] == 2 or src == 2]
    assert heard and not [k for k, _ in heard if 41 <= k <= 70]
    assert report["network"]["totals"]["fault_lost"] > 0
    entries = {e["kind"]: e for e in report["faults"]}
    assert entries["compass"]["params"] == {"offset_rad": 0.5}
    assert entries["jammer"]["targets"] == [2]
    assert 2 in report["fidelity"]["not_judged"]  # SILENCES: its links are the experiment
