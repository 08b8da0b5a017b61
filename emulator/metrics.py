"""Metrics of a run (docs/reference.md section 5; thesis section 5.2), pure functions.

The same functions serve the live report (from the truth stream the launcher hears)
and ``swarmemu report`` (from the MCAP file alone), so both agree by construction.
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from emulator.mission import SWARMING_PHASE

#: psi samples averaged into mu (thesis eq. 5.3: the last 100 s at 1 Hz)
MU_WINDOW = 100
#: how far before a 1 Hz sample time its frame may be, when the log misses the frames in
#: between, for the sample to hold it: three sample periods (a frame or a few seconds
#: lost are held, as the report always did); older, the sample is missing
HOLD_MAX_S = 3.0


def order_parameter(headings: ArrayLike) -> float:
    """Order psi = |sum_j exp(i eta_j)| / N over UAV headings (eq. 5.1/5.2). 0 for no UAV."""
    h = np.asarray(headings, dtype=float).reshape(-1)
    if h.size == 0:
        return 0.0
    return float(np.hypot(np.sum(np.cos(h)), np.sum(np.sin(h))) / h.size)


#: below this speed a UAV's direction of travel is noise: its order counts its yaw
AT_REST_MPS = 0.05


def headings(f: Any, of_motion: bool = False) -> Sequence[float]:
    """The headings whose order is the run's: each UAV's yaw, or with ``of_motion`` the
    direction of its velocity (``flocking.virtual_heading``, where the body is held at one
    heading and the UAV moves along a virtual one); a UAV slower than ``AT_REST_MPS``
    counts with its yaw (at hover, before it moves). ``f``: a truth frame or message
    (``yaw``, ``vx``, ``vy``)."""
    if not of_motion:
        return f.yaw
    vx, vy = np.asarray(f.vx, dtype=float), np.asarray(f.vy, dtype=float)
    moving = np.hypot(vx, vy) >= AT_REST_MPS
    return np.where(moving, np.arctan2(vy, vx), np.asarray(f.yaw, dtype=float)).tolist()


def steady_state(psi: Sequence[float | None], window: int = 100) -> float | None:
    """True mean of the last ``window`` samples (mu, eq. 5.3 corrected). A missing sample
    (None: the log lost the frames around it, :class:`OrderSampler`) is left out of the
    mean; None when the window holds no sample at all."""
    tail = np.asarray([p for p in psi[-window:] if p is not None], dtype=float)
    if tail.size:
        return float(tail.mean())
    return None if psi else 0.0


def thesis_steady_state(psi: Sequence[float | None], window: int = 100) -> float | None:
    """The thesis's own formula: the sum of the last ``window + 1`` samples divided by
    ``window`` (why it reports 1.0097). Reported beside the true mean, never instead.
    None for fewer than ``window + 1`` samples (a run under 100 s of swarming), where the
    formula is not defined (a review: 60 s gave 0.47 beside mu 0.77), and when one of
    them is missing (a sum of what is not there)."""
    if len(psi) < window + 1 or any(p is None for p in psi[-(window + 1):]):
        return None
    return float(np.sum(np.asarray(psi[-(window + 1):], dtype=float)) / window)


def settling_time(psi: Sequence[float | None], mu: float, dt_s: float = 1.0,
                  fraction: float = 0.95) -> float | None:
    """t*: the time from which psi stays >= fraction * mu to the end (sample k at k*dt_s);
    0 if every sample is; else the time just after the last sample below. None when a
    sample after the last one below is missing (None): the crossing may be in what the
    log lost (a review: a 39 s gap held its last psi, and t* read 110 s for 96 s)."""
    values = np.asarray([np.nan if p is None else p for p in psi], dtype=float)
    below = np.nonzero(values < fraction * mu)[0]
    last_below = int(below[-1]) if below.size else -1
    if np.isnan(values[last_below + 1:]).any():
        return None
    return 0.0 if below.size == 0 else float((last_below + 1) * dt_s)


def pairwise_distances(xy: ArrayLike) -> np.ndarray:
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    diff = p[:, None, :] - p[None, :, :]
    return np.hypot(diff[..., 0], diff[..., 1])


@functools.lru_cache(maxsize=8)
def _upper_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(n, 1)``, made once per swarm size (read-only)."""
    iu = np.triu_indices(n, 1)
    for a in iu:
        a.flags.writeable = False
    return iu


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


class OrderSampler:
    """The order series: psi at 1 Hz from the start of swarming, a zero-order hold of the
    truth frames (docs/reference.md section 5). The one implementation the report
    (:class:`RunMetrics`) and the live dashboard (``dashboard/snapshot.py``) share.

    Sample k, at ``start_t + k`` s, is the order of the latest frame at or before that
    time: when frames are missing around a sample time, the sample holds the previous
    frame, never a later one, if that frame is at most :data:`HOLD_MAX_S` older than the
    sample time; past that the sample is missing (None: a log that lost seconds of frames
    has no order for them, rather than its last one held). A frame is in the series while its phase is swarming, and
    also (with ``duration_s``) up to ``start_t + duration_s``, the frame where ``stop``
    takes effect, so 240 s of swarming give 241 samples. A frame older than the newest one
    taken (in any phase) changes nothing. ``keep`` bounds the samples kept (the oldest
    fall off; the sample indices and t* stay right)."""

    def __init__(self, duration_s: float | None = None, keep: int | None = None) -> None:
        self.duration_s = duration_s
        self.start_t: float | None = None
        self.trimmed = 0
        self.samples: deque[float | None] = deque(maxlen=keep)
        self._next = 0
        self._newest_t: float | None = None  # of any frame taken
        self._last_t: float | None = None  # of the last frame in the series
        self._last_yaw: Sequence[float] = ()

    def in_series(self, t: float, phase: str) -> bool:
        """Whether a frame stamped ``t`` in ``phase`` belongs to the series."""
        return phase == SWARMING_PHASE or (
            self.duration_s is not None and self.start_t is not None
            and t <= self.start_t + self.duration_s + 1e-9)

    def due(self, t: float) -> bool:
        """Whether a frame in the series stamped ``t`` would produce a sample."""
        return self.start_t is None or self.start_t + self._next <= t + 1e-9

    def needs_previous(self, t: float, phase: str) -> bool:
        """Whether a reader that skipped frames must hand in the newest one it skipped
        before a frame stamped ``t``: that frame makes a sample which holds the previous
        one (a sample time before ``t``), or it leaves the series, so a later sample may
        hold the skipped frame."""
        if not self.in_series(t, phase):
            return True
        return (self.start_t is not None and self._newest_t is not None
                and t >= self._newest_t and self.start_t + self._next < t - 1e-9)

    def add(self, t: float, phase: str, yaw: Sequence[float]) -> bool:
        """Take one truth frame; returns whether it is in the series."""
        in_series = self.in_series(t, phase)
        if self._newest_t is not None and t < self._newest_t:
            return in_series  # a late frame never rewrites the series
        self._newest_t = t
        if not in_series or len(yaw) == 0:
            # a frame without a UAV has no order (psi of nobody is not 0): no sample (a
            # review: a swarm lost before swarming read mu 0, settled at 0 s)
            return False
        if self.start_t is None:
            self.start_t = t
        while self.start_t + self._next <= t + 1e-9:
            at = self.start_t + self._next
            held = self._last_t is not None and at < t - 1e-9
            if self.samples.maxlen is not None and len(self.samples) == self.samples.maxlen:
                self.trimmed += 1
            if held and self._last_t is not None and at - self._last_t > HOLD_MAX_S + 1e-9:
                self.samples.append(None)  # the frames around it are not in the log
            else:
                self.samples.append(order_parameter(self._last_yaw if held else yaw))
            self._next += 1
        self._last_t, self._last_yaw = t, yaw
        return True

    @property
    def series(self) -> list[list[float | None]]:
        """[[t since the start of swarming (s), psi], ...] of the samples kept (psi None
        where the frames around the sample time are missing)."""
        return [[float(self.trimmed + i), p] for i, p in enumerate(self.samples)]

    def steady_state(self) -> float | None:
        """mu over the last :data:`MU_WINDOW` samples (None before the first sample)."""
        return steady_state(list(self.samples), MU_WINDOW) if self.samples else None

    def settling_time_s(self) -> float | None:
        """t* of the series so far (None before the first sample, or when the crossing
        may be among missing samples)."""
        mu = self.steady_state()
        if mu is None:
            return None
        t_star = settling_time(list(self.samples), mu)
        return None if t_star is None else t_star + self.trimmed


@dataclass
class RunMetrics:
    """Accumulates the science metrics frame by frame (streaming: works on any log length)."""

    link_range_m: float
    collision_distance_m: float
    #: swarming time of the run: the frame at exactly t_start + duration_s (where ``stop``
    #: takes effect) still closes the series, so 240 s give 241 samples (k = 0..240)
    duration_s: float | None = None
    #: order over the directions of motion instead of the yaws (``headings``)
    order_of_motion: bool = False
    digest: TruthDigest = field(default_factory=TruthDigest)
    order: OrderSampler = field(init=False)
    min_distance_m: float = math.inf
    collisions: int = 0
    frames: int = 0
    first_t: float | None = None
    last_t: float = 0.0
    _t_end: float | None = None
    _last_swarm: TruthFrame | None = None
    _contact: set[tuple[int, int]] = field(default_factory=set)
    blind_frames: int = 0
    swarm_frames: int = 0
    #: [first, last] frame indices missing between frames seen (a log that lost frames)
    gaps: list[list[int]] = field(default_factory=list)
    _last_k: int | None = None

    def __post_init__(self) -> None:
        self.order = OrderSampler(self.duration_s)

    def ran(self, frames: int) -> None:
        """The world says it ran ``frames`` frames (0 .. frames - 1, its summary): those
        after the last one seen are missing too (a log that lost its tail, or every frame)."""
        seen = -1 if self._last_k is None else self._last_k
        if frames - 1 > seen and not (self.gaps and self.gaps[-1][1] >= frames - 1):
            self.gaps.append([seen + 1, frames - 1])

    @property
    def order_series(self) -> list[list[float | None]]:
        """[[t since the start of swarming (s), psi or None (missing)], ...] at 1 Hz."""
        return self.order.series

    def add(self, f: TruthFrame) -> None:
        self.frames += 1
        if self._last_k is None and f.k > 0:  # a run's frames start at 0
            self.gaps.append([0, f.k - 1])
        elif self._last_k is not None and f.k > self._last_k + 1:
            self.gaps.append([self._last_k + 1, f.k - 1])
        self._last_k = f.k if self._last_k is None else max(self._last_k, f.k)
        self.digest.update(f)
        if self.first_t is None:
            self.first_t = f.t
        self.last_t = f.t
        xy = np.column_stack([f.x, f.y]) if f.ids else np.zeros((0, 2))
        dist = pairwise_distances(xy)
        iu = _upper_pairs(len(f.ids))
        pair_d = dist[iu]
        # pairs keyed (lower id, higher id), so a reordered ids list is the same contact;
        # only the close pairs reach Python (4 950 pairs a frame at 100 UAVs)
        close = np.nonzero(pair_d < self.collision_distance_m)[0]
        now_contact = {tuple(sorted((f.ids[i], f.ids[j]))) for i, j in
                       zip(iu[0][close].tolist(), iu[1][close].tolist(), strict=True)}
        self.collisions += len(now_contact - self._contact)
        self._contact = now_contact
        if self.order.add(f.t, f.phase, headings(f, self.order_of_motion)):
            self.swarm_frames += 1
            self.blind_frames += f.blind_pairs > 0
            if len(pair_d):
                self.min_distance_m = min(self.min_distance_m, float(pair_d.min()))
            self._last_swarm = f
            self._t_end = f.t

    def result_start_s(self) -> float | None:
        """Sim time of the first swarming frame (order sample 0), None before it."""
        return self.order.start_t

    def result(self) -> dict[str, object]:
        psi = [p for _, p in self.order_series]
        # no swarming sample (a run stopped in its hover, or before frame 0): no order,
        # no settling, no final groups or speed, rather than zeros it never had (a review)
        mu = steady_state(psi) if psi else None
        last = self._last_swarm
        return {
            "order_steady_state": mu,
            "order_steady_state_thesis_formula": thesis_steady_state(psi),
            "settling_time_s": settling_time(psi, mu) if mu is not None else None,
            "order_series": self.order_series,
            "order_heading": "motion" if self.order_of_motion else "yaw",
            "order_final": psi[-1] if psi else None,
            "min_distance_m": None if math.isinf(self.min_distance_m) else self.min_distance_m,
            "collisions": self.collisions,
            "groups_final": (groups(np.column_stack([last.x, last.y]), self.link_range_m)
                             if last is not None and last.ids else None),
            # frame times as written (7.1), not k * frame_s's floats (7.1000000000000005)
            "swarming_start_s": _as_written(self.order.start_t),
            "swarming_end_s": _as_written(self._t_end),
            "truth_frames": self.frames,
            "truth_gaps": [list(g) for g in self.gaps],
            "blind_spot_frames": self.blind_frames,
            "blind_spot_fraction": self.blind_frames / self.swarm_frames if self.swarm_frames else 0.0,
            "truth_digest": self.digest.hexdigest() if self.frames else None,  # none: no claim
            "flock_speed_mps": (float(np.mean(np.hypot(last.vx, last.vy)))
                                if last is not None and last.ids else None),
        }


def metrics_from_frames(frames: Iterable[TruthFrame], link_range_m: float,
                        collision_distance_m: float) -> dict[str, object]:
    m = RunMetrics(link_range_m=link_range_m, collision_distance_m=collision_distance_m)
    for f in frames:
        m.add(f)
    return m.result()


def _as_written(t: float | None) -> float | None:
    """A frame time to 1 ns: 7.1, not 7.1000000000000005."""
    return None if t is None else round(t, 9)
