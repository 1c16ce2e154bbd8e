"""A bounded cache of contact conditions (``LineModel.contact``): pinned, kept and LRU entries.

A passage that reports a measured speed runs on the speed profile scaled by it, and its
contact is cached per 2 % speed bin (``twin.line_model.SPEED_BIN``); unbounded, that cache
grew a daemon from about 0.8 MB to 4.5-7.5 MB per km of track over a day (README, "Sizing a
deployment"). Three kinds of entry:

- **pinned**: contact given by a multibody file (``LineModel.set_contact``) for a passage
  type, standing for a range of speed bins. It cannot be recomputed, so it is never evicted.
- **kept**: the nominal bin of each passage type (speed scale 1). Every passage, measured
  or not, asks for it (``TwinModel.passage_contact`` scales from its mean speed) and
  ``contact_spans`` is made from it, so it is never evicted either: a few per line.
- **LRU**: every other bin, least recently used first out once their bytes pass the cap.
  An evicted bin is estimated again by the same deterministic ``estimate_contact`` when
  asked for, so eviction changes memory and time, never a result.

Thread safety: the what-if engine and the API call ``LineModel.contact`` from threads; every
access to the maps is under one lock. Values are immutable (``PassageContact`` is frozen and
nobody writes to its arrays), so a caller may keep one after it is evicted.
"""

import dataclasses
import threading
from collections import OrderedDict
from typing import Any

import numpy as np

from twin.contact import PassageContact
from twin.events import Direction

ContactKey = tuple[str, Direction, str, int]
"""(track, direction, consist, speed bin)."""
PassageType = tuple[str, Direction, str]
"""(track, direction, consist)."""

CONTACT_CACHE_BYTES = 64 * 2**20
"""Default cap on the bytes of a line's evictable (off-nominal) contacts: 64 MiB.

Why this size (assumption, from ``benchmarks/contact_cache.py``): one speed bin of one
passage type holds about 0.6 MB per km of its track (the demo's 5.6 km tracks: 3.4 MB), and
the generated days' ±9 % run-time spread reaches about ten bins per passage type. 64 MiB
holds the whole working set of the demo line (14 off-nominal bins, 47 MiB after a day of
measured speeds), so short lines never evict, while a long line's growth stops at 64 MiB
plus its nominal bins instead of following every bin a measured speed reaches; a miss costs
one ``estimate_contact`` (about 1 ms per km of track on the development machine)."""

UNBOUNDED = -1
"""``ContactCache(cap_bytes=UNBOUNDED)``: evict nothing (the cache before issue 18)."""


def contact_nbytes(contact: PassageContact) -> int:
    """Bytes of the numpy arrays a contact holds (each array counted once)."""
    seen: set[int] = set()

    def walk(value: Any) -> int:
        if isinstance(value, np.ndarray):
            base = value if value.base is None else value.base
            if id(base) in seen or not isinstance(base, np.ndarray):
                return 0 if id(base) in seen else int(value.nbytes)
            seen.add(id(base))
            return int(base.nbytes)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return sum(walk(getattr(value, f.name)) for f in dataclasses.fields(value))
        if isinstance(value, dict):
            return sum(walk(v) for v in value.values())
        if isinstance(value, tuple | list):
            return sum(walk(v) for v in value)
        return 0

    return walk(contact)


class ContactCache:
    """Contact conditions by ``ContactKey``: pinned and kept entries, the rest LRU by bytes."""

    def __init__(self, cap_bytes: int | None = None) -> None:
        """``cap_bytes``: the LRU entries' byte cap (None: ``CONTACT_CACHE_BYTES``)."""
        self.cap_bytes = CONTACT_CACHE_BYTES if cap_bytes is None else cap_bytes
        self._lock = threading.Lock()
        self._pinned: dict[PassageType, tuple[PassageContact, range]] = {}
        self._kept: dict[ContactKey, PassageContact] = {}
        self._lru: OrderedDict[ContactKey, tuple[PassageContact, int]] = OrderedDict()
        self._lru_bytes = 0
        self.evictions = 0
        """How many LRU entries were evicted so far."""

    def get(self, key: ContactKey) -> PassageContact | None:
        """The cached contact of ``key``, or None (then estimate it and ``put`` it)."""
        with self._lock:
            pinned = self._pinned.get(key[:3])
            if pinned is not None and key[3] in pinned[1]:
                return pinned[0]
            kept = self._kept.get(key)
            if kept is not None:
                return kept
            entry = self._lru.get(key)
            if entry is None:
                return None
            self._lru.move_to_end(key)
            return entry[0]

    def put(self, key: ContactKey, contact: PassageContact, *, keep: bool) -> PassageContact:
        """Cache an estimated contact; ``keep``: never evict it. Returns the cached one.

        If another thread cached ``key`` meanwhile, that entry wins (the same values).
        """
        with self._lock:
            pinned = self._pinned.get(key[:3])
            if pinned is not None and key[3] in pinned[1]:
                return pinned[0]
            if keep:
                return self._kept.setdefault(key, contact)
            entry = self._lru.get(key)
            if entry is not None:
                self._lru.move_to_end(key)
                return entry[0]
            size = contact_nbytes(contact)
            self._lru[key] = (contact, size)
            self._lru_bytes += size
            self._evict()
            return contact

    def pin(self, passage_type: PassageType, contact: PassageContact, bins: range) -> None:
        """Use ``contact`` for ``passage_type`` in the speed ``bins``, never evicted."""
        with self._lock:
            self._pinned[passage_type] = (contact, bins)
            for key in [k for k in self._kept if k[:3] == passage_type and k[3] in bins]:
                del self._kept[key]
            for key in [k for k in self._lru if k[:3] == passage_type and k[3] in bins]:
                self._lru_bytes -= self._lru.pop(key)[1]

    def __len__(self) -> int:
        """Entries cached: passage types pinned, kept bins and LRU bins."""
        with self._lock:
            return len(self._pinned) + len(self._kept) + len(self._lru)

    def contacts(self) -> list[PassageContact]:
        """Every cached contact (a pinned one once)."""
        with self._lock:
            pinned = {id(c): c for c, _ in self._pinned.values()}
            return [*pinned.values(), *self._kept.values(), *(c for c, _ in self._lru.values())]

    def sizes(self) -> dict[str, int]:
        """Entries and bytes of each kind, and the evictions so far."""
        with self._lock:
            pinned = {id(c): c for c, _ in self._pinned.values()}
            return {
                "pinned": len(self._pinned),
                "pinned_bytes": sum(contact_nbytes(c) for c in pinned.values()),
                "kept": len(self._kept),
                "kept_bytes": sum(contact_nbytes(c) for c in self._kept.values()),
                "lru": len(self._lru),
                "lru_bytes": self._lru_bytes,
                "evictions": self.evictions,
            }

    def _evict(self) -> None:
        """Drop least recently used entries until the LRU bytes are within the cap."""
        if self.cap_bytes < 0:
            return
        while self._lru_bytes > self.cap_bytes and self._lru:
            _, (_, size) = self._lru.popitem(last=False)
            self._lru_bytes -= size
            self.evictions += 1
