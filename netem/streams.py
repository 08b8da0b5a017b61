"""Random streams of the network emulator: one private, buffered PCG64 stream per
(link, stochastic part), seeded by the link's (src, dst) and the part's name, and netem's
correlated uniform on top of it."""

from __future__ import annotations

import zlib
from typing import ClassVar

import numpy as np

#: Marks this module's streams inside the run's seed tree ("netm").
SEED_TAG = 0x6E65746D

#: One random stream per (link, stochastic part); the index is part of its seed. A part
#: not listed (a loss model registered later) gets ``stream_index(part)``.
STREAMS: dict[str, int] = {"random": 0, "gemodel": 1, "distance": 2, "duplicate": 3,
                           "corrupt": 4, "delay": 5, "reorder": 6}
#: Stream index of a source's throttle phase (its "link" is src -> src).
PHASE_STREAM = 7


def stream_index(part: str) -> int:
    """The index of ``part`` in a stream's seed: :data:`STREAMS`, else a stable hash of the
    name (CRC-32, offset past the listed ones) so a new loss model needs no entry here."""
    index = STREAMS.get(part)  # (a hash never collides with PHASE_STREAM: it is >= 1024)
    return index if index is not None else 1024 + zlib.crc32(part.encode())

# --- random streams -----------------------------------------------------------------


def stream_seed(seed: np.random.SeedSequence, src: int, dst: int,
                part: str) -> np.random.SeedSequence:
    """Seed of link ``src -> dst``'s stream for ``part`` (see :func:`stream_index`).

    A child of ``seed`` in SeedSequence's own spawn-key scheme, keyed by
    ``(SEED_TAG, src, dst, part)`` rather than by spawn order, so a link's draws do
    not depend on which other links exist or when they were created.
    """
    return np.random.SeedSequence(seed.entropy, pool_size=seed.pool_size,
                                  spawn_key=(*seed.spawn_key, SEED_TAG, src, dst,
                                                         stream_index(part)))


def rate_phase(seed: np.random.SeedSequence, src: int) -> float:
    """Source ``src``'s throttle phase, a fraction of the period in [0, 1): its ticks are
    at ``(k + phase) / rate_hz``, as an independent node's timer started at a random
    moment. Drawn from its own stream, so it depends on the seed and src only."""
    ss = np.random.SeedSequence(seed.entropy, pool_size=seed.pool_size,
                                spawn_key=(*seed.spawn_key, SEED_TAG, src, src, PHASE_STREAM))
    return float(np.random.Generator(np.random.PCG64(ss)).random())


class Uniforms:
    """Uniform draws on [0, 1) from one private Generator (PCG64), buffered."""

    __slots__ = ("_rng", "_buf", "_i")
    _BLOCK: ClassVar[int] = 16  # small: one stream per link and part, 10^4 links at N = 100

    def __init__(self, seed: np.random.SeedSequence) -> None:
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        """One uniform draw on [0, 1)."""
        if self._i >= len(self._buf):
            self._buf = self._rng.random(self._BLOCK).tolist()
            self._i = 0
        value = self._buf[self._i]
        self._i += 1
        return value


class CorrelatedUniform:
    """netem's "correlated random" (``get_crandom``): ``next = (1 - c) U + c last``.

    With ``c = 0`` it is the plain uniform. With ``c > 0`` it is an AR(1) sequence
    with lag-1 correlation ``c`` whose marginal is no longer uniform (it narrows
    around 0.5): netem's documented flaw, reproduced on purpose so the knobs mean
    what they mean in ``tc``. ``last`` starts as a random draw, as netem's init does.
    """

    __slots__ = ("_u", "_last")

    def __init__(self, uniforms: Uniforms) -> None:
        self._u = uniforms
        self._last: float | None = None

    def next(self, corr: float) -> float:
        """Next value on [0, 1) with correlation ``corr`` in [0, 1] to the previous one."""
        if corr <= 0.0:
            return self._u.next()
        if self._last is None:
            self._last = self._u.next()
        value = (1.0 - corr) * self._u.next() + corr * self._last
        self._last = value
        return value

