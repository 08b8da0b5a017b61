"""Tracker emulation of the real UVDAR pipeline (uvdar_kalman) [code]: association of
detections to world-frame tracks, confirmation and coasting."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from emulator.config import UvdarConfig
from emulator.uvdar_cov import CovModel, quantize_age, quantize_position
from world.detections import UvdarDetections, empty_detections
from world.spatial import expand, rotate_z

#: Filter emulation: a detection joins the nearest track of the same id within this gate.
TRACK_GATE_M: float = 3.0


@dataclass(frozen=True)
class Tracks:
    """Filter state: one row per track (world frame)."""

    observer: NDArray[np.int64]
    id: NDArray[np.int64]
    source: NDArray[np.int64]
    pos: NDArray[np.float64]  # (K, 3)
    updates: NDArray[np.int64]
    last_t: NDArray[np.float64]
    n_points: NDArray[np.int64]

    @staticmethod
    def empty() -> Tracks:
        z = np.zeros(0, dtype=np.int64)
        return Tracks(z, z, z, np.zeros((0, 3)), z, np.zeros(0), z)

    def update(self, t: float, observer: NDArray[np.int64], rid: NDArray[np.int64],
               source: NDArray[np.int64], pos: NDArray[np.float64], n_points: NDArray[np.int64], coast_s: float) -> Tracks:
        """Associate this frame's detections to tracks and return the new state.

        A detection joins the nearest live track of the same (observer, id) within
        TRACK_GATE_M (each track takes at most one detection per frame); otherwise it
        starts a new track. Tracks older than ``coast_s`` are dropped."""
        alive = (t - self.last_t) <= coast_s
        old = Tracks(*(getattr(self, f)[alive] for f in TRACK_FIELDS))
        k_old, k_new = len(old.observer), len(observer)
        match = np.full(k_new, -1, dtype=np.int64)
        if k_old and k_new:
            # candidate (detection, track) pairs with the same key, nearest first
            key_old = old.observer * (1 << 31) + old.id
            key_new = observer * (1 << 31) + rid
            order = np.argsort(key_old, kind="stable")
            lo = np.searchsorted(key_old[order], key_new, side="left")
            hi = np.searchsorted(key_old[order], key_new, side="right")
            drow, ti = expand(lo, hi - lo)
            ti = order[ti]
            gap = np.linalg.norm(old.pos[ti] - pos[drow], axis=1)
            ok = gap <= TRACK_GATE_M
            drow, ti, gap = drow[ok], ti[ok], gap[ok]
            # greedy by distance; ties broken by detection then track order (deterministic)
            taken_track = np.zeros(k_old, dtype=bool)
            for k in np.lexsort((ti, drow, gap)).tolist():
                dr, tk = int(drow[k]), int(ti[k])
                if match[dr] < 0 and not taken_track[tk]:
                    match[dr] = tk
                    taken_track[tk] = True
        updates = old.updates.copy()
        last_t = old.last_t.copy()
        tpos, tsrc = old.pos.copy(), old.source.copy()
        tpts = old.n_points.copy()
        m = match >= 0
        mt = match[m]
        updates[mt] += 1
        last_t[mt] = t
        tpos[mt] = pos[m]
        tsrc[mt] = source[m]
        tpts[mt] = n_points[m]
        new = ~m
        n_new = int(new.sum())
        return Tracks(np.concatenate([old.observer, observer[new]]),
                      np.concatenate([old.id, rid[new]]),
                      np.concatenate([tsrc, source[new]]),
                      np.concatenate([tpos, pos[new]]),
                      np.concatenate([updates, np.ones(n_new, dtype=np.int64)]),
                      np.concatenate([last_t, np.full(n_new, t)]),
                      np.concatenate([tpts, n_points[new]]))


TRACK_FIELDS = ("observer", "id", "source", "pos", "updates", "last_t", "n_points")


def filter_frame(tracks: Tracks, cfg: UvdarConfig, t: float, ids: Sequence[int],
                 pos: NDArray[np.float64], psi: NDArray[np.float64], det: UvdarDetections
                 ) -> tuple[Tracks, UvdarDetections]:
    """One frame of the tracker emulation: (new tracks, published detections).

    Tracker emulation of the real pipeline (uvdar_kalman) [code]: a track is
    published after ``confirm_updates`` measurements and coasts ``coast_s`` after its
    last one. Tracks live in the world frame (the real filter uses the observer's
    odometry; here its true pose), so a coasting neighbour stays where it was last
    seen while the observer moves; its published covariance is that of a detection at its
    current body-frame position grown by (COAST_SPEED_MPS * age)**2 (emulator.uvdar_cov)."""
    row = {int(i): k for k, i in enumerate(ids)}
    orow = np.array([row[o] for o in det.observer.tolist()], dtype=np.int64)
    pos_w = pos[orow] + rotate_z(det.xyz, psi[orow])
    tr = tracks.update(t, det.observer, det.id, det.source, pos_w, det.n_points,
                       cfg.coast_s)
    present = np.isin(tr.observer, np.asarray(list(ids), dtype=np.int64))
    show = present & (tr.updates >= cfg.confirm_updates) & (t - tr.last_t <= cfg.coast_s)
    k = np.flatnonzero(show)
    if len(k) == 0:
        return tr, empty_detections()
    okr = np.array([row[o] for o in tr.observer[k].tolist()], dtype=np.int64)
    age = quantize_age(t - tr.last_t[k])
    xyz = quantize_position(rotate_z(tr.pos[k] - pos[okr], -psi[okr]))
    order = np.lexsort((tr.id[k], okr))
    k, xyz, age = k[order], xyz[order], age[order]
    npts = tr.n_points[k]
    cov = CovModel.from_config(cfg).covariance(xyz, npts, age)
    return tr, UvdarDetections(tr.observer[k], tr.id[k], tr.source[k], xyz, cov, npts,
                               npts >= 2, age)

