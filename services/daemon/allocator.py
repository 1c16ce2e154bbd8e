"""Give the C allocator's free pages back: a fleet daemon's resident memory is data, not holes.

A daemon's worker and snapshot threads make and drop many large NumPy temporaries (a field
per rail per passage, roll-back copies, packed snapshots). glibc's malloc keeps freed memory
in per-thread heaps ("arenas", up to 8 per core) for reuse, and raises its mmap threshold
after a large block is freed, so later blocks of that size come from those heaps too. On the
seed-18 network day (``benchmarks/daemon_memory.py``, 5 lines of 328 km) that held 215-290 MB
of free pages in a 1.4 GB daemon: about 0.8 MB per km of track that was no data.

Two glibc knobs (``mallopt(3)``, ``malloc_trim(3)``), both leaving every value computed as it
was (they change where memory comes from, never what is in it):

- ``M_ARENA_MAX`` caps the heaps at ``ARENA_MAX`` (set before the lines' threads start);
- a thread calls ``malloc_trim(0)`` every ``TRIM_EVERY_S``, returning the free pages at the
  top of each heap and inside it (``madvise``) to the system.

On a C library without them (musl, macOS) both are no-ops: ``AllocatorTrim.supported``.
"""

import ctypes
import ctypes.util
import logging
import threading

log = logging.getLogger(__name__)

M_ARENA_MAX = -8
"""glibc's ``mallopt`` parameter number of the arena cap (``malloc.h``)."""
ARENA_MAX = 2
"""Heaps the allocator may keep (assumption: one per core of the 2-core development machine;
the lines' threads share the interpreter's lock, so more heaps buy little concurrency)."""
TRIM_EVERY_S = 30.0
"""Seconds between two ``malloc_trim(0)`` calls (assumption: a trim of a few GB takes a few
ms; a day's growth between two trims is a few MB per line)."""


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        libc = ctypes.CDLL(name)
    except OSError:
        return None
    return libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else None


class AllocatorTrim:
    """Caps the allocator's heaps and trims them on a timer (module docs); ``stop`` ends it."""

    def __init__(self, every_s: float = TRIM_EVERY_S, arena_max: int | None = ARENA_MAX) -> None:
        self.every_s = every_s
        self._libc = _libc()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.trims = 0
        """``malloc_trim`` calls made so far."""
        if self._libc is not None and arena_max is not None:
            self._libc.mallopt(ctypes.c_int(M_ARENA_MAX), ctypes.c_int(arena_max))

    @property
    def supported(self) -> bool:
        """Whether the C library has ``malloc_trim`` and ``mallopt`` (glibc)."""
        return self._libc is not None

    def trim(self) -> bool:
        """Return free heap pages to the system now; True if some were."""
        if self._libc is None:
            return False
        self.trims += 1
        return bool(self._libc.malloc_trim(ctypes.c_size_t(0)))

    def start(self) -> None:
        """Trim every ``every_s`` on a daemon thread until ``stop``."""
        if self._libc is None or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="lubtwin-malloc-trim", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """End the timer (waits for a trim under way)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            try:
                self.trim()
            except Exception:  # noqa: BLE001 - memory housekeeping never stops a daemon
                log.exception("malloc_trim failed; the allocator keeps its free pages")


def no_huge_pages_for_arrays() -> bool:
    """Stop NumPy asking the kernel for transparent huge pages for its large arrays.

    NumPy marks every array of 4 MiB or more ``madvise(MADV_HUGEPAGE)``. Where the kernel's
    THP ``defrag`` setting is ``madvise`` (this machine's), a first write to such an array
    stalls while the kernel finds, compacts and zeroes 2 MiB pages. An offline replay of a
    long line at 1 m segments makes thousands of such arrays (a contact per passage type
    and speed bin: wheels × segments, 4.5 MB on an 80 km line): on the seed-18 network's
    n22 a contact estimate took 85-105 ms with the advice, 90 % of it in the kernel, and a
    stable 33 ms without (``benchmarks/README.md``). Values are unchanged (only which pages
    hold them). True if NumPy had the advice on. A batch process's choice: a daemon keeps
    NumPy's default.
    """
    import numpy._core.multiarray as multiarray  # noqa: PLC0415 - NumPy >= 2; only here

    advise = getattr(multiarray, "_set_madvise_hugepage", None)  # private, NumPy >= 1.20
    return bool(advise(False)) if advise is not None else False
