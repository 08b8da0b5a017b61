"""Relative sensing modes, one module each, registered in :data:`SENSING_MODES`.

Importing this package registers the built-in modes; a new mode's module is imported
here too (see ``docs/extending.md``).
"""

from sensing import exchange, uvdar  # noqa: F401  (each registers its mode)
from sensing.base import SENSING_MODES, SensingMode, WorldSensor, sensing_mode

__all__ = ["SENSING_MODES", "SensingMode", "WorldSensor", "sensing_mode"]
