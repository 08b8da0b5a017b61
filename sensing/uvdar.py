"""UVDAR mode: the world's UVDAR model (world/uvdar.py) gives each agent body-frame
detections of its neighbours; no radio traffic."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from agent import flocking
from sensing.base import SENSING_MODES, SensingMode, WorldSensor

if TYPE_CHECKING:
    from agent.stack import AgentStack
    from emulator.config import Scenario
    from emulator.protocol import Odom


class UvdarSensing(SensingMode):
    uses_radio = False

    def world_sensor(self, scenario: Scenario, ids: Sequence[int],
                     rng: np.random.Generator) -> WorldSensor | None:
        from world.uvdar import UvdarSensor  # world side only: agents need not import it

        return UvdarSensor(scenario.uvdar, ids, rng, body_radius_m=scenario.vehicle.radius_m,
                           obstacles=scenario.world.obstacles)

    def relative(self, stack: AgentStack, odom: Odom
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        stale = odom.t - stack.detections_t > stack.scenario.flocking.stale_s
        if not stack.detections or stale:
            return np.zeros(0), np.zeros(0)
        body = np.array([[d["x"], d["y"]] for d in stack.detections], dtype=float)
        return flocking.range_bearing_body(body)

    def input_ages(self, stack: AgentStack, t: float) -> list[float]:
        if stack.detections_t >= 0:
            return [t - stack.detections_t]
        return super().input_ages(stack, t)

    def input_age_max(self, stack: AgentStack, t: float) -> float:
        return max(0.0, t - stack.detections_t) if stack.detections else -1.0


SENSING_MODES.register("uvdar", UvdarSensing())
