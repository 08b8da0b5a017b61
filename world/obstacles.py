"""Static obstacles of the world flattened for vectorised occlusion tests (2D, infinite
height), with a pymunk space for bounding-box queries."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymunk
from numpy.typing import NDArray

from emulator.errors import ConfigError


@dataclass(frozen=True)
class ObstacleArrays:
    """Static obstacles, flattened for vectorised tests (all 2D, infinite height)."""

    centre: NDArray[np.float64]  # (M, 2) bounding-circle centre
    bound_r: NDArray[np.float64]  # (M,) bounding-circle radius
    circle_r: NDArray[np.float64]  # (M,) circle radius, 0 for polygons
    edge_start: NDArray[np.int64]  # (M,) first edge of obstacle m in edges (polygons)
    edge_count: NDArray[np.int64]  # (M,) number of edges (0 for circles)
    edges: NDArray[np.float64]  # (E, 4) x1, y1, x2, y2
    space: pymunk.Space  # static shapes, only for bounding-box queries


def build_obstacles(obstacles: Sequence[Mapping[str, Any]]) -> ObstacleArrays:
    centre: list[NDArray[np.float64]] = []
    bound_r: list[float] = []
    circle_r: list[float] = []
    e_start: list[int] = []
    e_count: list[int] = []
    edges: list[list[float]] = []
    space = pymunk.Space()
    for i, obs in enumerate(obstacles):
        if not isinstance(obs, Mapping) or len(obs) != 1 or next(iter(obs)) not in ("circle",
                                                                                  "polygon"):
            raise ConfigError(f"world.obstacles[{i}]: expected {{circle=[x, y, r]}} or "
                              f"{{polygon=[[x, y], ...]}}, got {obs!r}")
        kind, val = next(iter(obs.items()))
        try:
            arr = np.asarray(val, dtype=float)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"world.obstacles[{i}].{kind}: not numbers: {val!r}") from e
        if kind == "circle":
            if arr.shape != (3,) or not np.all(np.isfinite(arr)) or arr[2] <= 0:
                raise ConfigError(f"world.obstacles[{i}].circle: expected [x, y, r] with r > 0, "
                                  f"got {val!r}")
            centre.append(arr[:2])
            bound_r.append(arr[2])
            circle_r.append(arr[2])
            e_start.append(len(edges))
            e_count.append(0)
            shape: pymunk.Shape = pymunk.Circle(space.static_body, float(arr[2]),
                                                (float(arr[0]), float(arr[1])))
        else:
            if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 3 or not np.all(np.isfinite(arr)):
                raise ConfigError(f"world.obstacles[{i}].polygon: expected at least 3 [x, y] "
                                  f"points, got {val!r}")
            c = arr.mean(axis=0)
            centre.append(c)
            bound_r.append(float(np.max(np.hypot(*(arr - c).T))))
            circle_r.append(0.0)
            e_start.append(len(edges))
            e_count.append(len(arr))
            nxt = np.roll(arr, -1, axis=0)
            edges.extend(np.hstack([arr, nxt]).tolist())
            # pymunk takes the convex hull; it only serves the bounding-box index here
            shape = pymunk.Poly(space.static_body, [tuple(p) for p in arr.tolist()])
        shape.obstacle_index = i
        space.add(shape)
    return ObstacleArrays(np.asarray(centre, dtype=float).reshape(-1, 2),
                      np.asarray(bound_r, dtype=float), np.asarray(circle_r, dtype=float),
                      np.asarray(e_start, dtype=np.int64), np.asarray(e_count, dtype=np.int64),
                      np.asarray(edges, dtype=float).reshape(-1, 4), space)

