"""Readings older than the roll-back window: predicted from the state as of their event time.

The reference is a run where the reading arrives in its event-time order (the in-window
path, ``services.core.ordering``), and, independently, a run of only the inputs timed at or
before the reading (its newest state is the state as of the reading). The demo day (both
tracks, the same nine trains on both: their wheels carry grease from one track to the
other) with the demo line's own physics (ageing, wash-off), and the default 120 s window.
"""

import io
import json
from functools import cache
from typing import Any

import numpy as np
import pytest

from schemas.measurements import FrictionReading
from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.core.reading_horizon import HORIZON_CHECKPOINT_S, item_bytes
from services.core.state_codec import restore_handler
from tests.services.core.test_weather import event_time, feed
from tests.services.demo_day import controlled_day, demo_line
from twin.model import TwinModel
from twin.observation import predict

NS = 10**9
LINE = demo_line()


@cache
def day() -> tuple[tuple[str, bytes], ...]:
    """The demo day's passages with their shots, in the order a daemon gets them."""
    groups, _ = controlled_day(10**6)
    out: list[tuple[str, bytes]] = []
    for passage, dispenses in groups:
        out += [("dispense", dispense_event(d).model_dump_json().encode()) for d in dispenses]
        out.append(("passage", passage_event(passage).model_dump_json().encode()))
    return tuple(out)


def handler(**settings: Any) -> TwinHandler:
    return TwinHandler(TwinModel(LINE), HandlerSettings(**settings))


def friction(at_ns: int, chainage_m: float, event_id: str = "tribo-late") -> bytes:
    return json.dumps({
        "kind": "friction", "event_id": event_id, "time_ns": at_ns, "track": "T1",
        "rail": "right", "chainage_m": chainage_m, "interface": "gauge_face", "mu": 0.2,
        "sigma": 0.02, "instrument": "hand_tribometer",
    }).encode()


def hours_back(hours: float) -> int:
    """A time ``hours`` before the day's last exit, half-way between two T1 exits."""
    end = max(event_time(p) for _, p in day())
    t1 = sorted(event_time(p) for k, p in day() if k == "passage" and b'"T1"' in p)
    after = next(t for t in t1 if t > end - int(hours * 3600 * NS))
    before = max(t for t in t1 if t < after)
    return (before + after) // 2


def in_order(reading: bytes, **settings: Any) -> TwinHandler:
    """The day with ``reading`` sent in its event-time order."""
    at = json.loads(reading)["time_ns"]
    inputs = list(day())
    index = next(i for i, (_, p) in enumerate(inputs) if event_time(p) > at)
    h = handler(**settings)
    feed(h, [*inputs[:index], ("measurement", reading), *inputs[index:]])
    return h


@cache
def full_day() -> bytes:
    """The state after the whole day, without any reading."""
    h = handler()
    feed(h, list(day()))
    return h.snapshot()


def late(reading: bytes) -> tuple[TwinHandler, Any]:
    """The day first, then ``reading`` (arrives hours after its time); (handler, residual)."""
    h = restore_handler(LINE, full_day())
    out = h.handle_raw("measurement", reading)
    assert out.accepted, out.errors
    [residual] = out.residuals
    return h, residual


def chainage_that_changed(at: int) -> float:
    """Where on T1 right mu at ``at`` differs most from mu at the end of the day."""
    then = handler()
    feed(then, [x for x in day() if event_time(x[1]) <= at])
    end = restore_handler(LINE, full_day())
    i = int(np.argmax(np.abs(end.model.mu_field("T1", "right") - then.model.mu_field("T1", "right"))))
    return (i + 0.5) * LINE.dx_m


def test_a_reading_six_hours_late_gets_the_prediction_of_in_order_delivery() -> None:
    at = hours_back(6.0)
    reading = friction(at, chainage_that_changed(at))
    reference = in_order(reading).residuals.residuals["tribo-late"]
    h, residual = late(reading)
    assert h.watermark_ns - at > 5 * 3600 * NS  # far outside the 120 s window
    assert (residual.predicted, residual.residual, residual.normalised) == (
        reference.predicted, reference.residual, reference.normalised
    )
    assert residual.as_of == "event_time" and residual.age_s is None
    assert h.counters.readings_from_horizon == 1 and h.counters.readings_as_of_arrival == 0
    # independently: the newest state of a run that got only the inputs up to its time
    only_before = handler()
    feed(only_before, [x for x in day() if event_time(x[1]) <= at])
    assert residual.predicted == predict(only_before.model, FrictionReading.model_validate_json(reading))
    # and not what the newest state says (the test can tell the two apart)
    assert residual.predicted != predict(h.model, FrictionReading.model_validate_json(reading))


def campaign(at: int) -> list[bytes]:
    """A field campaign at ``at`` on T1: both rails every 100 m (friction and film), and a
    span over the whole track, each a reading of its own."""
    out = []
    for rail in ("left", "right"):
        for k, chainage in enumerate(np.arange(10.5, 5600.0, 100.0)):
            common = {"time_ns": at + k * NS, "track": "T1", "rail": rail,
                      "interface": "gauge_face", "chainage_m": float(chainage)}
            out.append(json.dumps({**common, "kind": "friction", "event_id": f"f-{rail}-{k}",
                                   "mu": 0.2, "sigma": 0.02,
                                   "instrument": "hand_tribometer"}).encode())
            out.append(json.dumps({**common, "kind": "inspection", "event_id": f"i-{rail}-{k}",
                                   "film_g_per_m": 0.5, "sigma_g_per_m": 0.2}).encode())
        out.append(json.dumps({
            "kind": "friction", "event_id": f"span-{rail}", "time_ns": at, "track": "T1",
            "rail": rail, "from_m": 0.0, "to_m": 5600.0, "interface": "gauge_face",
            "mu": 0.2, "sigma": 0.02, "instrument": "hand_tribometer",
        }).encode())
    return out


def test_a_campaign_six_hours_late_matches_in_order_delivery_everywhere() -> None:
    """Every place on both rails: where the wheels brought grease from T2 too."""
    at = hours_back(6.0)
    readings = campaign(at)
    inputs = list(day())
    index = next(i for i, (_, p) in enumerate(inputs) if event_time(p) > at + 60 * NS)
    reference = handler()
    feed(reference, [*inputs[:index], *(("measurement", r) for r in readings), *inputs[index:]])
    h = restore_handler(LINE, full_day())
    feed(h, [("measurement", r) for r in readings])
    assert h.counters.readings_from_horizon == len(readings)
    late_ones, in_order_ones = h.residuals.residuals, reference.residuals.residuals
    assert late_ones.keys() == in_order_ones.keys() and len(late_ones) == len(readings)
    for event_id, residual in late_ones.items():
        assert residual.as_of == "event_time"
        assert residual.predicted == in_order_ones[event_id].predicted, event_id
    # the newest state differs in many of these places: the test tells the states apart
    newest = h.model.mu_field("T1", "right")
    differ = sum(
        late_ones[f"f-right-{k}"].predicted != newest[int(c // LINE.dx_m)]
        for k, c in enumerate(np.arange(10.5, 5600.0, 100.0))
    )
    assert differ >= 5


@pytest.mark.parametrize("hours", [0.5, 2.0, 11.0, 17.5])
def test_readings_at_many_ages_match_in_order_delivery(hours: float) -> None:
    at = hours_back(hours)
    for k, chainage in enumerate((300.0, 1234.5)):
        reading = friction(at + k * 7 * NS, chainage, event_id=f"r{k}")
        reference = in_order(reading).residuals.residuals[f"r{k}"]
        _, residual = late(reading)
        assert residual.predicted == reference.predicted, (hours, chainage)


def test_a_late_reading_leaves_the_state_as_a_run_without_it() -> None:
    at = hours_back(6.0)
    h, _ = late(friction(at, chainage_that_changed(at)))
    with_it, without = _state(h.snapshot()), _state(full_day())
    for key in ("seen_ids", "counters", "residuals", "last_event_id", "seq"):
        with_it[0].pop(key, None)
        without[0].pop(key, None)
    assert with_it[0] == without[0]  # history, horizon, trains, health ... the same
    assert with_it[1].keys() == without[1].keys()
    for name, array in with_it[1].items():
        assert array.tobytes() == without[1][name].tobytes(), name  # model and pre-states


def _state(data: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        meta = json.loads(npz["meta"].tobytes().decode())
        arrays = {name: np.array(npz[name]) for name in npz.files if name != "meta"}
    return meta, arrays


def test_a_restored_handler_predicts_a_late_reading_as_the_live_one() -> None:
    at = hours_back(6.0)
    reading = friction(at, chainage_that_changed(at))
    live = handler()
    feed(live, list(day()))
    assert any(held.segments for held in live.horizon.tracks.values())
    restored = restore_handler(LINE, live.snapshot())
    [a] = live.handle_raw("measurement", reading).residuals
    [b] = restored.handle_raw("measurement", reading).residuals
    assert a == b and a.as_of == "event_time"
    assert a.predicted == in_order(reading).residuals.residuals["tribo-late"].predicted


def test_a_reading_beyond_the_horizon_is_marked_arrival_and_counted() -> None:
    at = hours_back(6.0)
    reading = friction(at, chainage_that_changed(at))
    h = handler(reading_horizon_s=3600.0)
    feed(h, list(day()))
    out = h.handle_raw("measurement", reading)
    [residual] = out.residuals
    newest = predict(h.model, FrictionReading.model_validate_json(reading))
    assert residual.as_of == "arrival" and residual.predicted == newest
    assert residual.age_s == (h.watermark_ns - at) / NS
    assert h.counters.readings_as_of_arrival == 1 and h.counters.readings_from_horizon == 0
    # inside the shorter horizon (half an hour back) it is still at its event time
    near = friction(hours_back(0.5), 500.0, event_id="near")
    [inside] = h.handle_raw("measurement", near).residuals
    assert inside.as_of == "event_time"
    assert inside.predicted == in_order(near).residuals.residuals["near"].predicted


def test_no_horizon_keeps_nothing_and_every_late_reading_is_as_of_arrival() -> None:
    h = handler(reading_horizon_s=0.0)
    feed(h, list(day())[:400])
    assert not any(held.segments for held in h.horizon.tracks.values())
    at = event_time(list(day())[100][1])
    [residual] = h.handle_raw("measurement", friction(at, 800.0)).residuals
    assert residual.as_of == "arrival" and h.counters.readings_as_of_arrival == 1


def test_the_horizon_stays_within_its_byte_cap() -> None:
    """A flood of the day into a small cap: after every event each track holds at most it."""
    h = handler()
    cap = 1 << 20
    h.horizon.max_track_bytes = cap
    for kind, payload in day():
        assert h.handle_raw(kind, payload).accepted
        for track, held in h.horizon.tracks.items():
            assert held.held_bytes == sum(s.bytes() for s in held.segments), track
            assert held.held_bytes <= cap, track
    oldest = h.horizon.oldest_ns("T1")
    assert oldest is not None and oldest > event_time(day()[0][1]) + 3600 * NS  # some went
    # a reading before the newest change forgotten: from the newest state, said so
    floor = h.horizon.tracks["T1"].floor_key
    assert floor is not None
    [gone] = h.handle_raw("measurement", friction(floor[0] - NS, 700.0, "gone")).residuals
    assert gone.as_of == "arrival"
    # one between it and the oldest kept pre-state meets that pre-state: in order
    between = friction((floor[0] + oldest) // 2, 700.0, "between")
    [after_floor] = h.handle_raw("measurement", between).residuals
    assert after_floor.as_of == "event_time"
    assert after_floor.predicted == in_order(between).residuals.residuals["between"].predicted
    # one inside what is kept: the in-order prediction
    [kept] = h.handle_raw("measurement", friction(oldest + 600 * NS, 700.0, "kept")).residuals
    reference = in_order(friction(oldest + 600 * NS, 700.0, "kept"))
    assert kept.as_of == "event_time" and kept.predicted == reference.residuals.residuals["kept"].predicted


def test_the_default_horizon_keeps_pre_states_about_hourly() -> None:
    h = restore_handler(LINE, full_day())
    for held in h.horizon.tracks.values():
        starts = [s.start_key[0] for s in held.segments]
        assert len(starts) >= 15  # an 18 h day
        gaps = np.diff(starts) / NS
        assert (gaps >= HORIZON_CHECKPOINT_S).all() and (gaps < 2 * HORIZON_CHECKPOINT_S).all()


def test_recovery_from_an_earlier_snapshot_and_the_rest_of_the_events_predicts_the_same() -> None:
    """The daemon's path after a crash: snapshot mid-day, then the journal's events re-applied."""
    inputs = list(day())
    h = handler()
    feed(h, inputs[: len(inputs) // 2])
    recovered = restore_handler(LINE, h.snapshot())
    feed(h, inputs[len(inputs) // 2:])
    feed(recovered, inputs[len(inputs) // 2:])
    assert recovered.snapshot() == h.snapshot()  # the horizon too, bit for bit
    at = hours_back(6.0)
    reading = friction(at, chainage_that_changed(at))
    [a] = h.handle_raw("measurement", reading).residuals
    [b] = recovered.handle_raw("measurement", reading).residuals
    assert a == b and a.as_of == "event_time"


@pytest.mark.parametrize("spacing", [{"checkpoint_every": 1}, {"checkpoint_every": 64}])
def test_the_prediction_does_not_depend_on_checkpoint_spacings(spacing: dict[str, int]) -> None:
    """Roll-back checkpoints every item or every 64, horizon pre-states every 3 changes."""
    at = hours_back(6.0)
    readings = campaign(at)[::7]
    h = handler(**spacing)
    h.horizon.checkpoint_items = 3
    feed(h, list(day()))
    assert len(h.horizon.tracks["T1"].segments) > 50  # many more pre-states than hourly
    feed(h, [("measurement", r) for r in readings])
    reference = restore_handler(LINE, full_day())
    feed(reference, [("measurement", r) for r in readings])
    for event_id, residual in h.residuals.residuals.items():
        assert residual.predicted == reference.residuals.residuals[event_id].predicted, event_id


def test_the_changes_kept_stay_within_the_line_cap_and_their_estimate_covers_their_json() -> None:
    h = handler()
    cap = 400_000
    h.horizon.max_line_item_bytes = cap
    for kind, payload in day():
        assert h.handle_raw(kind, payload).accepted
        held = h.horizon.tracks.values()
        assert sum(t.item_bytes for t in held) <= cap
        for t in held:
            assert t.item_bytes == sum(item_bytes(i) for s in t.segments for i in s.items)
    # the estimate is above what the changes take in the snapshot's JSON header
    meta, _ = _state(h.snapshot())
    for track, row in meta["horizon"].items():
        items = [i for s in row["segments"] for i in s["items"]]
        assert len(json.dumps(items)) < h.horizon.tracks[track].item_bytes
    # ... and after a restore the figures are the same
    restored = restore_handler(LINE, h.snapshot())
    for track, t in restored.horizon.tracks.items():
        assert (t.item_bytes, t.held_bytes) == (
            h.horizon.tracks[track].item_bytes, h.horizon.tracks[track].held_bytes
        )


def test_with_readings_changing_the_state_a_late_one_is_still_predicted_at_event_time() -> None:
    """Assimilation's switch: the late reading goes through the one arrival hook, not place()."""
    at = hours_back(6.0)
    reading = friction(at, chainage_that_changed(at))
    h = restore_handler(LINE, full_day())
    h.timeline.readings_change_state = True
    corrected: list[tuple[str, str, float]] = []
    h._correct_at_arrival = lambda track, r, res: corrected.append(  # type: ignore[method-assign]
        (track, r.event_id, res.residual if res is not None else float("nan"))
    )
    [residual] = h.handle_raw("measurement", reading).residuals
    assert residual.as_of == "event_time"
    assert residual.predicted == in_order(reading).residuals.residuals["tribo-late"].predicted
    assert corrected == [("T1", "tribo-late", residual.residual)]
    assert not any(i.measurement for i in h.history.tracks["T1"])  # not placed in the history
