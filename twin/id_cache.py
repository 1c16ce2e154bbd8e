"""Values derived from an object, kept while the object lives: keyed by its identity.

Contacts (``PassageContact``, ``RailContact``) and the arrays they share are immutable and
unhashable; what is derived from one (its dry fields, its curves' contact areas, a dry top of
rail, an array's support) is kept by ``id`` beside a weak reference. An entry goes when its
object dies, before the id can be reused, so a strong reference here never defeats the line's
bounded contact cache (``twin.contact_cache``).
"""

import weakref
from collections.abc import Callable, Iterator
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


class IdCache(Generic[K, V]):
    """``make(obj)`` once per living object ``obj`` (compared by identity)."""

    def __init__(self) -> None:
        self._entries: dict[int, tuple[weakref.ref[K], V]] = {}

    def get(self, obj: K, make: Callable[[K], V]) -> V:
        """The value kept for ``obj``, made by ``make(obj)`` the first time."""
        key = id(obj)
        found = self._entries.get(key)
        if found is not None and found[0]() is obj:
            return found[1]
        entries = self._entries

        def forget(_: object) -> None:
            entries.pop(key, None)

        value = make(obj)
        entries[key] = (weakref.ref(obj, forget), value)
        return value

    def __iter__(self) -> Iterator[int]:
        """The ids of the objects with a value kept."""
        return iter(list(self._entries))

    def __len__(self) -> int:
        """Objects with a value kept."""
        return len(self._entries)
