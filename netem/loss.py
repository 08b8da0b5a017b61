"""Loss models of a link (netem ``loss random``, ``loss gemodel``, robotsim's distance loss)."""

from __future__ import annotations

from typing import ClassVar, Protocol

from emulator.config import NetworkConfig
from emulator.registry import Registry
from netem.streams import CorrelatedUniform, Uniforms

# --- loss models ----------------------------------------------------------------------


class LossModel(Protocol):
    """One loss model of a link; ``drop`` is called once per packet reaching the loss stage.

    Built per link with the link's own random stream for the model; ``enabled`` says
    whether a ``[network]`` configuration turns it on; ``reset`` is called on a live
    change of one of the keys in ``RESET_ON``."""

    RESET_ON: ClassVar[frozenset[str]]

    def __init__(self, uniforms: Uniforms) -> None: ...

    @staticmethod
    def enabled(cfg: NetworkConfig) -> bool: ...

    def drop(self, cfg: NetworkConfig, distance_m: float | None) -> bool: ...

    def reset(self) -> None: ...


class RandomLoss:
    """netem ``loss random P [CORR]``: lost when the correlated uniform is below P."""

    RESET_ON: ClassVar[frozenset[str]] = frozenset()

    def __init__(self, uniforms: Uniforms) -> None:
        self._u = CorrelatedUniform(uniforms)

    @staticmethod
    def enabled(cfg: NetworkConfig) -> bool:
        return cfg.loss > 0.0

    def drop(self, cfg: NetworkConfig, distance_m: float | None) -> bool:
        return self._u.next(cfg.loss_corr) < cfg.loss

    def reset(self) -> None:
        """Nothing to reset: the correlation memory is kept across live changes."""


class GilbertElliott:
    """netem ``loss gemodel p r 1-h 1-k`` (``loss_gilb_ell``), two states.

    Per packet, in the current state: draw the transition (good -> bad with p, bad ->
    good with r), then draw the loss with the probability of the state the packet
    *arrived in* (1-k in good, 1-h in bad). Starts good. Mean burst length of losses
    with 1-h = 1, 1-k = 0 is 1/r; stationary loss is (p (1-h) + r (1-k)) / (p + r).
    """

    RESET_ON: ClassVar[frozenset[str]] = frozenset({"ge_p", "ge_r", "ge_1h", "ge_1k"})

    def __init__(self, uniforms: Uniforms) -> None:
        self._u = uniforms
        self.bad = False

    @staticmethod
    def enabled(cfg: NetworkConfig) -> bool:
        return cfg.ge_p > 0.0

    def drop(self, cfg: NetworkConfig, distance_m: float | None) -> bool:
        if not self.bad:
            if self._u.next() < cfg.ge_p:
                self.bad = True
            return self._u.next() < cfg.ge_1k
        if self._u.next() < cfg.ge_r:
            self.bad = False
        return self._u.next() < cfg.ge_1h

    def reset(self) -> None:
        """Back to the good state (netem does this whenever gemodel is set)."""
        self.bad = False


class DistanceLoss:
    """robotsim's radio model: lost with ``min(1, P_loss * (d / d_loss)^2)``, d in metres.

    Skipped (never drops) when either end's position is unknown.
    """

    RESET_ON: ClassVar[frozenset[str]] = frozenset()

    def __init__(self, uniforms: Uniforms) -> None:
        self._u = uniforms

    @staticmethod
    def enabled(cfg: NetworkConfig) -> bool:
        return cfg.distance_loss_p > 0.0

    def drop(self, cfg: NetworkConfig, distance_m: float | None) -> bool:
        if distance_m is None:
            return False
        p = min(1.0, cfg.distance_loss_p * (distance_m / cfg.distance_loss_d_m) ** 2)
        return self._u.next() < p

    def reset(self) -> None:
        """Stateless."""


#: The loss models, evaluated in registration order; the name also names the link's
#: random stream for the model (:func:`netem.streams.stream_seed`).
LOSS_MODELS: Registry[type[LossModel]] = Registry("netem loss model")
LOSS_MODELS.register("random", RandomLoss)
LOSS_MODELS.register("gemodel", GilbertElliott)
LOSS_MODELS.register("distance", DistanceLoss)


def enabled_loss_models(cfg: NetworkConfig) -> tuple[str, ...]:
    """Names of the loss models ``cfg`` turns on, in evaluation order."""
    return tuple(name for name, cls in LOSS_MODELS.items() if cls.enabled(cfg))

