"""Keep Python's cyclic garbage collector off the passage path of a daemon process.

A full collection walks every tracked object of the process. What a daemon builds at its
start (line configs, contact caches, the warmed kernels' dispatchers, the loaded state and
history) is tens of thousands of objects that live as long as the process, and a full
collection over them took 100-230 ms: the slowest passages of ``benchmarks/daemon.py``
(p99 19-25 ms, max 140-230 ms at 10 passages/s, none during a snapshot write) were those a
collection landed on. ``gc.freeze()`` moves every object alive at that moment to the
collector's permanent generation, which it never walks again (CPython's documented use:
a process after its start-up); later objects are collected as before, and reference
counting frees frozen objects as ever. Only cycles among the frozen objects that become
garbage later are never freed: the start's objects are meant to live for good.

Called by the daemon's command once the start is done (``lubtwin daemon``), not by
``Daemon.start``: the freeze is the process's, and a process that embeds daemons (the tests,
``lubtwin demo``) keeps its own collector.
"""

import gc


def freeze_start_objects() -> int:
    """Collect the start's garbage, then freeze what is left; the objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
