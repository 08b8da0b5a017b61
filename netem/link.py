"""One directed link of the network emulator: its streams, loss-model state, reorder
counter, FIFO tail and counters."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from emulator.config import NetworkConfig
from netem.jitter import DELAY_DISTRIBUTIONS
from netem.loss import LOSS_MODELS, LossModel, enabled_loss_models
from netem.stats import LinkStats
from netem.streams import CorrelatedUniform, Uniforms, stream_seed

# --- one directed link ------------------------------------------------------------------


class Link:
    """State of the directed link ``src -> dst``: its random streams (created on first
    use), loss-model state, reorder counter, FIFO tail and counters (:class:`LinkStats`)."""

    def __init__(self, src: int, dst: int, seed: np.random.SeedSequence) -> None:
        self.src = src
        self.dst = dst
        self._seed = seed
        self._streams: dict[str, Uniforms] = {}
        self.loss_models: dict[str, LossModel] = {}
        self._delay_u: CorrelatedUniform | None = None
        self.reorder_counter = 0
        self.fifo_tail_s = -math.inf
        self.stats = LinkStats()

    def stream(self, part: str) -> Uniforms:
        """The link's private stream for ``part`` (see :data:`STREAMS`)."""
        u = self._streams.get(part)
        if u is None:
            u = self._streams[part] = Uniforms(stream_seed(self._seed, self.src, self.dst, part))
        return u

    def lost_to_models(self, cfg: NetworkConfig, distance_m: float | None,
                       names: Sequence[str] | None = None) -> bool:
        """Whether any enabled loss model drops this packet (``names``: the enabled
        models of ``cfg``, in :data:`LOSS_MODELS` order, when the caller knows them).

        Every enabled model draws for every packet (no short cut), so each keeps its
        own statistics when combined: P(lost) = 1 - prod(1 - P_model).
        """
        if names is None:
            names = enabled_loss_models(cfg)
        lost = False
        for name in names:
            model = self.loss_models.get(name)
            if model is None:
                model = self.loss_models[name] = LOSS_MODELS[name](self.stream(name))
            lost = model.drop(cfg, distance_m) or lost
        return lost

    def duplicates(self, cfg: NetworkConfig) -> bool:
        """netem ``duplicate P``: whether this packet gets one extra copy."""
        return cfg.duplicate > 0.0 and self.stream("duplicate").next() < cfg.duplicate

    def corrupt(self, cfg: NetworkConfig, payload: bytes) -> bytes | None:
        """netem ``corrupt P``: with probability P, the payload with one uniformly chosen
        bit flipped; None when left intact (or empty: no bit to flip)."""
        if cfg.corrupt <= 0.0 or not payload:
            return None
        u = self.stream("corrupt")
        if u.next() >= cfg.corrupt:
            return None
        index = min(int(u.next() * len(payload)), len(payload) - 1)
        bit = min(int(u.next() * 8), 7)
        flipped = bytearray(payload)
        flipped[index] ^= 1 << bit
        return bytes(flipped)

    def delay_s(self, cfg: NetworkConfig) -> float:
        """netem ``delay TIME JITTER CORR distribution D``: one delay draw (s, >= 0)."""
        if cfg.jitter_s <= 0.0:
            return cfg.delay_s  # netem's tabledist returns mu without drawing when sigma = 0
        if self._delay_u is None:
            self._delay_u = CorrelatedUniform(self.stream("delay"))
        u = self._delay_u.next(cfg.jitter_corr)
        return max(0.0, cfg.delay_s + cfg.jitter_s * DELAY_DISTRIBUTIONS.get(cfg.jitter_dist).offset(u))

    def schedule(self, cfg: NetworkConfig, tx_done_s: float) -> tuple[float, bool]:
        """Due time (s) of one copy whose transmission ends at ``tx_done_s``, and whether
        ``reorder`` sent it immediately.

        netem ``reorder P gap N``: after a reordered packet, the next N-1 are delayed;
        from then on each is sent immediately (no delay, ahead of the queue) with
        probability P. Delayed copies stay FIFO on the link: due = max(tx_done + delay,
        previous delayed due), as netem behaves with ``rate``; jitter alone never reorders.
        """
        if cfg.reorder > 0.0 and self.reorder_counter >= cfg.reorder_gap - 1 \
                and self.stream("reorder").next() < cfg.reorder:
            self.reorder_counter = 0
            return tx_done_s, True
        self.reorder_counter += 1
        due = max(tx_done_s + self.delay_s(cfg), self.fifo_tail_s)
        self.fifo_tail_s = due
        return due, False

