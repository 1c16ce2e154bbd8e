"""The dedupe horizon: accepted ids expire exactly a horizon of event time behind the watermark,
and a restored handler expires exactly the same as the uninterrupted one."""

from schemas.events import DispenseEvent
from services.core.handler import HandlerSettings, TwinHandler
from services.core.state_codec import restore_handler
from tests.services.demo_day import demo_line
from twin.model import TwinModel

NS = 1_000_000_000
T0 = 1_765_000_000 * NS
HORIZON_S = 100.0


def shot(event_id: str, time_ns: int) -> DispenseEvent:
    """A dispense on no train: deposited at its time, no kernel call."""
    return DispenseEvent(event_id=event_id, time_ns=time_ns, lubricator="T1-C4-1", mass_g=0.5)


def handler() -> TwinHandler:
    return TwinHandler(TwinModel(demo_line()), HandlerSettings(dedupe_horizon_s=HORIZON_S))


def test_an_id_is_a_duplicate_up_to_the_horizon_and_forgotten_one_nanosecond_after() -> None:
    twin = handler()
    h = int(HORIZON_S * NS)
    assert twin.handle(shot("a", T0)).accepted
    # watermark exactly a horizon after "a": the cutoff is T0, "a" is still held
    assert twin.handle(shot("b", T0 + h)).accepted
    assert twin.handle(shot("a", T0)).duplicate
    assert set(twin.seen_ids) == {"a", "b"}
    # one nanosecond later "a" is older than the horizon: forgotten
    assert twin.handle(shot("c", T0 + h + 1)).accepted
    assert set(twin.seen_ids) == {"b", "c"}
    assert twin.seen_ids.time_ns("b") == T0 + h
    # out-of-order arrivals are remembered with their own event time, not the watermark
    assert twin.handle(shot("late", T0 + 2)).accepted
    assert "late" in twin.seen_ids
    assert twin.handle(shot("d", T0 + h + 3)).accepted
    assert set(twin.seen_ids) == {"b", "c", "d"}


def test_restored_handlers_expire_exactly_as_the_uninterrupted_one_and_the_set_stays_bounded() -> None:
    h = int(HORIZON_S * NS)
    # 400 events over 20 horizons, some late by up to half a horizon, a few re-sent
    events: list[tuple[str, int]] = []
    for k in range(400):
        t = T0 + k * h // 20 - (h // 2 if k % 7 == 3 else 0)
        events.append((f"e{k}", t))
        if k % 11 == 5:
            events.append((f"e{k - 1}", events[-2][1]))  # a re-send of the one before
    live, resumed = handler(), handler()
    accepted: dict[str, int] = {}
    for n, (event_id, t) in enumerate(events):
        out = live.handle(shot(event_id, t))
        if out.accepted:
            accepted[event_id] = t
        resumed.handle(shot(event_id, t))
        if n % 9 == 0:  # a restart from a snapshot every few events
            resumed = restore_handler(live.model.line, resumed.snapshot(), resumed.settings)
        cutoff = live.watermark_ns - h
        expected = {i for i, at in accepted.items() if at >= cutoff}
        assert set(live.seen_ids) == expected, n
        assert resumed.seen_ids.pairs() == live.seen_ids.pairs(), n
    assert len(live.seen_ids) <= 25  # a horizon holds 20 in-order ids and a few late ones
    assert resumed.snapshot() == live.snapshot()


def test_a_state_saved_before_ids_had_times_keeps_them_a_horizon_from_its_watermark() -> None:
    import io
    import json

    import numpy as np

    twin = handler()
    twin.handle(shot("old", T0))
    with np.load(io.BytesIO(twin.snapshot()), allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    meta = json.loads(arrays["meta"].tobytes())
    meta["seen_ids"] = [event_id for event_id, _ in meta["seen_ids"]]
    meta["watermark_ns"] = T0 + 50 * NS
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **arrays)
    restored = restore_handler(twin.model.line, buffer.getvalue(), twin.settings)
    assert restored.seen_ids.pairs() == [("old", T0 + 50 * NS)]
