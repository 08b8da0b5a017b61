"""swarmemu's shared core: CLI, config, protocol, keys, clock, launcher, recorder, metrics."""

from __future__ import annotations

__version__ = "0.1.0"
