"""The one exception hierarchy of swarmemu (docs/architecture.md "Import rules")."""

from __future__ import annotations


class EmulatorError(Exception):
    """Base of every error swarmemu raises on purpose."""


class ConfigError(EmulatorError):
    """A scenario or override is invalid; the message names the key path and what is accepted."""


class ProtocolError(EmulatorError):
    """Bytes on the wire do not decode into a valid message."""


class ProcessError(EmulatorError):
    """A swarm process failed to start, join or answer in time."""


class Stopped(ProcessError):
    """SIGINT/SIGTERM came while a process waited to start (for its router): it exits 130,
    as a stop later does."""
