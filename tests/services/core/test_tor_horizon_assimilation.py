"""Late top-of-rail readings with the ensemble on: the top of rail's twin of
``test_horizon_assimilation.py``.

In-window top-of-rail readings correct the members' top of rail and the twin's; when they
leave the roll-back history the reading horizon keeps them and its rebuild re-applies their
correction (``TwinHandler._reassimilate`` on the scratch model, whose pre-states carry the
members' top of rail). So a top-of-rail reading that arrives hours late is predicted from the
top of rail as of its time *as the live twin had it*, corrections included: bit for bit what
in-order delivery predicts.
"""

import json
from functools import cache

from services.core.handler import HandlerSettings, TwinHandler
from services.core.state_codec import restore_handler
from tests.services.core.test_horizon_assimilation import HOURS, LINE, NS
from tests.services.core.test_reading_horizon import day
from tests.services.core.test_weather import event_time, feed
from twin.model import TwinModel


def tor_reading(at_ns: int, chainage_m: float, event_id: str, mu: float = 0.45) -> tuple[str, bytes]:
    return ("measurement", json.dumps({
        "kind": "friction", "event_id": event_id, "time_ns": at_ns, "track": "T1",
        "rail": "right", "chainage_m": chainage_m, "interface": "top_of_rail", "mu": mu,
        "sigma": 0.02, "instrument": "hand_tribometer",
    }).encode())


@cache
def inputs() -> tuple[list[tuple[str, bytes]], int]:
    """The first HOURS of the demo day with a top-of-rail reading every 30 min on T1 near the
    end of the unit's product (T1-C4-1 at 705 m), and the time of the late reading."""
    events = list(day())
    start = min(event_time(p) for _, p in events)
    events = [e for e in events if event_time(e[1]) < start + int(HOURS * 3600 * NS)]
    out: list[tuple[str, bytes]] = []
    next_at = start + 1800 * NS
    k = 0
    for kind, payload in events:
        while event_time(payload) > next_at:
            out.append(tor_reading(next_at, 736.0 + 2.0 * (k % 4), f"crown-{k}"))
            next_at += 1800 * NS
            k += 1
        out.append((kind, payload))
    late_at = start + int(1.75 * 3600 * NS)
    return out, late_at


def handler() -> TwinHandler:
    h = TwinHandler(TwinModel(LINE), HandlerSettings())
    assert h.model.ensemble is not None and h.model.ensemble.tor is not None
    return h


def test_a_late_top_of_rail_reading_meets_the_corrected_top_of_rail_of_its_time() -> None:
    events, late_at = inputs()
    late = tor_reading(late_at, 740.0, "crown-late", mu=0.5)
    index = next(i for i, (_, p) in enumerate(events) if event_time(p) > late_at)
    ordered = handler()
    feed(ordered, [*events[:index], late, *events[index:]])
    expected = ordered.residuals.residuals["crown-late"]
    live = handler()
    feed(live, events)
    assert live.model.tor_ledgers["T1"].lost_mg.get("assimilated", 0.0) != 0.0
    kept = sum(1 for held in live.horizon.tracks.values() for s in held.segments
               for i in s.items if i.measurement is not None)
    assert kept > 0, "the in-window readings should have moved into the horizon"
    before = live.snapshot()
    out = live.handle_raw(*late)
    assert out.accepted, out.errors
    [residual] = out.residuals
    assert residual.as_of == "event_time" and residual.interface == "top_of_rail"
    assert residual.predicted == expected.predicted
    assert live.counters.readings_not_assimilated == 1
    again = restore_handler(LINE, before)  # the horizon's pre-states with the members' top of rail
    [restored] = again.handle_raw(*late).residuals
    assert restored.predicted == expected.predicted
    again = restore_handler(LINE, before)
    for key in LINE.rails:  # the late reading corrected nothing
        assert live.model.tor_mg[key].tobytes() == again.model.tor_mg[key].tobytes()


def test_without_the_correction_replay_the_late_prediction_differs() -> None:
    """The test above can fail: with the horizon's re-apply of corrections switched off the
    rebuilt top of rail misses them and the prediction moves."""
    events, late_at = inputs()
    late = tor_reading(late_at, 740.0, "crown-late", mu=0.5)
    index = next(i for i, (_, p) in enumerate(events) if event_time(p) > late_at)
    ordered = handler()
    feed(ordered, [*events[:index], late, *events[index:]])
    live = handler()
    live.horizon.reapply_reading = None
    feed(live, events)
    [residual] = live.handle_raw(*late).residuals
    assert residual.predicted != ordered.residuals.residuals["crown-late"].predicted
