"""Explicit registries: one dict of name -> pluggable part, with errors listing valid names.

Each pluggable concept has one :class:`Registry`, defined next to its built-in parts
(sensing modes in ``sensing/``, loss models in ``netem/loss.py``, delay distributions
in ``netem/jitter.py``, vehicle models in ``world/vehicle.py``, fault kinds in
``emulator/faults.py``). The scenario schema
reads its accepted names from the registry (:class:`RegisteredNames`), so a part
registered before the scenario is validated is a valid configuration value, and
``docs/configuration.md`` lists what is registered. ``docs/extending.md`` walks through
adding one.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

from emulator.errors import ConfigError

T = TypeVar("T")


class Registry(Generic[T]):
    """Name -> part, in registration order (the order of docs and error messages).

    ``path`` is the configuration key that selects a part (e.g. ``sensing.mode``), used
    in error messages."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._items: dict[str, T] = {}

    def register(self, name: str, item: T) -> T:
        """Add ``item`` under ``name``; a name can be registered once."""
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{self.path}: a registered name must be a non-empty string, "
                              f"got {name!r}")
        if name in self._items:
            raise ConfigError(f"{self.path}: {name!r} is already registered")
        self._items[name] = item
        return item

    def unregister(self, name: str) -> None:
        """Remove ``name`` (tests registering a toy part clean up with this)."""
        self.get(name)
        del self._items[name]

    def get(self, name: str) -> T:
        """The part registered as ``name``; ConfigError listing the valid names otherwise."""
        try:
            return self._items[name]
        except (KeyError, TypeError):
            raise ConfigError(f"{self.path}: {name!r} is not accepted; expected one of "
                              + ", ".join(repr(n) for n in self._items)) from None

    __getitem__ = get

    def find(self, name: object) -> T | None:
        """The part registered as ``name``, or None (where a missing name is no error)."""
        return self._items.get(name) if isinstance(name, str) else None

    def names(self) -> tuple[str, ...]:
        return tuple(self._items)

    def items(self) -> Iterator[tuple[str, T]]:
        return iter(list(self._items.items()))

    def __contains__(self, name: object) -> bool:
        # only text names a part (a review: a list raised TypeError, unhashable)
        return isinstance(name, str) and name in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._items)


class RegisteredNames:
    """The names of a registry, for a config field's ``choices``, imported when first read.

    The registries' modules import the config module (for its dataclasses), so the
    config module names them by module and attribute instead of importing them."""

    def __init__(self, module: str, attr: str) -> None:
        self._module = module
        self._attr = attr
        self._load: Callable[[], Registry] = lambda: getattr(importlib.import_module(module), attr)

    def registry(self) -> Registry:
        return self._load()

    def __iter__(self) -> Iterator[str]:
        return iter(self._load().names())

    def __contains__(self, name: object) -> bool:
        return name in self._load()

    def __len__(self) -> int:
        return len(self._load())

    def __repr__(self) -> str:
        return f"RegisteredNames({self._module}.{self._attr})"
