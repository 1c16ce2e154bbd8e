"""The bounded contact cache (``twin.contact_cache``): evictions change no result.

A demo day whose every passage reports a measured speed (so its passages spread over many
2 % speed bins) is replayed through the real handler with an unbounded cache and with caps
that force evictions; the snapshot bytes must be identical. The nominal bin and contacts
from a multibody file (``set_contact``) must never be evicted.
"""

import dataclasses
import datetime as dt
import threading
from collections import OrderedDict
from functools import cache

import numpy as np
import pytest

from schemas.loading import load_line
from services.core.handler import TwinHandler
from services.tools.traffic_day import TrafficDay, TrafficSettings, generate_day
from twin.contact import PassageContact
from twin.contact_cache import UNBOUNDED, contact_nbytes
from twin.line_model import SPEED_BIN, LineModel
from twin.model import TwinModel

DAY = dt.date(2026, 12, 14)
MORNING = (dt.time(5, 0), dt.time(11, 0))


@cache
def _measured_morning() -> TrafficDay:
    """A demo morning where every train reports its measured speed (the generator's ±9 %)."""
    line = LineModel(load_line("demo"), contact_cache_bytes=UNBOUNDED)
    return generate_day(line, DAY, seed=5, hours=MORNING,
                        settings=TrafficSettings(measured_speed_share=1.0))


def _bin_bytes() -> int:
    line = LineModel(load_line("demo"))
    return contact_nbytes(line.contact("T1", "forward", line.config.consists[0].id, 1.04))


def _replay(cap: int) -> tuple[bytes, TwinHandler]:
    line = LineModel(load_line("demo"), contact_cache_bytes=cap)
    handler = TwinHandler(TwinModel(line))
    for record in _measured_morning().inputs:
        handler.handle_raw(record.kind, record.payload, record.topic)  # type: ignore[arg-type]
    return handler.snapshot(), handler


def test_the_measured_morning_spreads_over_many_speed_bins() -> None:
    traffic = _measured_morning()
    line = traffic.line
    bins = set()
    for p in traffic.passages:
        assert p.mean_speed_m_s is not None
        nominal = line.contact(p.track, p.direction, p.consist).speed.mean_speed_m_s
        bins.add((p.track, p.direction, round(p.mean_speed_m_s / nominal / SPEED_BIN)))
    assert len(bins) >= 12


@pytest.mark.parametrize("cap_bins", [0, 2])
def test_a_capped_cache_gives_the_same_snapshot_bytes_as_an_unbounded_one(cap_bins: int) -> None:
    unbounded, free = _replay(UNBOUNDED)
    capped, handler = _replay(cap_bins * _bin_bytes())
    sizes = handler.model.line.contact_cache.sizes()
    assert sizes["evictions"] > 20, sizes
    assert sizes["lru_bytes"] <= cap_bins * _bin_bytes()
    assert free.model.line.contact_cache.sizes()["evictions"] == 0
    assert capped == unbounded


def test_a_day_generated_on_a_capped_line_is_the_same_day() -> None:
    capped = LineModel(load_line("demo"), contact_cache_bytes=0)
    day = generate_day(capped, DAY, seed=5, hours=MORNING,
                       settings=TrafficSettings(measured_speed_share=1.0))
    assert capped.contact_cache.sizes()["evictions"] > 0
    assert [r.payload for r in day.inputs] == [r.payload for r in _measured_morning().inputs]


def test_the_dry_fields_do_not_keep_evicted_contacts_alive() -> None:
    _, handler = _replay(0)
    live = {id(rc) for c in handler.model.line.contact_cache.contacts() for rc in c.rails.values()}
    assert set(handler.model._dry) <= live  # only the kept (nominal) bins' rails remain


def test_the_nominal_bin_is_never_evicted() -> None:
    line = LineModel(load_line("demo"), contact_cache_bytes=0)
    consist = line.config.consists[0].id
    nominal = line.contact("T1", "forward", consist)
    spans = line.contact_spans("T1", "left")
    for k in range(-10, 11):
        line.contact("T1", "forward", consist, 1.0 + k * SPEED_BIN)
    assert line.contact("T1", "forward", consist) is nominal
    assert line.contact("T1", "forward", consist, 1.004) is nominal  # same bin
    assert line.contact_cache.sizes()["evictions"] >= 19
    assert line.contact_spans("T1", "left") == spans
    # the spans are made from the kept nominal bins: nothing estimated again for them
    kept = line.contact_cache.sizes()["kept"]
    line._spans.clear()
    assert line.contact_spans("T1", "left") == spans
    assert line.contact_cache.sizes()["kept"] == kept


def _given(line: LineModel, consist: str) -> PassageContact:
    """A multibody-like contact: the estimator's, with the flange load doubled."""
    estimated = line.contact("T1", "forward", consist)
    rails = {
        rail: dataclasses.replace(rc, q_max_j=2.0 * rc.q_max_j)
        for rail, rc in estimated.rails.items()
    }
    return dataclasses.replace(estimated, rails=rails)


def test_a_pinned_multibody_contact_is_never_evicted() -> None:
    line = LineModel(load_line("demo"), contact_cache_bytes=0)
    consist = line.config.consists[0].id
    given = _given(line, consist)
    line.set_contact("T1", "forward", consist, given)
    for scale in (1.0, 0.9, 1.1, 0.05, 2.99, 3.0, *(1.0 + k * SPEED_BIN for k in range(-10, 11))):
        assert line.contact("T1", "forward", consist, scale) is given
    # other passage types still come from the estimator
    assert line.contact("T1", "reverse", consist, 1.1) is not given
    sizes = line.contact_cache.sizes()
    assert sizes["pinned"] == 1 and sizes["pinned_bytes"] == contact_nbytes(given)


def test_the_lru_keeps_the_most_recently_used_bins_within_its_cap() -> None:
    """Against a naive LRU by bytes over the same sequence of bins.

    Bins differ a little in size (the flange forces are packed: their non-zero count moves
    with the speed), so the naive LRU weighs each bin by its own ``contact_nbytes``.
    """
    size = _bin_bytes()
    line = LineModel(load_line("demo"), contact_cache_bytes=3 * size)
    consist = line.config.consists[0].id
    sequence = [52, 53, 54, 52, 55, 56, 53, 52, 57, 54, 54, 58]
    naive: OrderedDict[int, int] = OrderedDict()
    evicted = 0
    cache = line.contact_cache
    for step, b in enumerate(sequence):
        contact = line.contact("T1", "forward", consist, b * SPEED_BIN)
        naive[b] = contact_nbytes(contact)
        naive.move_to_end(b)
        while sum(naive.values()) > 3 * size:
            naive.popitem(last=False)
            evicted += 1
        assert [k[3] for k in cache._lru] == list(naive), f"after step {step} (bin {b})"
    assert cache.sizes()["lru_bytes"] == sum(naive.values()) <= 3 * size
    assert len(naive) >= 2
    assert cache.sizes()["evictions"] == evicted


def test_threads_asking_for_bins_under_a_tiny_cap_get_the_estimators_values() -> None:
    line = LineModel(load_line("demo"), contact_cache_bytes=_bin_bytes())
    consist = line.config.consists[0].id
    reference = LineModel(load_line("demo"), contact_cache_bytes=UNBOUNDED)
    scales = [1.0 + k * SPEED_BIN for k in (-3, -2, -1, 0, 1, 2, 3)]
    expected = {s: reference.contact("T1", "forward", consist, s) for s in scales}
    errors: list[str] = []

    def ask(offset: int) -> None:
        for k in range(len(scales) * 2):
            s = scales[(k + offset) % len(scales)]
            got = line.contact("T1", "forward", consist, s)
            for rail, rc in got.rails.items():
                if not np.array_equal(rc.q_max_j, expected[s].rails[rail].q_max_j):
                    errors.append(f"scale {s} rail {rail}")

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert line.contact_cache.sizes()["lru_bytes"] <= _bin_bytes()
    assert line.contact_spans("T1", "left") == reference.contact_spans("T1", "left")


def test_the_curve_areas_do_not_keep_evicted_contacts_alive() -> None:
    from twin.results import CurveAreas

    line = LineModel(load_line("demo"), contact_cache_bytes=0)
    reference = CurveAreas(LineModel(load_line("demo"), contact_cache_bytes=UNBOUNDED))
    consist = line.config.consists[0].id
    areas = CurveAreas(line)
    for k in range(-5, 6):
        scale = 1.0 + k * SPEED_BIN
        got = areas.of(line.contact("T1", "forward", consist, scale), "T1")
        assert got == reference.of(reference.line.contact("T1", "forward", consist, scale), "T1")
    live = {id(c) for c in line.contact_cache.contacts()}
    assert set(areas._areas) <= live and len(areas._areas) == 1  # the nominal bin's
