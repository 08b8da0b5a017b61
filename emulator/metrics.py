"""Metrics of a run (REFERENCE.md section 5; thesis section 5.2), pure functions.

The same functions serve the live report (from the truth stream the launcher hears)
and ``swarmemu report`` (from the MCAP file alone), so both agree by construction.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike


def order_parameter(headings: ArrayLike) -> float:
    """Order psi = |sum_j exp(i eta_j)| / N over UAV headings (eq. 5.1/5.2). 0 for no UAV."""
    h = np.asarray(headings, dtype=float).reshape(-1)
    if h.size == 0:
        return 0.0
    return float(np.hypot(np.sum(np.cos(h)), np.sum(np.sin(h))) / h.size)


def steady_state(psi: Sequence[float], window: int = 100) -> float:
    """True mean of the last ``window`` samples (mu, eq. 5.3 corrected)."""
    tail = np.asarray(psi[-window:], dtype=float)
    return float(tail.mean()) if tail.size else 0.0


def thesis_steady_state(psi: Sequence[float], window: int = 100) -> float:
    """The thesis's own formula: the sum of the last ``window + 1`` samples divided by
    ``window`` (why it reports 1.0097). Reported beside the true mean, never instead."""
    return float(np.sum(np.asarray(psi[-(window + 1):], dtype=float)) / window)


def settling_time(psi: Sequence[float], mu: float, dt_s: float = 1.0,
                  fraction: float = 0.95) -> float:
    """t*: the time from which psi stays >= fraction * mu to the end (sample k at k*dt_s);
    0 if every sample is; else the time just after the last sample below."""
    below = np.nonzero(np.asarray(psi, dtype=float) < fraction * mu)[0]
    return 0.0 if below.size == 0 else float((below[-1] + 1) * dt_s)


def pairwise_distances(xy: ArrayLike) -> np.ndarray:
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    diff = p[:, None, :] - p[None, :, :]
    return np.hypot(diff[..., 0], diff[..., 1])


def groups(xy: ArrayLike, link_range_m: float) -> int:
    """Number of connected groups when UAVs within ``link_range_m`` are linked."""
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    n = len(p)
    if n == 0:
        return 0
    adj = pairwise_distances(p) <= link_range_m
    seen = np.zeros(n, dtype=bool)
    count = 0
    for start in range(n):
        if seen[start]:
            continue
        count += 1
        stack = [start]
        seen[start] = True
        while stack:
            i = stack.pop()
            for j in np.nonzero(adj[i] & ~seen)[0]:
                seen[j] = True
                stack.append(int(j))
    return count


@dataclass
class TruthFrame:
    """The part of a truth message metrics need."""

    k: int
    t: float
    ids: tuple[int, ...]
    x: tuple[float, ...]
    y: tuple[float, ...]
    z: tuple[float, ...]
    yaw: tuple[float, ...]
    vx: tuple[float, ...]
    vy: tuple[float, ...]
    phase: str
    blind_pairs: int = 0


class TruthDigest:
    """sha256 over the ground-truth stream: frame index and float64 state, in frame order."""

    def __init__(self) -> None:
        self._h = hashlib.sha256()

    def update(self, f: TruthFrame) -> None:
        self._h.update(np.int64(f.k).tobytes())
        self._h.update(np.asarray(f.ids, dtype=np.int64).tobytes())
        self._h.update(np.asarray([f.x, f.y, f.z, f.yaw, f.vx, f.vy], dtype=np.float64).tobytes())

    def hexdigest(self) -> str:
        return self._h.hexdigest()


@dataclass
class RunMetrics:
    """Accumulates the science metrics frame by frame (streaming: works on any log length)."""

    link_range_m: float
    collision_distance_m: float
    start_phase: str = "swarming"
    #: swarming time of the run: the frame at exactly t_start + duration_s (where ``stop``
    #: takes effect) still closes the series, so 240 s give 241 samples (k = 0..240)
    duration_s: float | None = None
    digest: TruthDigest = field(default_factory=TruthDigest)
    order_series: list[list[float]] = field(default_factory=list)
    min_distance_m: float = math.inf
    collisions: int = 0
    frames: int = 0
    first_t: float | None = None
    last_t: float = 0.0
    _t_start: float | None = None
    _t_end: float | None = None
    _last_swarm: TruthFrame | None = None
    _contact: set[tuple[int, int]] = field(default_factory=set)
    _next_sample: int = 0
    blind_frames: int = 0
    swarm_frames: int = 0

    def add(self, f: TruthFrame) -> None:
        self.frames += 1
        self.digest.update(f)
        if self.first_t is None:
            self.first_t = f.t
        self.last_t = f.t
        xy = np.column_stack([f.x, f.y]) if f.ids else np.zeros((0, 2))
        dist = pairwise_distances(xy)
        iu = np.triu_indices(len(f.ids), 1)
        # pairs keyed (lower id, higher id), so a reordered ids list is the same contact
        now_contact = {tuple(sorted((f.ids[i], f.ids[j]))) for i, j in zip(*iu, strict=True)
                       if dist[i, j] < self.collision_distance_m}
        self.collisions += len(now_contact - self._contact)
        self._contact = now_contact
        swarming = f.phase == self.start_phase or (
            self.duration_s is not None and self._t_start is not None
            and f.t <= self._t_start + self.duration_s + 1e-9)
        if swarming:
            self.swarm_frames += 1
            self.blind_frames += f.blind_pairs > 0
            if self._t_start is None:
                self._t_start = f.t
            if len(iu[0]):
                self.min_distance_m = min(self.min_distance_m, float(dist[iu].min()))
            # psi at 1 Hz from the start of swarming, zero-order hold of the latest frame
            while self._t_start + self._next_sample <= f.t + 1e-9:
                # a sample time that fell between frames (missing frames) holds the previous one
                sample_t = self._t_start + self._next_sample
                held = (self._last_swarm if sample_t < f.t - 1e-9 and self._last_swarm is not None
                        else f)
                self.order_series.append([float(self._next_sample), order_parameter(held.yaw)])
                self._next_sample += 1
            self._last_swarm = f
            self._t_end = f.t

    def result_start_s(self) -> float | None:
        """Sim time of the first swarming frame (order sample 0), None before it."""
        return self._t_start

    def result(self) -> dict[str, object]:
        psi = [p for _, p in self.order_series]
        mu = steady_state(psi)
        last = self._last_swarm
        return {
            "order_steady_state": mu,
            "order_steady_state_thesis_formula": thesis_steady_state(psi),
            "settling_time_s": settling_time(psi, mu),
            "order_series": self.order_series,
            "order_final": psi[-1] if psi else 0.0,
            "min_distance_m": None if math.isinf(self.min_distance_m) else self.min_distance_m,
            "collisions": self.collisions,
            "groups_final": (groups(np.column_stack([last.x, last.y]), self.link_range_m)
                             if last is not None and last.ids else 0),
            "swarming_start_s": self._t_start,
            "swarming_end_s": self._t_end,
            "truth_frames": self.frames,
            "blind_spot_frames": self.blind_frames,
            "blind_spot_fraction": self.blind_frames / self.swarm_frames if self.swarm_frames else 0.0,
            "truth_digest": self.digest.hexdigest(),
            "flock_speed_mps": (float(np.mean(np.hypot(last.vx, last.vy)))
                                if last is not None and last.ids else 0.0),
        }


def metrics_from_frames(frames: Iterable[TruthFrame], link_range_m: float,
                        collision_distance_m: float) -> dict[str, object]:
    m = RunMetrics(link_range_m=link_range_m, collision_distance_m=collision_distance_m)
    for f in frames:
        m.add(f)
    return m.result()
