"""Bounded roll-back history and waiting dispenses (issue 17, item 4), without a clock.

The structural checks here count items; the memory and time figures come from
``benchmarks/bounds.py`` (a subprocess per run), checked loosely in the last test.
"""

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from schemas.events import DispenseEvent
from services.core.handler import TwinHandler
from services.core.history import (
    MAX_TRACK_ITEMS,
    MAX_TRACK_PRE_BYTES,
    MAX_WAITING_PER_LUBRICATOR,
    state_bytes,
)
from services.core.state_codec import restore_handler
from twin.line_model import LineModel
from twin.model import TwinModel

ROOT = Path(__file__).resolve().parents[3]
NS = 1_000_000_000
T0 = 1_797_000_000 * NS
LUB = "T1-C4-1"  # a lubricator of the demo line, on T1


def shot(n: int, time_ns: int = T0, train: str | None = None) -> DispenseEvent:
    return DispenseEvent(event_id=f"s{n}", time_ns=time_ns, lubricator=LUB, mass_g=1.0,
                         train_id=train)


def track_cap(handler: TwinHandler, track: str) -> int:
    pre = handler.model.track_state(track)
    return min(MAX_TRACK_ITEMS, MAX_TRACK_PRE_BYTES // state_bytes(pre))


def test_a_flood_at_one_time_keeps_at_most_the_cap_and_later_ones_before_it_are_late(
    demo_line: LineModel,
) -> None:
    handler = TwinHandler(TwinModel(demo_line))
    cap = track_cap(handler, "T1")
    assert 16 <= cap < 3000  # the flood below overflows it
    for n in range(3000):
        handler.handle(shot(n))
    items = handler.history.tracks["T1"]
    assert len(items) == cap
    assert sum(state_bytes(i.pre) for i in items if i.pre is not None) <= MAX_TRACK_PRE_BYTES
    # one inside the reorder window but before what is kept has lost its place: applied at
    # once, at the edge (after the newest), not rolled back into the kept history
    out = handler.handle(shot(9999, T0 - NS))
    assert out.accepted
    items = handler.history.tracks["T1"]
    assert all(i.time_ns == T0 for i in items) and len(items) == cap
    assert items[-1].order == handler.history.order  # the newest item is the late shot
    # the cut survives a snapshot: the restored handler refuses the same place
    again = restore_handler(demo_line, handler.snapshot())
    assert again.history.cut_keys == handler.history.cut_keys
    assert len(again.history.tracks["T1"]) == len(handler.history.tracks["T1"])


def test_inside_the_cap_roll_back_is_exact(demo_line: LineModel) -> None:
    # out of order inside the window ends as in order, bit for bit (the cap is not reached)
    def run(order: list[int]) -> bytes:
        handler = TwinHandler(TwinModel(demo_line))
        for n in order:
            handler.handle(shot(n, T0 + n * NS))
        return handler.model.snapshot().to_bytes()

    assert run(list(range(40))) == run(list(reversed(range(40))))


def test_waiting_dispenses_are_capped_per_lubricator_and_the_rest_go_on_the_rail(
    demo_line: LineModel,
) -> None:
    handler = TwinHandler(TwinModel(demo_line))
    for n in range(MAX_WAITING_PER_LUBRICATOR + 10):
        handler.handle(shot(n, T0 + n, train=f"ghost-{n}"))
    waiting = [d for ds in handler.history.pending.values() for d in ds]
    assert len(waiting) == MAX_WAITING_PER_LUBRICATOR
    assert handler.counters.orphan_dispenses == 10
    assert len(handler.history.tracks["T1"]) == 10  # the ten on the rail at their own time


def test_a_waiting_dispense_expires_after_restore(demo_line: LineModel) -> None:
    # the expiry index is not in the snapshot: a restored handler finds its waiting shots due
    handler = TwinHandler(TwinModel(demo_line))
    handler.handle(shot(1, T0, train="ghost"))
    handler = restore_handler(demo_line, handler.snapshot())
    wait_ns = int(handler.dispense_wait_s * NS)
    handler.handle(DispenseEvent(event_id="later", time_ns=T0 + wait_ns + NS, lubricator=LUB,
                                 mass_g=1.0))
    assert handler.counters.orphan_dispenses == 1 and not handler.history.pending


def test_waiting_dispenses_expire_one_by_one_as_the_watermark_passes_each(
    demo_line: LineModel,
) -> None:
    # the index of the next expiry moves on after each scan: neither early nor skipped
    handler = TwinHandler(TwinModel(demo_line))
    handler.handle(shot(0, T0 - NS))  # nothing waits yet: the index says so
    handler.handle(shot(1, T0, train="A"))
    handler.handle(shot(2, T0 + 10 * NS, train="B"))
    wait_ns = int(handler.dispense_wait_s * NS)
    handler.handle(shot(3, T0 + wait_ns + 5 * NS))
    assert handler.counters.orphan_dispenses == 1 and list(handler.history.pending) == ["B"]
    handler.handle(shot(4, T0 + wait_ns + 9 * NS))
    assert handler.counters.orphan_dispenses == 1
    handler.handle(shot(5, T0 + wait_ns + 10 * NS))
    assert handler.counters.orphan_dispenses == 2 and not handler.history.pending


@pytest.mark.slow
def test_the_flood_benchmark_stays_within_the_caps() -> None:
    for train in (False, True):
        out = subprocess.run(
            [sys.executable, "benchmarks/bounds.py", "--counts", "300", "3000"]
            + (["--train"] if train else []),
            cwd=ROOT, check=True, capture_output=True, text=True, timeout=600,
        ).stdout
        last = [line for line in out.splitlines() if line.strip().startswith("3000 dispenses:")]
        assert len(last) == 1, out
        growth_mb = float(last[0].split("RSS +")[1].split("MB")[0])
        items = int(last[0].split("history ")[1].split(" items")[0])
        waiting = int(last[0].split("items, ")[1].split(" waiting")[0])
        assert items <= MAX_TRACK_ITEMS and waiting <= MAX_WAITING_PER_LUBRICATOR, out
        assert growth_mb < 100.0, out  # unbounded, 3000 pre-states grew it by about 260 MB


def test_state_bytes_counts_the_top_of_rail_arrays(demo_line: LineModel) -> None:
    """The estimate grows by exactly the top-of-rail arrays' bytes (issue 12)."""
    model = TwinModel(demo_line)
    pre = model.track_state("T1")
    gauge = sum(int(a.nbytes) for a in pre.rail_mg.values())
    assert gauge > 0
    n = demo_line.geometry["T1"].n_segments
    tor = {rail: np.zeros(n) for rail in ("left", "right")}
    clean = replace(pre, tor_mg={})
    one = replace(pre, tor_mg={"left": tor["left"]})
    both = replace(pre, tor_mg=tor)
    assert state_bytes(clean) == gauge + 1024
    assert state_bytes(one) == gauge + 8 * n + 1024
    assert state_bytes(both) == gauge + 16 * n + 1024
    # a longer top-of-rail array counts for more
    assert state_bytes(replace(pre, tor_mg={"left": np.zeros(2 * n)})) == gauge + 16 * n + 1024
