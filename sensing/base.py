"""What a relative-sensing mode is, and the registry of modes (``sensing.mode``).

A mode owns the three places where sensing differs between runs:

- the **world side**: :meth:`SensingMode.world_sensor` builds the world server's sensor
  (or None), which turns true poses into per-agent detections at its own rate (carried
  by the ``uvdar`` detections message: body-frame positions with covariance) and counts
  the blind pairs the report shows;
- the **agent side**: :meth:`SensingMode.relative` turns what the agent stack holds
  (neighbours heard on the radio, the latest detections) into range and bearing for the
  flocking law, and :meth:`SensingMode.input_ages` / :meth:`SensingMode.input_age_max`
  say how old that input is;
- the **radio**: :attr:`SensingMode.uses_radio` says whether agents broadcast their pose
  and the network emulator (netem) relays it.

Adding a mode is one module that subclasses :class:`SensingMode` and registers an
instance in :data:`SENSING_MODES` (see ``docs/extending.md``), imported by
``sensing/__init__.py``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from emulator.registry import Registry

if TYPE_CHECKING:
    from agent.stack import AgentStack
    from emulator.config import Scenario
    from emulator.protocol import Odom


class WorldSensor(Protocol):
    """The world server's side of a mode (e.g. :class:`world.uvdar.UvdarSensor`)."""

    @property
    def rate_hz(self) -> float:
        """Detection rate; the world publishes detections every round(1 / (rate * frame)) frames."""
        ...

    def observe(self, t: float, ids: Sequence[int], xyz: ArrayLike, yaw: ArrayLike
                ) -> Mapping[int, Sequence[Mapping[str, Any]]]:
        """Detections ``{observer: [{"id", "x", "y", "z", "cov"}]}`` (observer body frame)."""
        ...

    def blind_pairs(self, ids: Sequence[int], xyz: ArrayLike, yaw: ArrayLike,
                    max_range_m: float) -> int:
        """Ordered pairs within ``max_range_m`` the sensor cannot see (for the report)."""
        ...


class SensingMode(ABC):
    """One relative-sensing mode; instances are stateless (state lives in the stack)."""

    #: Agents broadcast their pose on the radio, relayed by netem.
    uses_radio: ClassVar[bool]
    #: The world's UVDAR sensor model senses for it: the ``[uvdar]`` keys mean something
    #: (an experiment refuses a [grid] or variant over them in a cell without UVDAR).
    uses_uvdar: ClassVar[bool] = False

    @abstractmethod
    def world_sensor(self, scenario: Scenario, ids: Sequence[int],
                     rng: np.random.Generator) -> WorldSensor | None:
        """The world's sensor for ``ids`` with its own random stream, or None."""

    @abstractmethod
    def relative(self, stack: AgentStack, odom: Odom
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(range m, bearing rad counter-clockwise from the body x axis) of each
        neighbour the agent senses at ``odom.t``; empty arrays when none."""

    def neighbour_ids(self, stack: AgentStack, odom: Odom) -> tuple[int, ...]:
        """The id of each neighbour :meth:`relative` returns, in its order (what the ref's
        ``used`` lists of those the law used); () when the mode cannot tell (then ``used``
        stays empty)."""
        return ()

    def detected(self, stack: AgentStack, t: float) -> None:
        """A detection message (``stack.detections``) arrived at ``t``; a mode that
        senses by detections keeps what it needs of them here."""

    def input_ages(self, stack: AgentStack, t: float) -> list[float]:
        """Ages (s) of the inputs the agent holds; the smallest is reported."""
        return [t - nb.received_t for nb in stack.neighbours.values()]

    def input_age_min(self, stack: AgentStack, t: float) -> float:
        """The smallest of :meth:`input_ages` (what the ref reports); -1 when none.

        For the radio's table (a mode that keeps the default :meth:`input_ages`) this is
        the age of the newest arrival, without a list: ``t - r`` only falls as ``r``
        grows, in floating point too, so it is the same number."""
        if type(self).input_ages is SensingMode.input_ages:
            return t - stack.newest_received_t() if stack.neighbours else -1.0
        ages = self.input_ages(stack, t)
        return min(ages) if ages else -1.0

    def input_age_max(self, stack: AgentStack, t: float) -> float:
        """Age (s) of the oldest input a control step at ``t`` uses; -1 when none."""
        if not stack.neighbours:
            return -1.0
        oldest = min(nb.pose.t for nb in stack.neighbours.values())
        return max(0.0, t - oldest)  # the max of t - pose.t, as in input_age_min


#: The sensing modes by ``sensing.mode`` name (the config's accepted values).
SENSING_MODES: Registry[SensingMode] = Registry("sensing.mode")


def sensing_mode(scenario: Scenario) -> SensingMode:
    """The registered mode of ``scenario.sensing.mode``."""
    return SENSING_MODES.get(scenario.sensing.mode)
