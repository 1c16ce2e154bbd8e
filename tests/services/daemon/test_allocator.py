"""The fleet daemon gives the C allocator's free pages back (``services.daemon.allocator``)."""

import time
from pathlib import Path

import pytest

from services.daemon.allocator import AllocatorTrim


def _rss_mb() -> float:
    for row in Path("/proc/self/status").read_text().splitlines():
        if row.startswith("VmRSS:"):
            return int(row.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc/self/status")


def test_a_trim_returns_the_pages_of_freed_blocks_amid_live_ones() -> None:
    allocator = AllocatorTrim(every_s=3600.0, arena_max=None)
    if not allocator.supported:
        pytest.skip("not glibc: malloc_trim is a no-op here")
    # 160 MB of 64 KiB blocks (below glibc's mmap threshold: from the heap), each followed
    # by a small live block, then the big ones freed: holes inside the heap, which free()
    # alone does not give back (only a free top of the heap is trimmed by itself)
    blocks, pins = [], []
    for _ in range(2500):
        blocks.append(bytearray(64 * 1024))
        pins.append(bytearray(600))
    del blocks
    before = _rss_mb()
    assert allocator.trim()
    after = _rss_mb()
    assert before - after > 100, (before, after)
    assert len(pins) == 2500


def test_the_timer_trims_until_stopped() -> None:
    allocator = AllocatorTrim(every_s=0.02, arena_max=None)
    if not allocator.supported:
        pytest.skip("not glibc")
    allocator.start()
    deadline = time.monotonic() + 10.0
    while allocator.trims < 3 and time.monotonic() < deadline:
        time.sleep(0.02)
    allocator.stop()
    trims = allocator.trims
    assert trims >= 3
    time.sleep(0.1)
    assert allocator.trims == trims  # stopped: no more trims
