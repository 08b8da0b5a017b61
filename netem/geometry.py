"""Line-of-sight blocking of radio links by the scenario's obstacles. Pure geometry."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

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


def _inside(p: np.ndarray, poly: np.ndarray) -> bool:
    inside = False
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        if (a[1] > p[1]) != (b[1] > p[1]):
            x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            inside ^= bool(p[0] < x)
    return inside


def obstacle_blocker(obstacles: Sequence[dict[str, Any]]) -> Callable[[Point, Point], bool] | None:
    """``blocked(p, q)``: True when the segment p-q crosses any obstacle (circles and
    polygons of ``[world] obstacles``). None when there are no obstacles."""
    if not obstacles:
        return None
    circles = [(np.array(o["circle"][:2], float), float(o["circle"][2])) for o in obstacles
               if "circle" in o]
    polys = [np.array(o["polygon"], float) for o in obstacles if "polygon" in o]

    def blocked(p: Point, q: Point) -> bool:
        a, b = np.asarray(p, float), np.asarray(q, float)
        if any(_segment_hits_circle(a, b, c, r) for c, r in circles):
            return True
        for poly in polys:
            if _inside(a, poly) or _inside(b, poly):
                return True
            if any(_segments_cross(a, b, poly[i], poly[(i + 1) % len(poly)])
                   for i in range(len(poly))):
                return True
        return False

    return blocked
