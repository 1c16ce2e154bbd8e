"""Late readings with the assimilation ensemble on (issues 13 items 2 and 4 together).

In-window readings correct the twin; when they leave the roll-back history the reading
horizon keeps them and its rebuild re-applies their correction (``TwinHandler._reassimilate``
on the scratch model, whose pre-states carry the members). So a reading that arrives hours
late is predicted from the state as of its time *as the live twin had it*, corrections
included: bit for bit what in-order delivery predicts. A late reading itself corrects
nothing (``_correct_at_arrival``), and is counted.
"""

import json
from functools import cache

from schemas.loading import load_line
from services.core.handler import HandlerSettings, TwinHandler
from services.core.state_codec import restore_handler
from tests.services.core.test_reading_horizon import day
from tests.services.core.test_weather import event_time, feed
from twin.ensemble import with_members
from twin.line_model import LineModel
from twin.model import TwinModel

NS = 10**9
LINE = LineModel(with_members(load_line("demo"), 16))  # the demo line, 16 members
HOURS = 5.0


def reading(at_ns: int, chainage_m: float, event_id: str, mu: float = 0.15) -> tuple[str, bytes]:
    return ("measurement", json.dumps({
        "kind": "friction", "event_id": event_id, "time_ns": at_ns, "track": "T1",
        "rail": "right", "chainage_m": chainage_m, "interface": "gauge_face", "mu": mu,
        "sigma": 0.02, "instrument": "hand_tribometer",
    }).encode())


@cache
def inputs() -> tuple[list[tuple[str, bytes]], int]:
    """The first HOURS of the demo day with a corrected reading every 30 min on T1 (in time
    order, so each is assimilated in its place), and the time of the late reading."""
    events = list(day())
    start = min(event_time(p) for _, p in events)
    events = [e for e in events if event_time(e[1]) < start + int(HOURS * 3600 * NS)]
    out: list[tuple[str, bytes]] = []
    next_at = start + 1800 * NS
    k = 0
    for kind, payload in events:
        while event_time(payload) > next_at:
            out.append(reading(next_at, 780.0 + 11.0 * k, f"tribo-{k}"))
            next_at += 1800 * NS
            k += 1
        out.append((kind, payload))
    late_at = start + int(1.75 * 3600 * NS)  # between two of them, hours before the end
    return out, late_at


def handler() -> TwinHandler:
    h = TwinHandler(TwinModel(LINE), HandlerSettings())
    assert h.model.ensemble is not None and h.timeline.readings_change_state
    return h


def test_a_late_reading_meets_the_corrected_state_of_its_time() -> None:
    events, late_at = inputs()
    late = reading(late_at, 800.0, "tribo-late", mu=0.3)
    # in order: the late reading in its place
    index = next(i for i, (_, p) in enumerate(events) if event_time(p) > late_at)
    ordered = handler()
    feed(ordered, [*events[:index], late, *events[index:]])
    expected = ordered.residuals.residuals["tribo-late"]
    # late: the whole stretch first, then the reading
    live = handler()
    feed(live, events)
    assert live.model.ensemble is not None
    kept = sum(1 for held in live.horizon.tracks.values() for s in held.segments
               for i in s.items if i.measurement is not None)
    assert kept > 0, "the in-window readings should have moved into the horizon"
    before = live.snapshot()
    out = live.handle_raw(*late)
    assert out.accepted, out.errors
    [residual] = out.residuals
    assert residual.as_of == "event_time"
    assert residual.predicted == expected.predicted
    assert live.counters.readings_not_assimilated == 1
    # a restored twin (the horizon's pre-states with their members) predicts it the same
    again = restore_handler(LINE, before)
    [restored] = again.handle_raw(*late).residuals
    assert restored.predicted == expected.predicted
    # the late reading corrected nothing of the twin (its rails stay as before it)
    again = restore_handler(LINE, before)
    for track in LINE.geometry:
        for rail in ("left", "right"):
            assert (live.model.rail_mg(track, rail) == again.model.rail_mg(track, rail)).all()


def test_without_the_correction_replay_the_late_prediction_differs() -> None:
    """The test above can fail: with the horizon's re-apply of corrections switched off the
    rebuilt state misses them and the prediction moves."""
    events, late_at = inputs()
    late = reading(late_at, 800.0, "tribo-late", mu=0.3)
    index = next(i for i, (_, p) in enumerate(events) if event_time(p) > late_at)
    ordered = handler()
    feed(ordered, [*events[:index], late, *events[index:]])
    live = handler()
    live.horizon.reapply_reading = None
    feed(live, events)
    [residual] = live.handle_raw(*late).residuals
    assert residual.predicted != ordered.residuals.residuals["tribo-late"].predicted
