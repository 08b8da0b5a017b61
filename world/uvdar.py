"""UVDAR sensor model: UV LED markers seen by fisheye cameras (docs/reference.md section 4).

Pure and vectorised (docs/architecture.md "Import rules"): numpy arrays, one injected
``numpy.random.Generator``, time passed in as ``t``. No Zenoh, msgpack, clock or logging.
The full model, its parameters and the choices made are in ``docs/uvdar.md``.

Frames: world ENU (x east, y north, z up), headings counter-clockwise from +x (rad).
Detections are in the *observer's body frame*: x forward, y left, z up (m).

Per frame and observer the model does, for every neighbour within the useful range:

1. the 8 markers (2 LEDs on each of the 4 arm tips) are placed from the target's pose;
2. a LED is lit for the observer if the MRS simulator's intensity model
   ``round(max(0, cos theta) * (1.3398 + 31.4704 / (d + 0.0154)**2)) > threshold`` passes;
3. an arm tip (one image point) is seen if one of its LEDs is lit, the tip lies in some
   camera's field of view, and the ray camera -> tip hits no other UAV body (sphere of
   ``body_radius_m``) and no obstacle (vertical prism of a circle or polygon);
4. the visible points of one blinking identity give one detection: bearing with the
   averaged pixel noise, range from the apparent marker separation
   (``sigma_d = d**2 * sigma_theta / baseline``), or, with a single point, a bearing-only
   detection on the ray; a covariance is reported that matches the noise applied.

Spatial queries keep the cost about linear in N at constant density, with no Python loop
over pairs: a uniform grid hash (inside a Verlet list) for neighbour pairs, an azimuth
window search for blocking bodies, a pymunk bounding-box query for obstacles.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from emulator.config import UvdarConfig
from emulator.errors import ConfigError, EmulatorError
from emulator.scene import Obstacle
from emulator.uvdar_cov import COAST_SPEED_MPS, MIN_BASELINE_PX, CovModel, max_range_m, quantize_position
from world.cameras import camera_table, in_fov, in_fov_xyz
from world.detections import UvdarDetections, detections_by_observer, empty_detections
from world.identity import (
    BOUNDARY_RATIO,
    CLASSIFIER_MAX_HZ,
    CLASSIFIER_MIN_HZ,
    FREQUENCIES_PER_TARGET,
    GENERATED_SPAN_HZ,
    REAL_FREQUENCIES_HZ,
    FrequencyClassifier,
    default_frequency_table,
)
from world.obstacles import build_obstacles
from world.spatial import expand, pairs_within, rotate_z
from world.tracker import TRACK_GATE_M, Tracks, filter_frame

__all__ = [  # the sensor, and the names of its parts re-exported from their modules
    "ARM_ANGLES_RAD", "ARM_SIDE", "BOUNDARY_RATIO", "CLASSIFIER_MAX_HZ", "CLASSIFIER_MIN_HZ",
    "COAST_SPEED_MPS", "FREQUENCIES_PER_TARGET", "GENERATED_SPAN_HZ", "INTENSITY_COEFS",
    "LED_SPLAY_RAD", "MIN_BASELINE_PX", "N_ARMS", "REAL_FREQUENCIES_HZ", "TRACK_GATE_M",
    "VERLET_SKIN_M", "FrequencyClassifier", "SensorInputError", "UvdarDetections",
    "UvdarSensor", "camera_table", "default_frequency_table", "detections_by_observer",
    "in_fov", "in_fov_xyz", "pairs_within",
]

# --- constants of the model (docs/uvdar.md explains each) -------------------------------

#: MRS simulator LED intensity model ``c0 + c1 / (d + c2)**2`` [code].
INTENSITY_COEFS: tuple[float, float, float] = (1.3398, 31.4704, 0.0154)
#: Arm directions of the quadrotor in its body frame (x fwd, y left), rad.
ARM_ANGLES_RAD: NDArray[np.float64] = np.radians([45.0, 135.0, 225.0, 315.0])
#: Each arm tip carries 2 LEDs whose horizontal axes point at arm angle -45 and +45 deg,
#: as in the MRS ``quadrotor_twosided`` marker model (axes along body x and y).
LED_SPLAY_RAD: float = math.radians(45.0)
#: Side of each arm: 0 = left (y > 0, first frequency), 1 = right (second frequency).
ARM_SIDE: NDArray[np.int64] = np.array([0, 0, 1, 1])
#: Neighbour-list skin: the pair list is reused until some UAV has moved half of it.
VERLET_SKIN_M: float = 2.0

N_ARMS = 4

#: per observer id, the cameras a fault killed: (C,) bool in ``uvdar.cameras`` order
DeadCameras = Mapping[int, NDArray[np.bool_]]


class SensorInputError(EmulatorError):
    """observe() got inputs it cannot use (unknown ids, wrong shapes, NaN)."""


# A (T, 4) mask of the arm tips is 4 bytes a row: one uint32 each, so a row's count is a
# popcount and "any" a comparison (numpy >= 2; an axis-1 reduction over 4 costs ~10x more)
_POPCOUNT = getattr(np, "bitwise_count", None)


def _per_row(mask: NDArray[np.bool_]) -> NDArray[np.int64]:
    """The True values in each row of a (T, N_ARMS) mask."""
    if _POPCOUNT is None or mask.shape[1:] != (N_ARMS,):
        return np.count_nonzero(mask, axis=1)
    return _POPCOUNT(np.ascontiguousarray(mask).view(np.uint32)).reshape(-1).astype(np.int64)


def _any_per_row(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Rows of a (T, N_ARMS) mask with some True value."""
    if mask.shape[1:] != (N_ARMS,):
        return mask.any(axis=1)
    return np.ascontiguousarray(mask).view(np.uint32).reshape(-1) != 0


# --- the sensor -------------------------------------------------------------------------

class UvdarSensor:
    """The UVDAR model for a whole swarm: every observer's detections of its neighbours.

    cfg: the ``[uvdar]`` section; agent_ids: every UAV that may appear (their order is
    the order of ``cfg.frequencies_hz`` and of the default frequency table); rng: the
    sensor's own random stream; body_radius_m: radius of the sphere that stands for a
    UAV body when it occludes; obstacles: ``[world] obstacles`` (circles, polygons),
    which occlude as vertical prisms."""

    def __init__(self, cfg: UvdarConfig, agent_ids: Sequence[int], rng: np.random.Generator,
                 body_radius_m: float = 0.25,
                 obstacles: Sequence[Obstacle | Mapping[str, Any]] = ()
                 ) -> None:
        self.cfg = cfg
        self._rng = rng
        ids = np.asarray(list(agent_ids), dtype=np.int64).reshape(-1)
        if len(ids) == 0 or len(np.unique(ids)) != len(ids) or np.any(ids < 0):
            raise ConfigError(f"uvdar: agent ids must be distinct and >= 0, got {ids.tolist()}")
        if not (math.isfinite(body_radius_m) and body_radius_m >= 0):
            raise ConfigError(f"vehicle.radius_m: expected a radius >= 0, got {body_radius_m!r}")
        self.agent_ids = ids
        self._index = {int(a): k for k, a in enumerate(ids)}
        self.body_radius_m = float(body_radius_m)
        self.cameras = camera_table(cfg.cameras)
        self.sigma_theta_rad = cfg.pixel_noise_px * cfg.rad_per_px
        self.max_range_m = max_range_m(cfg)
        lo = cfg.min_range_m
        #: bearing-only detections sit at the middle of the useful range, +- its length
        self.bearing_only_range_m = 0.5 * (lo + self.max_range_m)
        self.cov_model = CovModel.from_config(cfg)
        self.bearing_only_sigma_m = self.cov_model.bearing_only_sigma_m

        n = len(ids)
        self.classifier = FrequencyClassifier(default_frequency_table(n))
        if cfg.frequencies_hz:
            if len(cfg.frequencies_hz) < n:
                raise ConfigError(f"uvdar.frequencies_hz: {len(cfg.frequencies_hz)} pairs for "
                                  f"{n} UAVs; give one [left_hz, right_hz] per UAV or none")
            try:
                led_hz = np.asarray(cfg.frequencies_hz[:n], dtype=float).reshape(n, 2)
            except (TypeError, ValueError) as e:
                raise ConfigError(f"uvdar.frequencies_hz: expected [left_hz, right_hz] pairs, "
                                  f"got {cfg.frequencies_hz!r}") from e
        else:
            led_hz = self.classifier.frequencies_hz.reshape(n, 2)
        if not np.all(np.isfinite(led_hz)) or np.any(led_hz <= 0):
            raise ConfigError(f"uvdar.frequencies_hz: expected positive [left_hz, right_hz] "
                              f"pairs, got {led_hz.tolist()}")
        self.led_frequencies_hz = led_hz
        side_target = self.classifier.target(led_hz)  # (n, 2): left, right
        self._side_id = np.where(side_target >= 0, ids[np.clip(side_target, 0, None)], -1)
        same = side_target[:, 0] == side_target[:, 1]
        # image points of one identity form one detection: both sides share group 0 when
        # they classify to the same target, else the right side is group 1
        self._arm_group = np.where(same[:, None], 0, ARM_SIDE[None, :])  # (n, 4)
        self._arm_group0 = self._arm_group == 0
        self._arm_valid = side_target[:, ARM_SIDE] >= 0  # (n, 4): decodable frequency
        group_target = np.stack([side_target[:, 0], np.where(same, -1, side_target[:, 1])], 1)
        #: reported id of each identity group (n, 2), -1 = none
        self.group_id = np.where(group_target >= 0, ids[np.clip(group_target, 0, None)], -1)
        self._obstacles = build_obstacles(obstacles)
        self._tracks = Tracks.empty()
        self._ids_key: tuple[int, ...] | None = None  # the last ids checked, and their rows
        self._ids_cidx = np.zeros(0, dtype=np.int64)
        self._verlet: tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64],
                            NDArray[np.int64]] | None = None

    # -- public helpers --

    @property
    def rate_hz(self) -> float:
        """Detection rate (``cfg.rate_hz``)."""
        return self.cfg.rate_hz

    @property
    def period_s(self) -> float:
        """Detection period 1 / rate_hz (s); the caller calls observe() at this rate."""
        return 1.0 / self.cfg.rate_hz

    def identity(self, agent_id: int) -> tuple[int, int]:
        """The ids the classifier gives agent ``agent_id``'s left and right markers
        (-1: undecodable); equal unless its two frequencies alias to different UAVs."""
        if int(agent_id) not in self._index:
            raise SensorInputError(f"uvdar: unknown agent id {agent_id}; known ids: "
                                   f"{self.agent_ids.tolist()}")
        left, right = self._side_id[self._index[int(agent_id)]]
        return int(left), int(right)

    def blind_pairs(self, ids: Sequence[int], xyz: ArrayLike, yaw: ArrayLike,
                    max_range_m: float, dead: DeadCameras | None = None) -> int:
        """Number of ordered (observer, neighbour) pairs within ``max_range_m`` (3D)
        whose neighbour centre is in no camera's field of view (the blind spot), ignoring
        occlusion and intensity. ``dead``: per observer id, its cameras a fault killed
        (C,) bool: its pairs count in no live camera's field."""
        cidx, pos, psi = self._check_inputs(ids, xyz, yaw)
        radius = float(max_range_m)
        reach = self.max_range_m + self.body_radius_m + self.cfg.led_radius_m
        if 0 < radius <= reach:  # the sensor's neighbour list holds every such pair: filter it
            o, t = self._neighbour_list(cidx, pos, reach)
            rel = pos[t] - pos[o]
            x, y, z = rel[:, 0], rel[:, 1], rel[:, 2]
            within = np.flatnonzero((x * x + z * z) + y * y <= radius * radius)
            o, t = o[within], t[within]
        else:
            o, t = pairs_within(pos, radius)
        if len(o) == 0:
            return 0
        u = rotate_z(pos[t] - pos[o], -psi[o])
        visible = in_fov_xyz(u[:, 0], u[:, 1], u[:, 2], self.cameras)
        if dead:
            self._kill_cameras(visible, self.agent_ids[cidx][o], dead, u[:, 0], u[:, 1], u[:, 2])
        return int(np.count_nonzero(~visible))

    def _kill_cameras(self, visible: NDArray[np.bool_], observer: NDArray[np.int64],
                      dead: DeadCameras, x: NDArray[np.float64], y: NDArray[np.float64],
                      z: NDArray[np.float64]) -> None:
        """In place: ``visible`` rows (directions x, y, z in the observer's body frame,
        any trailing shape) of an observer with dead cameras keep only what its live
        cameras see."""
        for i, mask in dead.items():
            rows = np.flatnonzero(observer == i)
            if len(rows) == 0 or not mask.any():
                continue
            if mask.all():
                visible[rows] = False
            else:
                visible[rows] &= in_fov_xyz(x[rows], y[rows], z[rows], self.cameras[~mask])

    # -- the model --

    def observe(self, t: float, ids: Sequence[int], xyz: ArrayLike, yaw: ArrayLike
                ) -> dict[int, list[dict[str, Any]]]:
        """Detections for every observer at time ``t`` (s).

        ids (n,) UAVs present; xyz (n, 3) true positions (m, world); yaw (n,) true
        headings (rad). Returns ``{observer_id: [{"id", "x", "y", "z", "cov"}]}`` with
        positions in the observer's body frame (m) and ``cov`` a row-major 3x3 (m^2) as a
        tuple of 9 floats; every observer in ``ids`` has an entry (possibly empty).
        With ``cfg.filter`` the tracker emulation applies (confirmation, coasting)."""
        return detections_by_observer(self.observe_arrays(t, ids, xyz, yaw), ids)

    def observe_arrays(self, t: float, ids: Sequence[int], xyz: ArrayLike, yaw: ArrayLike,
                       dead: DeadCameras | None = None) -> UvdarDetections:
        """:meth:`observe` as arrays (rows grouped by observer, in ``ids`` order), for a
        caller that encodes without building per-detection dicts. ``dead``: per observer
        id, its cameras a fault killed ((C,) bool, in ``cfg.cameras`` order): their
        image points do not exist, so neither the measurements nor the tracker have them
        (a track coasts, as with a target gone from view)."""
        det = self.measure(ids, xyz, yaw, dead)
        if self.cfg.filter:
            _, pos, psi = self._check_inputs(ids, xyz, yaw)
            det = self._filter(float(t), ids, pos, psi, det)
        return det

    def measure(self, ids: Sequence[int], xyz: ArrayLike, yaw: ArrayLike,
                dead: DeadCameras | None = None) -> UvdarDetections:
        """Raw detections of one frame as arrays (no filter); see :class:`UvdarDetections`.
        Draws from the sensor's generator, so it advances the random stream. ``dead``:
        as :meth:`observe_arrays`."""
        cidx, pos, psi = self._check_inputs(ids, xyz, yaw)
        ids_arr = self.agent_ids[cidx]
        cfg = self.cfg
        big_r = self.body_radius_m
        led_r = cfg.led_radius_m
        reach = self.max_range_m + big_r + led_r
        po, pt = self._neighbour_list(cidx, pos, reach)
        # Vectors are kept as one array per axis ("structure of arrays"): numpy's loops over
        # a trailing axis of 2 or 3 cost more than the arithmetic. Every value is the same
        # IEEE operation, in the same order, as the (k, 3) form (einsum's 3-term dot product
        # adds x, then z, then y: written out here as (x x + z z) + y y).
        px, py, pz = pos[:, 0], pos[:, 1], pos[:, 2]
        rx, ry, rz = px[pt] - px[po], py[pt] - py[po], pz[pt] - pz[po]  # observer -> neighbour
        dist = np.sqrt((rx * rx + rz * rz) + ry * ry)
        near = np.flatnonzero(dist <= reach)
        if len(near) == 0:
            return empty_detections()
        if len(near) < len(po):
            po, pt, rx, ry, rz, dist = (po[near], pt[near], rx[near], ry[near], rz[near],
                                        dist[near])
        tgt = np.flatnonzero((dist <= self.max_range_m) & (dist > 0))
        if len(tgt) == 0:
            return empty_detections()
        to, tt = po[tgt], pt[tgt]

        # markers: arm-tip directions (T, 4); the rays camera -> tip w (T, 4), z (T, 1)
        arm_yaw = psi[:, None] + ARM_ANGLES_RAD[None, :]
        ax, ay = np.cos(arm_yaw)[tt], np.sin(arm_yaw)[tt]
        tx, ty, tz = rx[tgt], ry[tgt], rz[tgt]
        wx = tx[:, None] + led_r * ax
        wy = ty[:, None] + led_r * ay
        wz = tz[:, None]
        r = np.sqrt((wx * wx + wz * wz) + wy * wy)
        # intensity: LED axes at arm +- LED_SPLAY_RAD; with A = cos(arm, ray to camera) and
        # B = the cross component, the two LEDs have cos(theta) = cos(s) A -+ sin(s) B, so
        # the brighter one has cos(s) A + sin(s) |B|
        along = -(ax * wx + ay * wy) / r
        across = (ay * wx - ax * wy) / r
        cos_best = math.cos(LED_SPLAY_RAD) * along + math.sin(LED_SPLAY_RAD) * np.abs(across)
        c0, c1, c2 = INTENSITY_COEFS
        intensity = np.round(np.maximum(cos_best, 0.0) * (c0 + c1 / (r + c2) ** 2))
        lit = intensity > cfg.intensity_threshold  # (T, 4): some LED of the tip is lit
        # field of view, in the observer's body frame
        cos_psi, sin_psi = np.cos(psi), np.sin(psi)  # per UAV, then per pair (the same values)
        co, so = cos_psi[to][:, None], sin_psi[to][:, None]
        bx = co * wx + so * wy
        by = co * wy - so * wx
        ct = cidx[tt]  # the targets' rows in the sensor's tables
        in_view = in_fov_xyz(bx, by, wz, self.cameras)
        if dead:  # a fault's dead cameras see no point
            self._kill_cameras(in_view, ids_arr[to], dead, bx, by,
                               np.broadcast_to(wz, bx.shape))
        seen = lit & in_view & self._arm_valid[ct]
        seen &= ~self._occluded_by_bodies(po, pt, (rx, ry, rz), tgt, (wx, wy, wz), seen)
        if len(self._obstacles.bound_r):
            rel_t = np.column_stack([tx, ty, tz])
            w = np.stack([wx, wy, np.broadcast_to(wz, wx.shape)], axis=2)
            seen &= ~self._occluded_by_obstacles(pos, to, rel_t, w, seen)

        # one detection per (target pair, identity group) with >= 1 visible point
        m0 = _per_row(seen & self._arm_group0[ct])  # groups are 0 or 1
        m = np.stack([m0, _per_row(seen) - m0], 1)
        gid = self.group_id[ct]  # (T, 2)
        has = (m >= 1) & (gid >= 0)
        drow, dgrp = np.nonzero(has)  # row-major: by observer, target, group
        if len(drow) == 0:
            return empty_detections()
        npts = m[drow, dgrp]
        # the centres in the observer's body frame (rotate_z by -yaw)
        od = to[drow]
        c, s = cos_psi[od], -sin_psi[od]  # cos(-a) = cos(a), sin(-a) = -sin(a): exact
        vx, vy = tx[drow], ty[drow]
        return self._measurements(ids_arr[od], gid[drow, dgrp], ids_arr[tt[drow]],
                                  (c * vx - s * vy, s * vx + c * vy, tz[drow]), npts)

    # -- internals --

    def _check_inputs(self, ids: Sequence[int], xyz: ArrayLike, yaw: ArrayLike
                      ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        key = tuple(int(i) for i in ids)
        cached = key == self._ids_key  # the same UAVs as last call (every frame but a change)
        if cached:
            cidx = self._ids_cidx
        else:
            try:
                cidx = np.array([self._index[i] for i in key], dtype=np.int64)
            except KeyError as e:
                raise SensorInputError(f"uvdar: unknown agent id {e.args[0]}; known ids: "
                                       f"{self.agent_ids.tolist()}") from e
        pos = np.asarray(xyz, dtype=float)
        psi = np.asarray(yaw, dtype=float).reshape(-1)
        n = len(cidx)
        if pos.shape != (n, 3) or psi.shape != (n,):
            raise SensorInputError(f"uvdar: expected xyz ({n}, 3) and yaw ({n},) for {n} ids, "
                                   f"got {pos.shape} and {psi.shape}")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(psi))):
            raise SensorInputError("uvdar: xyz and yaw must be finite")
        if not cached:
            if len(np.unique(cidx)) != n:
                raise SensorInputError(f"uvdar: ids must be distinct, got {list(key)}")
            self._ids_key, self._ids_cidx = key, cidx
        return cidx, pos, psi

    def _neighbour_list(self, cidx: NDArray[np.int64], pos: NDArray[np.float64], reach: float
                        ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Candidate pairs (i, j) that include every pair within ``reach``, sorted by i
        then j: a Verlet list with a skin of VERLET_SKIN_M, rebuilt when the set of UAVs
        changes or one has moved more than half the skin. Only a cost saving: the caller
        filters by the exact distance, so the result does not depend on the cache."""
        v = self._verlet
        if len(cidx) < 2:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty
        if v is not None and np.array_equal(v[0], cidx):
            moved = pos - v[1]
            if float(np.max(np.einsum("ij,ij->i", moved, moved))) <= (VERLET_SKIN_M / 2) ** 2:
                return v[2], v[3]
        i, j = pairs_within(pos, reach + VERLET_SKIN_M)
        self._verlet = (cidx.copy(), pos.copy(), i, j)
        return i, j

    def _occluded_by_bodies(self, po: NDArray[np.int64], pt: NDArray[np.int64],
                            rel: tuple[NDArray[np.float64], ...], tgt: NDArray[np.int64],
                            w: tuple[NDArray[np.float64], ...], seen: NDArray[np.bool_]
                            ) -> NDArray[np.bool_]:
        """(T, 4): the ray camera -> tip passes through another UAV's body sphere.

        rel: (x, y, z) of every pair's observer -> neighbour vector (P,) each; w: (x, y, z)
        of the rays camera -> tip of the target pairs, (T, 4), (T, 4), (T, 1).

        Candidate blockers of a target pair are the observer's other neighbours (all
        within ``reach``) whose 2D distance to the bundle of rays (the centre segment
        widened by the LED radius, ``s = R + r_led``) is under ``s``. A blocker at 2D
        distance ``d_q`` can only be that close if the target's azimuth is within
        ``asin(s / d_q)`` of its own (anywhere if ``d_q < s``), so each blocker looks up
        its window in the observer's azimuth-sorted list of targets (searchsorted): a few
        candidates per blocker instead of all pairs of neighbours."""
        big_r = self.body_radius_m
        occ = np.zeros(seen.shape, dtype=bool)
        rows = np.flatnonzero(_any_per_row(seen))  # target pairs with something to hide
        if big_r <= 0 or len(rows) == 0:
            return occ
        spread = big_r + self.cfg.led_radius_m
        two_pi = 2.0 * math.pi
        rx, ry, rz = rel
        dist2d = np.hypot(rx, ry)
        azim = np.arctan2(ry, rx) + math.pi  # [0, 2 pi]
        # (a blocker overlapping the observer, d_q < s, may hide anything: whole circle)
        half = np.where(dist2d > spread, np.arcsin(np.minimum(1.0, spread / np.maximum(
            dist2d, spread))), math.pi)
        # every pair sorted by (observer, azimuth); observers' key ranges are 2 pi + 1 wide
        # and 2 pi + 1 apart, so no window (half <= pi) reaches another observer's range
        span = 4.0 * math.pi + 2.0
        key = po * span + azim
        order = np.argsort(key, kind="stable")
        row_of_pair = np.full(len(po), -1, dtype=np.int64)
        row_of_pair[tgt[rows]] = rows
        targets = order[row_of_pair[order] >= 0]  # target pairs, in key order
        t_key = key[targets]
        # blockers queried in key order too: searchsorted is much faster on sorted queries
        q_key, q_half = key[order], half[order]
        lo = np.searchsorted(t_key, q_key - q_half, side="left")
        hi = np.searchsorted(t_key, q_key + q_half, side="right")
        q_az = azim[order]
        base = po[order] * span
        wrap_lo = np.flatnonzero(q_az - q_half < 0)  # the window continues below 2 pi
        wrap_hi = np.flatnonzero(q_az + q_half > two_pi)  # ... and above 0
        lo = np.concatenate([lo, np.searchsorted(
            t_key, base[wrap_lo] + q_az[wrap_lo] - q_half[wrap_lo] + two_pi, side="left"),
            np.searchsorted(t_key, base[wrap_hi], side="left")])
        hi = np.concatenate([hi, np.searchsorted(t_key, base[wrap_lo] + two_pi, side="right"),
                             np.searchsorted(t_key, base[wrap_hi] + q_az[wrap_hi] + q_half[wrap_hi]
                                             - two_pi, side="right")])
        query = np.concatenate([order, order[wrap_lo], order[wrap_hi]])
        q_row, idx = expand(lo, np.maximum(hi - lo, 0))
        blk = query[q_row]
        trow = row_of_pair[targets[idx]]
        pair = tgt[trow]
        ax, ay = rx[pair], ry[pair]  # observer -> target centre
        bx, by = rx[blk], ry[blk]  # observer -> candidate blocker
        s = np.clip((ax * bx + ay * by) / (ax * ax + ay * ay), 0.0, 1.0)
        ox, oy = bx - s * ax, by - s * ay
        close = ox * ox + oy * oy < spread * spread
        close &= pt[blk] != pt[pair]
        trow, blk = trow[close], blk[close]
        if len(trow) == 0:
            return occ
        # exact: sphere (centre c, radius R) vs segment 0 -> w for each arm tip, in 3D
        cx, cy, cz = rx[blk][:, None], ry[blk][:, None], rz[blk][:, None]  # (K, 1)
        wx, wy, wz = w[0][trow], w[1][trow], w[2][trow]  # (K, 4), (K, 4), (K, 1)
        s = np.clip(((cx * wx + cz * wz) + cy * wy) / ((wx * wx + wz * wz) + wy * wy), 0.0, 1.0)
        ox, oy, oz = cx - s * wx, cy - s * wy, cz - s * wz
        hit = (ox * ox + oz * oz) + oy * oy < big_r * big_r
        k_idx, arm = np.nonzero(hit)
        occ[trow[k_idx], arm] = True
        return occ

    def _occluded_by_obstacles(self, pos: NDArray[np.float64], to: NDArray[np.int64],
                               rel_t: NDArray[np.float64], w: NDArray[np.float64],
                               seen: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """(T, 4): the ray camera -> tip crosses an obstacle (2D, obstacles are prisms).

        Candidates per observer come from pymunk's bounding-box index (one query per
        observer); exact tests are vectorised."""
        ob = self._obstacles
        occ = np.zeros(seen.shape, dtype=bool)
        rows = np.flatnonzero(_any_per_row(seen))
        if len(rows) == 0:
            return occ
        reach = self.max_range_m + self.cfg.led_radius_m
        observers = np.unique(to[rows])
        cand_start = np.zeros(int(to.max()) + 1, dtype=np.int64)
        cand_count = np.zeros(int(to.max()) + 1, dtype=np.int64)
        flat: list[int] = []
        no_filter = pymunk.ShapeFilter()
        for o in observers.tolist():
            x, y = float(pos[o, 0]), float(pos[o, 1])
            shapes = ob.space.bb_query(pymunk.BB(x - reach, y - reach, x + reach, y + reach),
                                       no_filter)
            cand_start[o] = len(flat)
            cand_count[o] = len(shapes)
            flat.extend(sorted(s.obstacle_index for s in shapes))
        if not flat:
            return occ
        flat_arr = np.asarray(flat, dtype=np.int64)
        obs = to[rows]
        row_of, ci = expand(cand_start[obs], cand_count[obs])
        trow, oi = rows[row_of], flat_arr[ci]
        # prefilter: obstacle bounding circle vs the ray bundle around the centre segment
        a = rel_t[trow, :2]
        b = ob.centre[oi] - pos[to[trow], :2]
        s = np.clip(np.einsum("ij,ij->i", a, b) / np.einsum("ij,ij->i", a, a), 0.0, 1.0)
        off = b - s[:, None] * a
        near = np.einsum("ij,ij->i", off, off) < (ob.bound_r[oi] + self.cfg.led_radius_m) ** 2
        trow, oi = trow[near], oi[near]
        if len(trow) == 0:
            return occ
        # circles: segment 0 -> w (2D) closer than r to the centre
        is_c = ob.circle_r[oi] > 0
        if np.any(is_c):
            cr, co = trow[is_c], oi[is_c]
            ww = w[cr][..., :2]  # (K, 4, 2)
            c = (ob.centre[co] - pos[to[cr], :2])[:, None, :]
            s = np.clip(np.einsum("kaj,kaj->ka", np.broadcast_to(c, ww.shape), ww)
                        / np.einsum("kaj,kaj->ka", ww, ww), 0.0, 1.0)
            off2 = c - s[..., None] * ww
            hit = np.einsum("kaj,kaj->ka", off2, off2) < ob.circle_r[co][:, None] ** 2
            k_idx, arm = np.nonzero(hit)
            occ[cr[k_idx], arm] = True
        # polygons: segment 0 -> w properly crosses one of the edges
        if np.any(~is_c):
            pr, po_ = trow[~is_c], oi[~is_c]
            row_of, ei = expand(ob.edge_start[po_], ob.edge_count[po_])
            er = pr[row_of]
            origin = pos[to[er], :2]
            e1 = ob.edges[ei, 0:2] - origin
            e2 = ob.edges[ei, 2:4] - origin
            ww = w[er][..., :2]  # (K, 4, 2)

            def cross(u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
                return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

            d1 = cross(ww, e1[:, None, :])
            d2 = cross(ww, e2[:, None, :])
            edge = (e2 - e1)[:, None, :]
            d3 = cross(edge, -e1[:, None, :])
            d4 = cross(edge, ww - e1[:, None, :])
            hit = (d1 * d2 < 0) & (d3 * d4 < 0)
            k_idx, arm = np.nonzero(hit)
            occ[er[k_idx], arm] = True
        return occ

    def _measurements(self, observer: NDArray[np.int64], rid: NDArray[np.int64],
                      source: NDArray[np.int64], u: tuple[NDArray[np.float64], ...],
                      npts: NDArray[np.int64]) -> UvdarDetections:
        """Noisy estimates from true body-frame centres u (x, y, z, each (k,)) seen as
        npts points.

        Bearing: the pose fit knows the marker model, so it recovers the centre's
        direction; what remains is the pixel noise of the points, averaged:
        sigma_b = sigma_theta / sqrt(npts) per angular axis. Range (npts >= 2): first-order
        error of the apparent separation, sigma_d = d**2 * sigma_theta / baseline. One point:
        no range; the detection sits on the measured ray at ``bearing_only_range_m`` with
        sigma ``bearing_only_sigma_m`` along the ray."""
        cfg = self.cfg
        sig = self.sigma_theta_rad
        ux, uy, uz = u
        d = np.sqrt((ux * ux + uz * uz) + uy * uy)
        ex, ey, ez = ux / d, uy / d, uz / d
        noise = self._rng.standard_normal((len(d), 4))
        n1, n2, n3 = noise[:, 1], noise[:, 2], noise[:, 3]
        # transverse noise: a 3D Gaussian projected on the plane across the ray, i.e. an
        # isotropic 2D Gaussian of sigma_b on the azimuth and elevation axes
        dot = (n1 * ex + n3 * ez) + n2 * ey
        sig_b = sig / np.sqrt(npts)
        fx = ex + sig_b * (n1 - dot * ex)
        fy = ey + sig_b * (n2 - dot * ey)
        fz = ez + sig_b * (n3 - dot * ez)
        norm = np.sqrt((fx * fx + fz * fz) + fy * fy)
        direction = np.empty((len(d), 3))
        direction[:, 0], direction[:, 1], direction[:, 2] = fx / norm, fy / norm, fz / norm
        ranged = npts >= 2
        d_meas = np.where(ranged, d + d * d * sig / cfg.baseline_m * noise[:, 0],
                          self.bearing_only_range_m)
        # nothing under min_range_m: a ranged estimate by its range, a one-point detection
        # (no range) by the UAV's distance (a review: a neighbour 1.07 m away, seen as one
        # point, was reported 10.88 m away)
        keep = np.where(ranged, d_meas >= cfg.min_range_m, d >= cfg.min_range_m) & (d_meas > 0)
        if not keep.all():
            direction, d_meas, ranged, sig_b = (direction[keep], d_meas[keep], ranged[keep],
                                                sig_b[keep])
            observer, rid, source, npts = observer[keep], rid[keep], source[keep], npts[keep]
        # published on the 1 mm grid, with the covariance the estimator can compute from its
        # own estimate (not the truth): emulator.uvdar_cov, which the log reader calls too
        xyz = quantize_position(d_meas[:, None] * direction)
        age = np.zeros(len(xyz))
        return UvdarDetections(observer, rid, source, xyz,
                               self.cov_model.covariance(xyz, npts, age), npts, ranged, age)

    def _filter(self, t: float, ids: Sequence[int], pos: NDArray[np.float64],
                psi: NDArray[np.float64], det: UvdarDetections) -> UvdarDetections:
        """The tracker emulation (:func:`world.tracker.filter_frame`) on this frame."""
        self._tracks, out = filter_frame(self._tracks, self.cfg, t, ids, pos, psi, det)
        return out
