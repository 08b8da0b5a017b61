"""Typed values of the scenario that are more than a number: obstacles, cameras, partitions.

Each is parsed and checked once, when the scenario loads (``emulator/config.py``), into a
frozen value that every user reads (the world's physics and UVDAR occlusion, netem's
line of sight, the dashboard); ``to_config()`` gives back the TOML/JSON form.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from emulator.errors import ConfigError

Point = tuple[float, float]


def _number(v: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# --- obstacles ----------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Obstacle:
    """A static obstacle of the world, top view (world frame, metres), infinitely tall.

    ``kind`` is ``"circle"`` (``points`` holds the centre, ``radius_m`` the radius) or
    ``"polygon"`` (``points`` holds the vertices in order, at least 3)."""

    kind: str
    points: tuple[Point, ...]
    radius_m: float = 0.0

    @staticmethod
    def parse(raw: Any, path: str = "world.obstacles[0]") -> Obstacle:
        """One ``world.obstacles`` entry, ``{circle=[x, y, r]}`` or ``{polygon=[[x, y], ...]}``;
        ConfigError naming ``path`` otherwise. An Obstacle is returned as it is."""
        if isinstance(raw, Obstacle):
            return raw
        if not isinstance(raw, Mapping) or len(raw) != 1 or next(iter(raw)) not in ("circle",
                                                                                  "polygon"):
            raise ConfigError(f"{path}: expected {{circle=[x, y, r]}} or "
                              f"{{polygon=[[x, y], ...]}}, got {raw!r}")
        kind, val = next(iter(raw.items()))
        if kind == "circle":
            if not (isinstance(val, (list, tuple)) and len(val) == 3
                    and all(_number(v) for v in val) and val[2] > 0):
                raise ConfigError(f"{path}.circle: expected [x, y, r] with r > 0, got {val!r}")
            return Obstacle("circle", ((float(val[0]), float(val[1])),), float(val[2]))
        if not (isinstance(val, (list, tuple)) and len(val) >= 3):
            raise ConfigError(f"{path}.polygon: expected at least 3 [x, y] points, got {val!r}")
        if len(val) > POLYGON_POINTS_MAX:  # its check is quadratic, in every process (a
            # review: 5 000 points took 8.6 s of CPU to load, past run.join_timeout_s)
            raise ConfigError(f"{path}.polygon: {len(val)} points; accepted: 3 to "
                              f"{POLYGON_POINTS_MAX} (a finer outline as several obstacles)")
        for j, p in enumerate(val):
            if not (isinstance(p, (list, tuple)) and len(p) == 2 and all(_number(v) for v in p)):
                raise ConfigError(f"{path}.polygon[{j}]: expected a point [x, y] of two finite "
                                  f"numbers, got {p!r}")
        pts = tuple((float(x), float(y)) for x, y in val)
        crossing = _crossing_edges(pts)
        if crossing is not None:
            a, b = crossing
            what = (f"edges {a} and {b} cross or touch (edge i joins point i to the next)"
                    if a != b else f"edge {a} has no length" if pts[a] == pts[(a + 1) % len(pts)]
                    else "it has no area (its points on one line)")
            raise ConfigError(f"{path}.polygon: {what}; accepted: a simple polygon, its points "
                              "in order around it (concave allowed), with an area")
        return Obstacle("polygon", pts)

    from_config = parse

    @property
    def convex(self) -> bool:
        """A polygon whose turns all go one way (a circle is convex)."""
        if self.is_circle:
            return True
        pts = self.points
        n = len(pts)
        signs = set()
        for i in range(n):
            (ax, ay), (bx, by), (cx, cy) = pts[i], pts[(i + 1) % n], pts[(i + 2) % n]
            cross = (bx - ax) * (cy - by) - (by - ay) * (cx - bx)
            if cross != 0.0:
                signs.add(cross > 0.0)
        return len(signs) <= 1

    def to_config(self) -> dict[str, Any]:
        if self.kind == "circle":
            (x, y), = self.points
            return {"circle": [x, y, self.radius_m]}
        return {"polygon": [[x, y] for x, y in self.points]}

    @property
    def is_circle(self) -> bool:
        return self.kind == "circle"

    def edges(self) -> list[tuple[Point, Point]]:
        """The polygon's edges (vertex i -> i + 1, closing); none for a circle."""
        if self.is_circle:
            return []
        pts = self.points
        return list(zip(pts, pts[1:] + pts[:1], strict=True))

    def contains(self, x: float, y: float, pad_m: float = 0.0) -> bool:
        """Point (x, y) inside, or within ``pad_m`` of it: within ``radius_m + pad_m`` of a
        circle's centre; inside a polygon by the even-odd rule, or within ``pad_m`` of one
        of its edges (until 25 Dec the pad did not apply to polygons: the dashboard left a
        wall thinner than a map cell undrawn)."""
        if self.is_circle:
            cx, cy = self.points[0]
            return math.hypot(x - cx, y - cy) <= self.radius_m + pad_m
        inside = False
        for (x1, y1), (x2, y2) in self.edges():
            if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside
        return inside or (pad_m > 0 and self.edge_distance(x, y) <= pad_m)

    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the obstacle, metres."""
        if self.is_circle:
            (cx, cy), r = self.points[0], self.radius_m
            return cx - r, cy - r, cx + r, cy + r
        xs, ys = [p[0] for p in self.points], [p[1] for p in self.points]
        return min(xs), min(ys), max(xs), max(ys)

    def edge_distance(self, x: float, y: float) -> float:
        """Distance (m) from (x, y) to the nearest edge of a polygon (inf for a circle)."""
        best = math.inf
        for (x1, y1), (x2, y2) in self.edges():
            dx, dy = x2 - x1, y2 - y1
            length2 = dx * dx + dy * dy
            u = 0.0 if length2 == 0 else min(1.0, max(0.0, ((x - x1) * dx + (y - y1) * dy)
                                                      / length2))
            best = min(best, math.hypot(x - (x1 + u * dx), y - (y1 + u * dy)))
        return best


#: vertices of one polygon obstacle at most (its simplicity check tests every pair of edges)
POLYGON_POINTS_MAX = 500


def parse_obstacles(raw: Any, path: str = "world.obstacles") -> tuple[Obstacle, ...]:
    """``world.obstacles``: a list of obstacle entries (see :meth:`Obstacle.parse`)."""
    if not isinstance(raw, (list, tuple)):
        raise ConfigError(f"{path}: expected a list, got {raw!r}")
    return tuple(Obstacle.parse(o, f"{path}[{i}]") for i, o in enumerate(raw))


# --- cameras ------------------------------------------------------------------------------

#: (yaw deg, horizontal FOV deg, vertical FOV deg) of the camera presets (docs/reference.md
#: section 4, docs/uvdar.md).
CAMERA_PRESETS: dict[str, list[list[float]]] = {
    "two_sided": [[70.0, 180.0, 110.0], [-70.0, 180.0, 110.0]],
    "three_sided": [[70.0, 180.0, 110.0], [-70.0, 180.0, 110.0], [180.0, 180.0, 110.0]],
}


@dataclass(frozen=True, slots=True)
class Camera:
    """One fisheye camera: optical axis at ``yaw_deg`` in the body frame (horizontal),
    field ``hfov_deg`` in (0, 360] by ``vfov_deg`` in (0, 180]."""

    yaw_deg: float
    hfov_deg: float
    vfov_deg: float


@dataclass(frozen=True, slots=True)
class CameraSet:
    """``uvdar.cameras``: a preset (``preset`` holds its name) or an explicit list."""

    cameras: tuple[Camera, ...]
    preset: str | None = None

    @staticmethod
    def parse(raw: Any, path: str = "uvdar.cameras") -> CameraSet:
        """A preset name of :data:`CAMERA_PRESETS` or a non-empty list of
        ``[yaw_deg, hfov_deg, vfov_deg]``; ConfigError naming ``path`` otherwise."""
        if isinstance(raw, CameraSet):
            return raw
        if isinstance(raw, str):
            if raw not in CAMERA_PRESETS:
                raise ConfigError(f"{path}: {raw!r} is not accepted; expected one of "
                                  + ", ".join(repr(c) for c in CAMERA_PRESETS)
                                  + " or a list of [yaw_deg, hfov_deg, vfov_deg]")
            return CameraSet(tuple(Camera(*c) for c in CAMERA_PRESETS[raw]), raw)
        if not (isinstance(raw, (list, tuple)) and raw):
            raise ConfigError(f"{path}: expected a preset name or a non-empty list, got {raw!r}")
        cams = []
        for i, cam in enumerate(raw):
            ok = (isinstance(cam, (list, tuple)) and len(cam) == 3
                  and all(_number(v) for v in cam))
            if not ok or not (0 < cam[1] <= 360 and 0 < cam[2] <= 180):
                raise ConfigError(f"{path}[{i}]: expected [yaw_deg, hfov_deg in (0, 360], "
                                  f"vfov_deg in (0, 180]], got {cam!r}")
            cams.append(Camera(float(cam[0]), float(cam[1]), float(cam[2])))
        return CameraSet(tuple(cams))

    def to_config(self) -> str | list[list[float]]:
        if self.preset is not None:
            return self.preset
        return [[c.yaw_deg, c.hfov_deg, c.vfov_deg] for c in self.cameras]


# --- partitions ---------------------------------------------------------------------------

def parse_partitions(raw: Any, path: str = "network.partitions") -> tuple[tuple[int, ...], ...]:
    """``network.partitions``: disjoint groups of agent ids (>= 0), e.g. [[0, 1], [2, 3]].
    Ids need not belong to current agents (one may join later; the scenario checks them
    against ``swarm.n``). ConfigError naming the bad group otherwise."""
    if not isinstance(raw, (list, tuple)):
        raise ConfigError(f"{path}: expected a list of groups of agent ids, "
                          f"e.g. [[0, 1], [2, 3]], got {raw!r}")
    seen: set[int] = set()
    groups: list[tuple[int, ...]] = []
    for i, group in enumerate(raw):
        if not (isinstance(group, (list, tuple)) and all(
                isinstance(a, int) and not isinstance(a, bool) and a >= 0 for a in group)):
            raise ConfigError(f"{path}[{i}]: expected a list of agent ids >= 0, got {group!r}")
        if len(set(group)) != len(group):
            twice = next(a for a in group if group.count(a) > 1)
            raise ConfigError(f"{path}[{i}]: agent {twice} is listed twice in the group; "
                              "accepted: each agent once")
        for a in group:
            if a in seen:
                raise ConfigError(f"{path}[{i}]: agent {a} is in two groups")
            seen.add(a)
        groups.append(tuple(int(a) for a in group))
    return tuple(groups)


def partitions_to_config(groups: Sequence[Sequence[int]]) -> list[list[int]]:
    return [list(g) for g in groups]


def _crossing_edges(pts: Sequence[Point]) -> tuple[int, int] | None:
    """The first two edges of the closed polygon ``pts`` that cross or touch (other than
    neighbours at their shared point); (i, i) for an edge of no length or, (0, 0), a
    polygon of no area."""
    n = len(pts)

    def orient(p: Point, q: Point, r: Point) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    def on(p: Point, q: Point, r: Point) -> bool:  # r on segment pq, given collinear
        return (min(p[0], q[0]) <= r[0] <= max(p[0], q[0])
                and min(p[1], q[1]) <= r[1] <= max(p[1], q[1]))

    def meet(a: Point, b: Point, c: Point, d: Point) -> bool:
        o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
        if ((o1 > 0) != (o2 > 0) and o1 != 0 and o2 != 0
                and (o3 > 0) != (o4 > 0) and o3 != 0 and o4 != 0):
            return True
        return ((o1 == 0 and on(a, b, c)) or (o2 == 0 and on(a, b, d))
                or (o3 == 0 and on(c, d, a)) or (o4 == 0 and on(c, d, b)))

    for i in range(n):
        a, b = pts[i], pts[(i + 1) % n]
        if a == b:
            return (i, i)
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue  # neighbours share a point
            if meet(a, b, pts[j], pts[(j + 1) % n]):
                return (i, j)
    area2 = sum(pts[i][0] * pts[(i + 1) % n][1] - pts[(i + 1) % n][0] * pts[i][1]
                for i in range(n))
    return (0, 0) if area2 == 0.0 else None
