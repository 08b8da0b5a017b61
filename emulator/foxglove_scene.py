"""Foxglove views of a run: pure functions from swarm messages to Foxglove messages.

:class:`FoxgloveFeed` takes the messages of a run in order (``truth``, ``ref``, ``event``)
and returns the Foxglove messages they produce, as ``(topic, json-able dict)`` pairs
(``feed``) or as their compact JSON bytes (``feed_encoded``, what the log writes; the
scene then comes from :class:`SceneEncoder`'s kept fragments, the same bytes):

- ``/scene`` ``foxglove.SceneUpdate`` at 10 Hz of sim time: one entity ``uav/<K>`` per live
  UAV (arrow at its pose and heading, id label, coloured by mission state), ``dp/<K>`` its
  D_p disc (a flat transparent cylinder; a separate entity, so the 3D panel toggles it),
  ``links/<K>`` the neighbour links its last control step used (``ref.used``: the
  senders of the held poses in pose exchange, the detections' ids in UVDAR), ``fov/<K>`` the UVDAR cameras' fields of view and the blind sector (UVDAR only),
  ``obstacles`` once per frame; entities of a UAV that left the truth are deleted;
- ``/tf`` ``foxglove.FrameTransforms``: ``world -> uav_<K>`` with the same timing;
- ``/events`` ``foxglove.Log``: every event;
- ``/order`` a plain JSON object (psi, neighbour counts) for the Plot panel.

Schemas are Foxglove's published JSON schemas, vendored by ``scripts/update-foxglove-schemas``
from the pinned npm package (``emulator/foxglove_schemas/VERSION``). No I/O here except
reading those files; time comes from the messages.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence, Set
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

from emulator.config import Scenario
from emulator.metrics import headings, order_parameter
from emulator.protocol import Event, Message, Ref, Truth

SCENE_TOPIC, TF_TOPIC, EVENTS_TOPIC, ORDER_TOPIC = "/scene", "/tf", "/events", "/order"
INPUT_TYPES = ("truth", "ref", "event")  # the message types the feed reads
SCENE_PERIOD_S = 0.1  # 10 Hz of sim time
WORLD_FRAME = "world"

# topic -> (schema name, vendored file or None for our own plain JSON schema)
CHANNELS: dict[str, tuple[str, str | None]] = {
    SCENE_TOPIC: ("foxglove.SceneUpdate", "SceneUpdate.json"),
    TF_TOPIC: ("foxglove.FrameTransforms", "FrameTransforms.json"),
    EVENTS_TOPIC: ("foxglove.Log", "Log.json"),
    ORDER_TOPIC: ("swarmemu.order", None),
}

ORDER_SCHEMA: dict[str, Any] = {
    "title": "swarmemu.order", "type": "object",
    "required": ["t", "psi", "alive", "neighbours"],
    "properties": {
        "t": {"type": "number", "description": "sim time (s)"},
        "psi": {"type": "number", "description": "order parameter of the live UAVs' headings"},
        "alive": {"type": "integer", "description": "live UAVs"},
        "neighbours": {"type": "object", "description": "'<K>' -> neighbours perceived in its "
                       "control step answering the frame before; a UAV the world asked "
                       "nothing then (frozen, restarting, without odometry) or not heard "
                       "yet is left out", "additionalProperties": {"type": "integer"}},
        "neighbours_mean": {"type": "number", "description": "over `neighbours` (absent "
                            "when it is empty)"},
        "neighbours_min": {"type": "integer", "description": "over `neighbours` (absent "
                           "when it is empty)"},
    },
}

# RGBA by mission state (a fault, when the event says so, overrides it)
STATE_COLOURS: dict[str, tuple[float, float, float, float]] = {
    "idle": (0.6, 0.6, 0.6, 1.0), "takeoff": (0.2, 0.6, 1.0, 1.0),
    "hover": (0.2, 0.8, 0.8, 1.0), "swarming": (0.1, 0.8, 0.2, 1.0),
    "stopped": (1.0, 0.8, 0.1, 1.0), "landing": (0.8, 0.5, 0.1, 1.0),
    "landed": (0.4, 0.4, 0.4, 1.0), "lost": (0.25, 0.25, 0.25, 1.0),
}
FAULT_COLOUR = (1.0, 0.1, 0.1, 1.0)
UNKNOWN_COLOUR = (0.9, 0.9, 0.9, 1.0)

_LOG_LEVELS = {"info": 2, "join": 2, "fault": 3, "collision": 3, "invalid": 3, "lost": 4}


@cache
def schema(topic: str) -> dict[str, Any]:
    """The JSON schema written for ``topic`` (Foxglove's own for its types)."""
    _, filename = CHANNELS[topic]
    if filename is None:
        return ORDER_SCHEMA
    text = resources.files("emulator.foxglove_schemas").joinpath(filename).read_text()
    return json.loads(text)


def schema_version() -> str:
    """``@foxglove/schemas@X.Y.Z`` of the vendored schemas."""
    text = resources.files("emulator.foxglove_schemas").joinpath("VERSION").read_text()
    return text.splitlines()[0]


def stamp(t_s: float) -> dict[str, int]:
    ns = max(0, int(round(t_s * 1e9)))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _colour(rgba: Sequence[float]) -> dict[str, float]:
    return {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]}


#: the scene is a view of the truth (which the log keeps in full): its positions are drawn
#: to the centimetre and its headings to about 0.01 degree, to keep the log small
POSITION_DECIMALS = 2
QUAT_DECIMALS = 4


def _quat_yaw(yaw_rad: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": round(math.sin(yaw_rad / 2.0), QUAT_DECIMALS),
            "w": round(math.cos(yaw_rad / 2.0), QUAT_DECIMALS)}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    return {"position": _point(x, y, z), "orientation": _quat_yaw(yaw)}


def _point(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": round(x, POSITION_DECIMALS), "y": round(y, POSITION_DECIMALS),
            "z": round(z, POSITION_DECIMALS)}


def _line(points: list[dict[str, float]], rgba: Sequence[float], kind: int,
          thickness_m: float = 0.05) -> dict[str, Any]:
    return {"type": kind, "pose": _pose(), "thickness": thickness_m, "scale_invariant": False,
            "points": points, "color": _colour(rgba), "colors": [], "indices": []}


LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2


def _entity(t_s: float, frame_id: str, ident: str, **prims: list[dict[str, Any]]) -> dict[str, Any]:
    ent: dict[str, Any] = {"timestamp": stamp(t_s), "frame_id": frame_id, "id": ident,
                           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                           "metadata": [], "arrows": [], "cubes": [], "spheres": [],
                           "cylinders": [], "lines": [], "triangles": [], "texts": [],
                           "models": []}
    ent.update(prims)
    return ent


def _arc(radius_m: float, start_rad: float, end_rad: float, z_m: float, segments: int,
         centre: bool) -> list[dict[str, float]]:
    pts = [_point(0.0, 0.0, z_m)] if centre else []
    for i in range(segments + 1):
        a = start_rad + (end_rad - start_rad) * i / segments
        pts.append(_point(radius_m * math.cos(a), radius_m * math.sin(a), z_m))
    if centre:
        pts.append(_point(0.0, 0.0, z_m))
    return pts


@dataclass(frozen=True)
class SceneSetup:
    """What the scene draws from the scenario (validated config)."""

    d_p_m: float
    obstacles: tuple  # ({"circle": [x, y, r]} | {"polygon": [[x, y], ...]}, ...)
    cameras_rad: tuple[tuple[float, float], ...]  # (yaw, horizontal FOV); empty: no UVDAR
    body_m: float = 0.5  # arrow length of a UAV
    order_of_motion: bool = False  # psi over directions of motion (flocking.virtual_heading)
    camera_names: tuple[str, ...] = ()  # of cameras_rad, as a uvdar fault names them

    @classmethod
    def from_scenario(cls, sc: Scenario) -> SceneSetup:
        from emulator.faults import camera_names

        cams: tuple[tuple[float, float], ...] = ()
        names: tuple[str, ...] = ()
        if sc.sensing.mode == "uvdar":
            cams = tuple((math.radians(c.yaw_deg), math.radians(c.hfov_deg))
                         for c in sc.uvdar.cameras.cameras)
            names = camera_names(sc.uvdar.cameras)
        return cls(d_p_m=sc.flocking.d_p_m, cameras_rad=cams,
                   obstacles=tuple(o.to_config() for o in sc.world.obstacles),
                   order_of_motion=sc.flocking.virtual_heading, camera_names=names)

    def dead_cameras(self, params: Mapping[str, Any]) -> frozenset[int]:
        """The cameras (indices of cameras_rad) a uvdar fault with ``params`` kills: the
        named ones; none named, or ``blind``: all (docs/faults.md)."""
        named = params.get("cameras") or ()
        if params.get("blind") or not named:
            return frozenset(range(len(self.cameras_rad)))
        return frozenset(self.camera_names.index(n) for n in named
                         if isinstance(n, str) and n in self.camera_names)


def blind_sectors(cameras_rad: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """Body-frame bearing intervals (start, end) in rad, start in [-pi, pi), covered by no
    camera's horizontal field of view."""
    step = math.radians(0.5)
    n = int(round(2 * math.pi / step))

    def seen(a: float) -> bool:
        for yaw, hfov in cameras_rad:
            d = (a - yaw + math.pi) % (2 * math.pi) - math.pi
            if abs(d) <= hfov / 2 + 1e-9:
                return True
        return False

    flags = [seen(-math.pi + i * step) for i in range(n)]
    if all(flags):
        return []
    if not any(flags):
        return [(-math.pi, math.pi)]
    start = next(i for i in range(n) if flags[i] and not flags[(i + 1) % n]) + 1
    out: list[tuple[float, float]] = []
    i = 0
    while i < n:
        j = (start + i) % n
        if not flags[j]:
            k = i
            while k < n and not flags[(start + k) % n]:
                k += 1
            a0 = -math.pi + j * step - step / 2
            out.append((a0, a0 + (k - i) * step))
            i = k
        else:
            i += 1
    return out


def scene_update(t_s: float, truth: Truth, setup: SceneSetup, states: Mapping[int, str],
                 links: Mapping[int, Sequence[int]], faulty: Mapping[int, str],
                 gone: Sequence[int],
                 dead: Mapping[int, frozenset[int]] | None = None) -> dict[str, Any]:
    """One ``foxglove.SceneUpdate``: every live UAV of ``truth`` and the static scene; the
    entities of the UAVs in ``gone`` deleted. ``dead``: per UAV, its cameras a uvdar
    fault has killed (drawn grey; the blind sectors are the live cameras')."""
    dead = dead or {}
    ents: list[dict[str, Any]] = []
    pos = {i: (truth.x[n], truth.y[n], truth.z[n]) for n, i in enumerate(truth.ids)}
    # each UAV's point, rounded once: it recurs in every neighbour's link lines (the same
    # dict in several lists; nothing mutates it)
    point = {i: _point(*p) for i, p in pos.items()}
    blind = blind_sectors(setup.cameras_rad) if setup.cameras_rad else []
    for i in truth.ids:
        ents.extend(_uav_entities(t_s, i, states.get(i, ""), faulty, setup))
        used = [j for j in links.get(i, ()) if j in pos and j != i]
        pts = [point[i], *(point[j] for j in used)]
        ents.append(_links_entity(t_s, i, _link_line(pts, _link_indices(len(pts)))
                                  if used else None))
        if setup.cameras_rad:
            off = dead.get(i, frozenset())
            ents.append(_fov_entity(t_s, i, setup, _blind_of(setup, off) if off else blind,
                                    off))
    ents.append(_obstacles_entity(t_s, setup))
    return {"deletions": _deletions(t_s, gone), "entities": ents}


def _uav_entities(t_s: float, i: int, state: str, faulty: Mapping[int, str],
                  setup: SceneSetup) -> list[dict[str, Any]]:
    """UAV ``i``'s arrow and label (``uav/<i>``), its state row (``state/<i>``) and its
    D_p disc (``dp/<i>``): they change only with its state or fault."""
    if state == "lost":  # lost wins over its faults (a crash never ends): grey, and why
        rgba = STATE_COLOURS["lost"]
        label = f"{i} lost" + (f" ({faulty[i]})" if i in faulty else "")
    else:
        rgba = FAULT_COLOUR if i in faulty else STATE_COLOURS.get(state, UNKNOWN_COLOUR)
        label = (f"{i}" + (f" {state}" if state else "")
                 + (f" FAULT {faulty[i]}" if i in faulty else ""))
    # drawn in the UAV's own frame (placed by /tf): the scene does not repeat the pose
    arrow = {"pose": _pose(), "shaft_length": setup.body_m * 0.6,
             "shaft_diameter": 0.08, "head_length": setup.body_m * 0.4,
             "head_diameter": 0.2, "color": _colour(rgba)}
    text = {"pose": _pose(0.0, 0.0, 0.5), "billboard": True, "font_size": 14.0,
            "scale_invariant": True, "color": _colour(rgba), "text": label}
    meta = [{"key": "state", "value": state}, {"key": "fault", "value": faulty.get(i, "")}]
    uav = _entity(t_s, f"uav_{i}", f"uav/{i}", arrows=[arrow], texts=[text], metadata=meta)
    uav["frame_locked"] = True
    # the same state in the world frame, for a table of the UAVs (docs/foxglove-layout.json)
    state_row = _entity(t_s, WORLD_FRAME, f"state/{i}", metadata=meta)
    disc = {"pose": _pose(), "size": _point(2 * setup.d_p_m, 2 * setup.d_p_m, 0.01),
            "bottom_scale": 1.0, "top_scale": 1.0, "color": _colour((rgba[0], rgba[1], rgba[2], 0.12))}
    return [uav, state_row, _entity(t_s, f"uav_{i}", f"dp/{i}", cylinders=[disc])]


def _link_indices(n_points: int) -> list[int]:
    """A line list through indices: the UAV's point (0) to each neighbour's (the neighbour
    count squared is the scene's largest term at 100 UAVs)."""
    return [v for n in range(1, n_points) for v in (0, n)]


def _link_line(points: Any, indices: Any) -> dict[str, Any]:
    line = _line(points, (0.3, 0.7, 1.0, 0.6), LINE_LIST, 0.03)
    line["indices"] = indices
    return line


def _links_entity(t_s: float, i: int, line: dict[str, Any] | None) -> dict[str, Any]:
    return _entity(t_s, WORLD_FRAME, f"links/{i}", lines=[line] if line is not None else [])


#: a live camera's field of view, and a dead one's (a uvdar fault), in the scene
FOV_COLOUR, DEAD_FOV_COLOUR = (0.6, 0.3, 1.0, 0.7), (0.5, 0.5, 0.5, 0.35)


def _blind_of(setup: SceneSetup, dead: frozenset[int]) -> list[tuple[float, float]]:
    """The blind sectors of a UAV whose cameras ``dead`` see nothing."""
    return blind_sectors([c for n, c in enumerate(setup.cameras_rad) if n not in dead])


def _fov_entity(t_s: float, i: int, setup: SceneSetup, blind: Sequence[tuple[float, float]],
                dead: frozenset[int] = frozenset()) -> dict[str, Any]:
    r = min(setup.d_p_m, 3.0)
    lines = [_line(_arc(r, cy - hf / 2, cy + hf / 2, 0.0, 12, True),
                   DEAD_FOV_COLOUR if n in dead else FOV_COLOUR, LINE_STRIP, 0.02)
             for n, (cy, hf) in enumerate(setup.cameras_rad)]
    lines += [_line(_arc(setup.d_p_m, a0, a1, 0.0, 4, True), (1.0, 0.2, 0.2, 0.8),
                    LINE_STRIP, 0.03) for a0, a1 in blind]
    return _entity(t_s, f"uav_{i}", f"fov/{i}", lines=lines)


def _obstacles_entity(t_s: float, setup: SceneSetup) -> dict[str, Any]:
    obstacles: list[dict[str, Any]] = []
    for obs in setup.obstacles:
        if "circle" in obs:
            cx, cy, cr = obs["circle"]
            obstacles.append({"pose": _pose(cx, cy, 1.5), "size": _point(2 * cr, 2 * cr, 3.0),
                              "bottom_scale": 1.0, "top_scale": 1.0,
                              "color": _colour((0.55, 0.45, 0.35, 0.8))})
    polys = [_line([_point(float(px), float(py), 0.0) for px, py in obs["polygon"]],
                   (0.55, 0.45, 0.35, 1.0), LINE_LOOP, 0.1)
             for obs in setup.obstacles if "polygon" in obs]
    return _entity(t_s, WORLD_FRAME, "obstacles", cylinders=obstacles, lines=polys)


def _deletions(t_s: float, gone: Sequence[int]) -> list[dict[str, Any]]:
    return [{"timestamp": stamp(t_s), "type": 0, "id": f"{p}/{i}"}
            for i in gone for p in ("uav", "state", "dp", "links", "fov")]


#: the JSON every Foxglove channel of the log is written in (compact, ASCII)
JSON = json.JSONEncoder(separators=(",", ":"), check_circular=False)
_AT_ZERO = '{"timestamp":{"sec":0,"nsec":0}'  # how an entity made at t = 0 starts
_POINTS, _INDICES = JSON.encode("\x00points"), JSON.encode("\x00indices")  # placeholders


class SceneEncoder:
    """:func:`scene_update` as JSON text, character for character ``JSON.encode`` of it,
    without building it: an entity's text after its timestamp is kept per UAV (and per
    state and fault) and the link lines are filled into a kept template, so a frame
    costs its positions and its links, not ~400 entities' dicts (at 100 UAVs: ~240 kB of
    JSON a frame, ~38 ms to build and encode as dicts on this project's machine)."""

    def __init__(self, setup: SceneSetup) -> None:
        self.setup = setup
        self.blind = blind_sectors(setup.cameras_rad) if setup.cameras_rad else []
        self._uav: dict[tuple[int, str, bool, str], list[str]] = {}
        self._links: dict[int, tuple[str, str, str, str]] = {}
        self._fov: dict[tuple[int, frozenset[int]], str] = {}
        self._indices: dict[int, str] = {}
        self._obstacles = self._after_stamp(_obstacles_entity(0.0, setup))

    @staticmethod
    def _after_stamp(entity: dict[str, Any]) -> str:
        text = JSON.encode(entity)
        if not text.startswith(_AT_ZERO):  # the entity's first key is its timestamp
            raise ValueError(f"not an entity at t = 0: {text[:60]}")
        return text[len(_AT_ZERO):]

    def _link_template(self, i: int) -> tuple[str, str, str, str]:
        text = self._after_stamp(_links_entity(0.0, i, _link_line(
            "\x00points", "\x00indices")))
        head, rest = text.split(_POINTS)
        mid, tail = rest.split(_INDICES)
        return head, mid, tail, self._after_stamp(_links_entity(0.0, i, None))

    def encode(self, t_s: float, truth: Truth, states: Mapping[int, str],
               links: Mapping[int, Sequence[int]], faulty: Mapping[int, str],
               gone: Sequence[int], dead: Mapping[int, frozenset[int]] | None = None) -> str:
        dead = dead or {}
        stamp_text = '{"timestamp":' + JSON.encode(stamp(t_s))
        pos = {i: (truth.x[n], truth.y[n], truth.z[n]) for n, i in enumerate(truth.ids)}
        points: dict[int, str] = {}

        def point(i: int) -> str:
            text = points.get(i)
            if text is None:
                text = points[i] = JSON.encode(_point(*pos[i]))
            return text

        parts: list[str] = []
        for i in truth.ids:
            state = states.get(i, "")
            key = (i, state, i in faulty, faulty.get(i, ""))
            rests = self._uav.get(key)
            if rests is None:
                rests = self._uav[key] = [self._after_stamp(e) for e in
                                          _uav_entities(0.0, i, state, faulty, self.setup)]
            parts.extend(stamp_text + r for r in rests)
            template = self._links.get(i)
            if template is None:
                template = self._links[i] = self._link_template(i)
            used = [j for j in links.get(i, ()) if j in pos and j != i]
            if used:
                n = len(used) + 1
                indices = self._indices.get(n)
                if indices is None:
                    indices = self._indices[n] = JSON.encode(_link_indices(n))
                head, mid, tail, _ = template
                parts.append(stamp_text + head + "[" + ",".join([point(i), *map(point, used)])
                             + "]" + mid + indices + tail)
            else:
                parts.append(stamp_text + template[3])
            if self.setup.cameras_rad:
                off = dead.get(i, frozenset())
                fov = self._fov.get((i, off))
                if fov is None:
                    fov = self._fov[(i, off)] = self._after_stamp(_fov_entity(
                        0.0, i, self.setup, _blind_of(self.setup, off) if off else self.blind,
                        off))
                parts.append(stamp_text + fov)
        parts.append(stamp_text + self._obstacles)
        return ('{"deletions":' + JSON.encode(_deletions(t_s, gone)) + ',"entities":['
                + ",".join(parts) + "]}")


def frame_transforms(t_s: float, truth: Truth) -> dict[str, Any]:
    return {"transforms": [
        {"timestamp": stamp(t_s), "parent_frame_id": WORLD_FRAME, "child_frame_id": f"uav_{i}",
         "translation": _point(truth.x[n], truth.y[n], truth.z[n]),
         "rotation": _quat_yaw(truth.yaw[n])}
        for n, i in enumerate(truth.ids)]}


def log_message(ev: Event) -> dict[str, Any]:
    return {"timestamp": stamp(ev.t), "level": _LOG_LEVELS.get(ev.kind, 2),
            "message": ev.text, "name": f"{ev.kind}" + (f"/uav{ev.id}" if ev.id >= 0 else ""),
            "file": "", "line": 0}


def order_message(t_s: float, truth: Truth, neighbours: Mapping[int, int],
                  of_motion: bool = False, lost: Set[int] = frozenset()) -> dict[str, Any]:
    """psi over every UAV in the truth (the report's); ``alive``: those no ``lost`` event
    named (a crashed UAV's body stays in the truth until it lands); ``neighbours`` and its
    mean and minimum: of those with a count in ``neighbours``, the answer drawn for this
    frame. A review: a UAV whose answer was never heard (a bridge attached after it froze)
    counted 0, and a frozen one its last count, in the mean and the minimum; now a UAV
    without an answer this frame is left out, and with none at all the mean and the
    minimum are left out too (a gap in the plot, not a swarm of 0 neighbours)."""
    counts = {str(i): int(neighbours[i]) for i in truth.ids
              if i not in lost and i in neighbours}
    vals = list(counts.values())
    psi = order_parameter(headings(truth, of_motion)) if truth.ids else 0.0
    out: dict[str, Any] = {"t": t_s, "psi": round(psi, 6),
                           "alive": sum(1 for i in truth.ids if i not in lost),
                           "neighbours": counts}
    if vals:
        out["neighbours_mean"] = sum(vals) / len(vals)
        out["neighbours_min"] = min(vals)
    return out


#: refs kept per agent for frames to come (answers to the newest truth's frame or later):
#: one or two in a run; a bound for a truth stream that stopped while refs go on
PENDING_REFS_KEPT = 16


class FoxgloveFeed:
    """Messages of a run in, Foxglove messages out (10 Hz of sim time for the scene).

    The frame of truth k draws each agent as of its newest ref fed so far that answers an
    earlier frame (``ref.k < truth.k``: ref k-1 in lockstep, whose reference brought it to
    frame k's pose): its state, links and neighbour count. A ref of frame k or later is
    kept for the frames after it, so the scene does not depend on whether a ref came before
    or after the truth (the recorder feeds its log order, the live bridge its arrival order
    across subscriber threads)."""

    def __init__(self, setup: SceneSetup, period_s: float = SCENE_PERIOD_S) -> None:
        self.setup = setup
        self.period_s = period_s
        self.states: dict[int, str] = {}
        self.links: dict[int, tuple[int, ...]] = {}
        self.neighbours: dict[int, int] = {}
        self.faulty: dict[int, str] = {}
        self._faults: dict[int, dict[int, str]] = {}  # per UAV, its active faults by id
        self._dead: dict[int, dict[int, frozenset[int]]] = {}  # per UAV, uvdar fault -> cams
        self.dead: dict[int, frozenset[int]] = {}  # per UAV, the cameras its faults killed
        self.lost: set[int] = set()  # named by a `lost` event (a crashed body still falls)
        self.drawn: set[int] = set()
        self.next_t: float | None = None
        self._encoder: SceneEncoder | None = None
        self._pending: dict[int, list[Ref]] = {}  # per agent, refs not usable yet
        self._used_k: dict[int, int] = {}  # per agent, k of the ref drawn

    def feed(self, msg: Message) -> list[tuple[str, dict[str, Any]]]:
        if isinstance(msg, Ref):
            pending = self._pending.setdefault(msg.id, [])
            pending.append(msg)
            if len(pending) > PENDING_REFS_KEPT:
                del pending[0]
            return []
        if isinstance(msg, Event):
            data = msg.data if isinstance(msg.data, dict) else {}
            if msg.kind == "fault" and msg.id >= 0:
                self._fault_event(msg.id, msg.text, data)
            elif msg.kind == "fault" and data.get("kind") == "partition":
                # a fault on the whole swarm (its event names no agent): every agent its
                # groups list is drawn with it, as the dashboard lists it on every row
                for a in data.get("targets") or ():
                    if type(a) is int and a >= 0:
                        self._fault_event(a, msg.text, data)
            if msg.id >= 0 and msg.kind == "lost":
                self.lost.add(msg.id)  # drawn as lost while its body is in the truth
            elif msg.id >= 0 and msg.kind == "join":
                self.lost.discard(msg.id)
            return [(EVENTS_TOPIC, log_message(msg))]
        if isinstance(msg, Truth):
            return self.frame(msg)
        return []

    def _fault_event(self, i: int, text: str, data: Mapping[str, Any]) -> None:
        """A fault event of UAV ``i``: its label's faults, and its dead cameras."""
        fid, phase = data.get("fault"), data.get("phase")
        active = self._faults.setdefault(i, {})
        cams = self._dead.setdefault(i, {})
        if isinstance(fid, int) and phase in ("start", "end"):
            # each fault by its id, named by its kind: the end of one leaves the
            # UAV's others (a review: any end cleared them all)
            if phase == "end":
                active.pop(fid, None)
                cams.pop(fid, None)
            else:
                active.setdefault(fid, str(data.get("kind", "fault"))[:20])
                params = data.get("params")
                if data.get("kind") == "uvdar" and isinstance(params, dict):
                    cams[fid] = self.setup.dead_cameras(params)
        elif text.startswith(("cleared", "end")):
            active.clear()
            cams.clear()
        else:
            active[-1 - len(active)] = text.split(":")[0][:40]
        if active:
            self.faulty[i] = "+".join(active.values())[:40]
        else:
            self.faulty.pop(i, None)
        dead = frozenset().union(*cams.values())
        if dead:
            self.dead[i] = dead
        else:
            self.dead.pop(i, None)

    def feed_encoded(self, msg: Message) -> list[tuple[str, bytes]]:
        """:meth:`feed` with each message as its ``JSON`` bytes (what the log writes); the
        scene from a :class:`SceneEncoder`, the same bytes without its dicts."""
        if isinstance(msg, Truth):
            return self._frame(msg, encoded=True)
        return [(topic, JSON.encode(obj).encode()) for topic, obj in self.feed(msg)]

    def frame(self, truth: Truth) -> list[tuple[str, dict[str, Any]]]:
        return self._frame(truth, encoded=False)

    def _use_refs_before(self, k: int, asked: Set[int]) -> None:
        """Each agent's newest pending ref answering a frame before ``k`` becomes the one
        drawn (unless an older frame's); the refs of frame ``k`` on stay pending. An agent
        not in ``asked`` (truth ``k``'s alive) has no answer drawn."""
        for i in self.lost:  # its last answers are not what it does now (a body falls)
            self._pending.pop(i, None)
            self.states[i], self.links[i] = "lost", ()
            self.neighbours.pop(i, None)
        # a UAV the world asks nothing of this frame (frozen, restarting, without
        # odometry) answers nothing: its last answer's state, links and count are stale,
        # and a bridge attached after it went silent never heard them. A review: /order
        # kept a frozen UAV's 39-s-old count in its mean and minimum while its links were
        # blanked, and a late bridge counted it 0 where the log counted 2. Both now draw
        # no answer for it (no state, links or count) until an answer to a frame it was
        # asked in comes; its refs from before the silence are forgotten.
        for i in set(self.states) | set(self._pending):
            if i in asked or i in self.lost:
                continue
            self.states.pop(i, None)
            self.links.pop(i, None)
            self.neighbours.pop(i, None)
            pending = self._pending.get(i)
            if pending:
                self._pending[i] = [r for r in pending if r.k >= k]
        for i, pending in self._pending.items():
            if not pending:
                continue
            newest: Ref | None = None
            later: list[Ref] = []
            for r in pending:
                if r.k >= k:
                    later.append(r)
                elif newest is None or r.k >= newest.k:
                    newest = r
            if newest is not None and newest.k >= self._used_k.get(i, -1):
                self._used_k[i] = newest.k
                self.states[i] = newest.state
                # who its last control step used (ref.used); a log from before refs
                # listed them: the senders of the poses it received
                used = newest.used if newest.used or not newest.neighbours else newest.rx_src
                self.links[i] = tuple(sorted(set(used)))
                self.neighbours[i] = newest.neighbours
            self._pending[i] = later

    def _frame(self, truth: Truth, encoded: bool) -> list[tuple[str, Any]]:
        # a UAV the world asks nothing of this frame (not in truth.alive) draws no answer;
        # empty: nobody (every UAV frozen), not everybody
        self._use_refs_before(truth.k, set(truth.alive))
        live = set(truth.ids)
        gone = sorted(self.drawn - live)
        if self.next_t is None:
            # the first frame due is the first on the grid of the period from t = 0, so
            # a feed that starts mid-run (a bridge attached late) draws the frames the
            # log draws (a review: it drew from its own first truth on, off the
            # log's 10 Hz grid when run.frame_s < 0.1)
            n = math.ceil(truth.t / self.period_s - 1e-6)
            self.next_t = n * self.period_s
        due = truth.t >= self.next_t - 1e-9
        if not due and not gone:
            return []
        if due:
            self.next_t = max(self.next_t + self.period_s, truth.t + self.period_s / 2)
        self.drawn = live
        tf = frame_transforms(truth.t, truth)
        order = order_message(truth.t, truth, self.neighbours, self.setup.order_of_motion,
                              self.lost)
        if encoded:
            if self._encoder is None:
                self._encoder = SceneEncoder(self.setup)
            scene = self._encoder.encode(truth.t, truth, self.states, self.links,
                                         self.faulty, gone, self.dead)
            return [(SCENE_TOPIC, scene.encode()), (TF_TOPIC, JSON.encode(tf).encode()),
                    (ORDER_TOPIC, JSON.encode(order).encode())]
        return [(SCENE_TOPIC, scene_update(truth.t, truth, self.setup, self.states,
                                           self.links, self.faulty, gone, self.dead)),
                (TF_TOPIC, tf), (ORDER_TOPIC, order)]
