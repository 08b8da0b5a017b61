"""Line-of-sight blocking of radio links by the scenario's obstacles. Pure geometry over
the typed obstacles of ``emulator/scene.py``."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from emulator.scene import Obstacle, parse_obstacles

Point = tuple[float, float]


def _segment_hits_circle(a: np.ndarray, b: np.ndarray, c: np.ndarray, r: float) -> bool:
    ab = b - a
    denom = float(ab @ ab)
    s = 0.0 if denom == 0 else float(np.clip((c - a) @ ab / denom, 0.0, 1.0))
    return float(np.hypot(*(a + s * ab - c))) < r


def _cross(o: np.ndarray, p: np.ndarray, q: np.ndarray) -> float:
    return float((p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0]))


def _segments_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> bool:
    d1, d2 = _cross(c, d, a), _cross(c, d, b)
    d3, d4 = _cross(a, b, c), _cross(a, b, d)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def obstacle_blocker(obstacles: Sequence[Obstacle | Mapping[str, Any]]
                     ) -> Callable[[Point, Point], bool] | None:
    """``blocked(p, q)``: True when the segment p-q crosses any obstacle (circles and
    polygons of the parsed ``[world] obstacles``, or entries to parse). None when there
    are no obstacles."""
    if not obstacles:
        return None
    obstacles = parse_obstacles(obstacles)
    circles = [(np.array(o.points[0], float), o.radius_m) for o in obstacles if o.is_circle]
    polys = [(o, np.array(o.points, float)) for o in obstacles if not o.is_circle]

    def blocked(p: Point, q: Point) -> bool:
        a, b = np.asarray(p, float), np.asarray(q, float)
        if any(_segment_hits_circle(a, b, c, r) for c, r in circles):
            return True
        for o, poly in polys:
            if o.contains(float(a[0]), float(a[1])) or o.contains(float(b[0]), float(b[1])):
                return True
            if any(_segments_cross(a, b, poly[i], poly[(i + 1) % len(poly)])
                   for i in range(len(poly))):
                return True
        return False

    return blocked
