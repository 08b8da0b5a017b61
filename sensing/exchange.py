"""Exchange mode: agents broadcast their (GNSS) pose on the radio; netem relays it; each
agent ranges and bears its neighbours from their last heard positions and its own odometry."""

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


class ExchangeSensing(SensingMode):
    uses_radio = True

    def world_sensor(self, scenario: Scenario, ids: Sequence[int],
                     rng: np.random.Generator) -> WorldSensor | None:
        return None  # nothing to sense in the world: the radio carries the poses

    def relative(self, stack: AgentStack, odom: Odom
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if not stack.neighbours:
            return np.zeros(0), np.zeros(0)
        table = stack.neighbours
        poses = [table[src].pose for src in sorted(table)]
        xy = np.empty((len(poses), 2))  # by id; two columns filled from lists: no row objects
        xy[:, 0] = [p.x for p in poses]
        xy[:, 1] = [p.y for p in poses]
        return flocking.range_bearing_exchange((odom.x, odom.y), odom.yaw, xy)

    def neighbour_ids(self, stack: AgentStack, odom: Odom) -> tuple[int, ...]:
        return tuple(sorted(stack.neighbours))


SENSING_MODES.register("exchange", ExchangeSensing())
