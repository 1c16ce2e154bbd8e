"""Assimilation through the one handler: readings correct the twin with the ensemble on.

In event time like every item: a reading that arrives after later passages, or before a
late passage earlier than it, gives the state of in-order arrival; two runs give the same
bytes; the handler's snapshot carries the members exactly. The identifiability test makes
synthetic readings from a twin of known other parameters (``truth``) and checks that the
assimilating run's mu field is closer to it than the open-loop run's.
"""

import json
from typing import Any

import numpy as np

from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.core.state_codec import restore_handler
from tests.services.core.test_weather import event_time, feed
from tests.services.demo_day import controlled_day
from tests.twin.test_climate import line_with
from twin.geometry import RAILS
from twin.line_model import LineModel
from twin.model import TwinModel

LINE = line_with(ensemble={"members": 16})
OPEN = line_with()


def stream(n: int = 24) -> list[tuple[str, bytes]]:
    groups, _ = controlled_day(n)
    out = []
    for passage, dispenses in groups:
        out += [("dispense", dispense_event(d).model_dump_json().encode()) for d in dispenses]
        out.append(("passage", passage_event(passage).model_dump_json().encode()))
    return out


def handler(line: LineModel = LINE) -> TwinHandler:
    return TwinHandler(TwinModel(line), HandlerSettings(reorder_window_s=7200.0))


def reading(event_id: str, at_ns: int, chainage_m: float, mu: float, **kw: Any) -> tuple[str, bytes]:
    body: dict[str, Any] = {
        "kind": "friction", "event_id": event_id, "time_ns": at_ns, "track": "T1",
        "rail": "right", "chainage_m": chainage_m, "interface": "gauge_face", "mu": mu,
        "sigma": 0.02, "instrument": "hand_tribometer", **kw,
    }
    return "measurement", json.dumps(body).encode()


def greased(h: TwinHandler) -> list[float]:
    """Chainages on T1 right where the members differ (the reading can tell them apart)."""
    assert h.model.ensemble is not None
    spread = np.ptp(h.model.ensemble.rail_mg[("T1", "right")], axis=0)
    segments = np.flatnonzero(spread > 0.0)
    return [(int(i) + 0.5) * LINE.dx_m for i in segments[:: max(1, len(segments) // 6)][:6]]


def reading_slots(inputs: list[tuple[str, bytes]]) -> tuple[list[int], TwinHandler]:
    """Six times halfway between T1 passages of the stream (from the sixth on), and a handler
    fed every input before the first of them (where readings there would be taken)."""
    times = sorted(event_time(p) for k, p in inputs if k == "passage" and b'"T1"' in p)
    slots = [(a + b) // 2 for a, b in zip(times[5:], times[6:], strict=False)][:6]
    probe = handler()
    feed(probe, [(k, p) for k, p in inputs if event_time(p) < slots[0]])
    return slots, probe


def readings_between(inputs: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
    """Six readings timed between T1 passages of the stream, at greased places."""
    slots, probe = reading_slots(inputs)
    places = greased(probe)  # no ageing on this line: still greased at the later slots
    return [reading(f"r{k}", t, x, 0.3) for k, (t, x) in enumerate(zip(slots, places, strict=False))]


def same_state(a: TwinModel, b: TwinModel) -> None:
    assert a.ensemble is not None and b.ensemble is not None
    for key in a.line.rails:
        assert a.rail_mg(*key).tobytes() == b.rail_mg(*key).tobytes(), key
        assert a.ensemble.rail_mg[key].tobytes() == b.ensemble.rail_mg[key].tobytes(), key
    assert a.ledgers == b.ledgers and a.climate == b.climate


def test_a_reading_corrects_the_twin_and_its_fields_are_published() -> None:
    inputs = stream()
    readings = readings_between(inputs)
    plain, corrected = handler(), handler()
    feed(plain, inputs)
    feed(corrected, inputs)
    out = corrected.handle_raw(*readings[0])
    assert out.accepted and [f.track for f in out.fields] == ["T1", "T1"]
    assert out.residuals[0].event_id == "r0"
    assert not np.array_equal(plain.model.rail_mg("T1", "right"), corrected.model.rail_mg("T1", "right"))
    assert plain.model.rail_mg("T2", "left").tobytes() == corrected.model.rail_mg("T2", "left").tobytes()
    assert corrected.model.ledgers["T1"].lost_mg["assimilated"] != 0.0
    assert out.fields[1].mu_spread is None  # the spread when asked for (after the fields)
    spread = corrected.current_fields("T1")[1].mu_spread
    assert spread is not None and spread.shape == (3, LINE.geometry["T1"].n_segments)
    assert spread.dtype == np.float32 and np.all(spread[0] <= spread[2])


def test_late_arrivals_give_the_state_of_in_order_arrival() -> None:
    inputs = stream()
    readings = readings_between(inputs)
    in_order = sorted([*inputs, *readings], key=lambda item: event_time(item[1]))
    a, b, c = handler(), handler(), handler()
    feed(a, in_order)
    feed(b, [*inputs, *readings])  # every reading after the passages later than it
    # a late passage before a reading: the reading is re-applied after it (roll-back)
    first_reading_at = event_time(readings[0][1])
    late = max(
        i for i, (k, p) in enumerate(in_order)
        if k == "passage" and b'"T1"' in p and event_time(p) < first_reading_at
    )
    held = in_order[late]
    rest = [x for i, x in enumerate(in_order) if i != late]
    cut = rest.index(readings[0]) + 1
    feed(c, rest[:cut])  # up to the first reading, without the passage before it
    out = c.handle_raw(*held)  # late: the reading is re-applied after it
    assert out.accepted and "r0" in [r.event_id for r in out.residuals]
    feed(c, rest[cut:])
    assert len(a.residuals) == len(readings)
    same_state(a.model, b.model)
    same_state(a.model, c.model)


def test_two_runs_are_bit_identical_and_the_snapshot_is_exact() -> None:
    inputs = stream()
    readings = readings_between(inputs)
    events = [*inputs[:30], *readings, *inputs[30:]]
    a, b = handler(), handler()
    feed(a, events)
    feed(b, events)
    assert a.snapshot() == b.snapshot()
    half = handler()
    feed(half, events[:40])
    restored = restore_handler(LINE, half.snapshot(), HandlerSettings(reorder_window_s=7200.0))
    assert restored.snapshot() == half.snapshot()
    kept = 0
    for track, items in half.history.tracks.items():  # the roll-back pre-states' members too
        for mine, theirs in zip(items, restored.history.tracks[track], strict=True):
            if mine.pre is not None:
                assert theirs.pre is not None and set(theirs.pre.members) == set(RAILS)
                for rail in RAILS:
                    assert theirs.pre.members[rail].tobytes() == mine.pre.members[rail].tobytes()
                kept += 1
    assert kept > 0
    feed(half, events[40:])
    feed(restored, events[40:])
    assert restored.snapshot() == a.snapshot() == half.snapshot()


def test_with_the_ensemble_off_readings_change_nothing() -> None:
    inputs = stream(12)
    a, b = handler(OPEN), handler(OPEN)
    feed(a, inputs)
    feed(b, inputs)
    out = b.handle_raw(*reading("r1", event_time(inputs[-1][1]) - 1, 700.0, 0.3))
    assert out.accepted and out.fields == []
    assert a.model.snapshot().to_bytes() == b.model.snapshot().to_bytes()
    assert all(f.mu_spread is None for f in a.current_fields("T1"))


def rms_to(truth: TwinModel, model: TwinModel) -> float:
    errors = [
        model.mu_field(track, rail) - truth.mu_field(track, rail)
        for track in truth.line.geometry for rail in RAILS
    ]
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))


def test_assimilation_brings_mu_closer_to_a_truth_of_other_parameters() -> None:
    """Truth: twice the consumption factor and c = 0.3 m/mg; readings every third passage.

    Quoted (demo day, 60 passages, readings sigma 0.02 at greased places of both tracks'
    curves): open-loop RMS of mu against the truth and the assimilating run's.
    """
    truth_line = line_with(transport={"k_consume_mg_per_j": 0.006, "c_per_mg": 0.3})
    groups, _ = controlled_day(60)
    truth = TwinModel(truth_line)
    rng = np.random.default_rng(13)
    events: list[tuple[str, bytes]] = []
    n = 0
    for k, (passage, dispenses) in enumerate(groups):
        truth.apply_passage(passage, dispenses)
        events += [("dispense", dispense_event(d).model_dump_json().encode()) for d in dispenses]
        events.append(("passage", passage_event(passage).model_dump_json().encode()))
        if k % 3 != 2:
            continue
        geometry = truth_line.geometry[passage.track]
        for curve in geometry.curves:
            for rail in RAILS:
                x = float(rng.uniform(curve.start_m, curve.end_m))
                mu = float(truth.mu_field(passage.track, rail)[geometry.segment_of(x)])
                noisy = min(1.0, max(0.01, mu + float(rng.normal(0.0, 0.02))))
                n += 1
                events.append(reading(f"r{n}", passage.exit_time_ns + 1, x, noisy,
                                      track=passage.track, rail=rail))
    open_loop, assimilating = handler(OPEN), handler()
    feed(open_loop, events)
    feed(assimilating, events)
    before, after = rms_to(truth, open_loop.model), rms_to(truth, assimilating.model)
    print(f"identifiability: {n} readings, RMS mu open loop {before:.4f}, assimilating {after:.4f}")
    assert after < 0.95 * before
