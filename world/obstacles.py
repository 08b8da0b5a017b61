"""Static obstacles of the world flattened for vectorised occlusion tests (2D, infinite
height), with a pymunk space for bounding-box queries."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymunk
from numpy.typing import NDArray

from emulator.scene import Obstacle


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


def build_obstacles(obstacles: Sequence[Obstacle | Mapping[str, Any]]) -> ObstacleArrays:
    """The arrays of ``obstacles`` (parsed ``world.obstacles``, or entries to parse)."""
    centre: list[NDArray[np.float64]] = []
    bound_r: list[float] = []
    circle_r: list[float] = []
    e_start: list[int] = []
    e_count: list[int] = []
    edges: list[list[float]] = []
    space = pymunk.Space()
    for i, raw in enumerate(obstacles):
        obs = Obstacle.parse(raw, f"world.obstacles[{i}]")
        arr = np.asarray(obs.points, dtype=float)
        if obs.is_circle:
            centre.append(arr[0])
            bound_r.append(obs.radius_m)
            circle_r.append(obs.radius_m)
            e_start.append(len(edges))
            e_count.append(0)
            shape: pymunk.Shape = pymunk.Circle(space.static_body, obs.radius_m, obs.points[0])
        else:
            c = arr.mean(axis=0)
            centre.append(c)
            bound_r.append(float(np.max(np.hypot(*(arr - c).T))))
            circle_r.append(0.0)
            e_start.append(len(edges))
            e_count.append(len(arr))
            nxt = np.roll(arr, -1, axis=0)
            edges.extend(np.hstack([arr, nxt]).tolist())
            # pymunk takes the convex hull; it only serves the bounding-box index here
            shape = pymunk.Poly(space.static_body, list(obs.points))
        shape.obstacle_index = i
        space.add(shape)
    return ObstacleArrays(np.asarray(centre, dtype=float).reshape(-1, 2),
                          np.asarray(bound_r, dtype=float), np.asarray(circle_r, dtype=float),
                          np.asarray(e_start, dtype=np.int64),
                          np.asarray(e_count, dtype=np.int64),
                          np.asarray(edges, dtype=float).reshape(-1, 4), space)
