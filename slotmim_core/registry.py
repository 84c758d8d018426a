"""One registry mechanism for every pluggable kind in the project: dataset readers, build engines, training
methods, encoder kinds and simulator suites.

    METHODS = Registry("method", error=SlotMIMError)

    @METHODS.register("mae", description="masked autoencoder")
    class MAE(Method): ...

    METHODS.get("mea")   # SlotMIMError: unknown method 'mea' (did you mean 'mae'?); known: dino, ibot, mae, slotmim

Entries are registered by the module that defines them (a decorator or :meth:`Registry.add`), and the
package that owns the registry imports its member modules at its top, so a registry never loads code by a
string at run time and never closes an import circle. An entry whose module is expensive to import (a
simulator pulling in MuJoCo) is registered as a *factory* with ``lazy=True``: a no-argument callable that
returns the entry, called once on first use.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

from slotmim_core.errors import UserError
from slotmim_core.tomlcfg import suggestion

T = TypeVar("T")


class Registry(Generic[T]):
    """Named entries of one kind, in registration order, each with a one-line description."""

    def __init__(self, kind: str, error: type[UserError] = UserError) -> None:
        self.kind = kind
        self.error = error
        self._entries: dict[str, T] = {}
        self._factories: dict[str, Callable[[], T]] = {}
        self._descriptions: dict[str, str] = {}

    def add(self, name: str, entry: T | Callable[[], T], description: str = "", *, lazy: bool = False,
            replace: bool = False) -> None:
        """Register ``entry`` under ``name`` (``lazy``: ``entry`` is a factory called on first use). A second
        entry under the same name is a programming error unless ``replace``."""
        if not isinstance(name, str) or not name:
            raise TypeError(f"{self.kind} names are non-empty strings, got {name!r}")
        if name in self and not replace:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        self._entries.pop(name, None)
        self._factories.pop(name, None)
        if lazy:
            self._factories[name] = entry  # type: ignore[assignment]
        else:
            self._entries[name] = entry  # type: ignore[assignment]
        self._descriptions[name] = description

    def register(self, name: str, description: str = "", *, replace: bool = False) -> Callable[[T], T]:
        """Decorator form of :meth:`add`; returns the decorated object unchanged."""
        def decorate(entry: T) -> T:
            self.add(name, entry, description, replace=replace)
            return entry
        return decorate

    def get(self, name: str) -> T:
        """The entry, or ``self.error``: one line naming the unknown name, a close match and the known ones."""
        if name in self._entries:
            return self._entries[name]
        if name in self._factories:
            entry = self._factories.pop(name)()
            self._entries[name] = entry
            return entry
        known = ", ".join(self.names())
        raise self.error(f"unknown {self.kind} {name!r}{suggestion(str(name), self.names())}; known: {known}")

    def names(self) -> list[str]:
        return list(self._descriptions)

    def describe(self, name: str) -> str:
        if name not in self:
            self.get(name)  # raises the one-line error
        return self._descriptions[name]

    def items(self) -> Iterator[tuple[str, T]]:
        for name in self.names():
            yield name, self.get(name)

    def __contains__(self, name: object) -> bool:
        return name in self._descriptions

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._descriptions)
