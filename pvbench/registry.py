"""One small registry type shared by every "registered by name" concept.

Variants, pixel filters, training profiles, protocols, occluder kinds and
scenes are each one :class:`Registry`: entries are added under a unique name
(a duplicate is an error), looked up by name (an unknown name is a
:class:`~pvbench.errors.PvbenchError` that lists the known ones), and the
modules that register the built-in entries are imported on first use, so
importing a registry is cheap and has no side effects on other packages.

Example::

    >>> from pvbench.registry import Registry
    >>> colours = Registry("colour")
    >>> @colours.decorator("red")
    ... def red():
    ...     return (255, 0, 0)
    >>> colours.get("red")()
    (255, 0, 0)
    >>> colours.names()
    ['red']
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

from pvbench.errors import PvbenchError

__all__ = ["Registry"]

T = TypeVar("T")
F = TypeVar("F", bound=Callable)


class Registry(Generic[T]):
    """Entries of one kind, by name, in registration order.

    Args:
        kind: what an entry is, for messages ("network variant", "protocol").
        builtins: modules imported before the first lookup; importing them
            registers the built-in entries.
    """

    def __init__(self, kind: str, builtins: tuple[str, ...] = ()):
        self.kind = kind
        self._builtins = tuple(builtins)
        self._loaded = not self._builtins
        self._entries: dict[str, T] = {}

    # -- adding ---------------------------------------------------------------
    def register(self, name: str, entry: T) -> T:
        """Add ``entry`` under ``name`` and return it.

        Raises:
            PvbenchError: if ``name`` is already registered.
        """
        self._load()  # the built-ins first: a user's entry never shadows or precedes them
        if name in self._entries:
            raise PvbenchError(f"{self.kind} '{name}' is already registered")
        self._entries[name] = entry
        return entry

    def decorator(self, name: str, make: Callable[[F], T] | None = None) -> Callable[[F], F]:
        """``@registry.decorator(name)`` registers the decorated function itself,
        or ``make(function)`` when ``make`` is given (for example a dataclass
        entry that wraps the function). The function is returned unchanged."""

        def decorate(fn: F) -> F:
            self.register(name, make(fn) if make is not None else fn)  # type: ignore[arg-type]
            return fn

        return decorate

    def unregister(self, name: str) -> None:
        """Remove ``name`` (tests that register temporary entries use this)."""
        self._entries.pop(name, None)

    # -- looking up -----------------------------------------------------------
    def _load(self) -> None:
        if not self._loaded:
            self._loaded = True
            for module in self._builtins:
                importlib.import_module(module)

    def get(self, name: str) -> T:
        """The entry registered as ``name``.

        Raises:
            PvbenchError: for an unknown name, listing the known ones.
        """
        self._load()
        try:
            return self._entries[name]
        except KeyError:
            raise PvbenchError(
                f"unknown {self.kind} '{name}'; known: {', '.join(self._entries) or '(none)'}"
            ) from None

    def names(self) -> list[str]:
        """Registered names, in registration order."""
        self._load()
        return list(self._entries)

    def values(self) -> list[T]:
        self._load()
        return list(self._entries.values())

    def items(self) -> list[tuple[str, T]]:
        self._load()
        return list(self._entries.items())

    def parse(self, text: str | None, option: str) -> list[str]:
        """``"a,b"`` -> ``["a", "b"]``, each checked; ``None`` or ``""`` -> every name.

        Raises:
            PvbenchError: naming ``option``, the unknown names and the known ones.
        """
        if not text:
            return self.names()
        names = [n.strip() for n in text.split(",") if n.strip()]
        self._load()
        unknown = [n for n in names if n not in self._entries]
        if not names or unknown:
            raise PvbenchError(
                f"{option} '{text}': unknown {self.kind} {', '.join(unknown) or '(none given)'}; "
                f"known: {', '.join(self._entries)}"
            )
        return names

    def __contains__(self, name: object) -> bool:
        self._load()
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        self._load()
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()!r})"
