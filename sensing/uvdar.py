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
    uses_uvdar = True

    def world_sensor(self, scenario: Scenario, ids: Sequence[int],
                     rng: np.random.Generator) -> WorldSensor | None:
        from world.uvdar import UvdarSensor  # world side only: agents need not import it

        return UvdarSensor(scenario.uvdar, ids, rng, body_radius_m=scenario.vehicle.radius_m,
                           obstacles=scenario.world.obstacles)

    def detected(self, stack: AgentStack, t: float) -> None:
        """Each identity in the message replaces what was held of it; identities not in it
        are kept as last seen until ``flocking.stale_s`` has passed (the authors' code
        drops a neighbour after 2 s without a refresh; one message no longer drops it).
        Aliased neighbours share an identity and so are held, and replaced, together."""
        seen: dict[int, list[dict]] = {}
        for d in stack.detections:
            seen.setdefault(d["id"], []).append(d)
        held = stack.held_detections
        for ident, dets in seen.items():
            held[ident] = (t, dets)
        stale = stack.scenario.flocking.stale_s
        for ident in [i for i, (seen_t, _) in held.items() if t - seen_t > stale]:
            del held[ident]

    def _held(self, stack: AgentStack, t: float) -> list[tuple[float, dict]]:
        stale = stack.scenario.flocking.stale_s
        return [(seen_t, d) for seen_t, dets in stack.held_detections.values()
                if t - seen_t <= stale for d in dets]

    def relative(self, stack: AgentStack, odom: Odom
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        held = self._held(stack, odom.t)
        if not held:
            return np.zeros(0), np.zeros(0)
        body = np.array([[d["x"], d["y"]] for _, d in held], dtype=float)
        return flocking.range_bearing_body(body)

    def neighbour_ids(self, stack: AgentStack, odom: Odom) -> tuple[int, ...]:
        return tuple(int(d["id"]) for _, d in self._held(stack, odom.t))

    def input_ages(self, stack: AgentStack, t: float) -> list[float]:
        if stack.detections_t >= 0:
            return [t - stack.detections_t]
        return super().input_ages(stack, t)

    def input_age_max(self, stack: AgentStack, t: float) -> float:
        held = self._held(stack, t)
        return max(0.0, t - min(seen_t for seen_t, _ in held)) if held else -1.0


SENSING_MODES.register("uvdar", UvdarSensing())
