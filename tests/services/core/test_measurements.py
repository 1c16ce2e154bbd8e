"""Field readings through the one handler: event-time prediction, roll-back, residuals, state.

The expected predictions are read by hand from the fields of a separate run that got only
the events before the reading's time (no reading at all), not from the observation operator.
"""

import json
import math
from typing import Any

import numpy as np
import pytest

from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.core.state_codec import restore_handler
from tests.services.core.test_weather import event_time, feed
from tests.services.demo_day import controlled_day
from tests.twin.test_climate import line_with
from twin.model import TwinModel

LINE = line_with()  # the demo line, no ageing or weather losses: fields are the state


def stream() -> tuple[list[tuple[str, bytes]], int]:
    """The first 20 passages of the demo day with their shots, and a time between two T1 exits.

    The time is after T1's seventh passage, which spreads what the sixth one's shots laid
    (every third train fires the units), and holds no shot of its own.
    """
    groups, _ = controlled_day(20)
    out = []
    for passage, dispenses in groups:
        out += [("dispense", dispense_event(d).model_dump_json().encode()) for d in dispenses]
        out.append(("passage", passage_event(passage).model_dump_json().encode()))
    t1 = [p.exit_time_ns for p, _ in groups if p.track == "T1"]
    return out, (t1[6] + t1[7]) // 2


def handler() -> TwinHandler:
    return TwinHandler(TwinModel(LINE), HandlerSettings(reorder_window_s=7200.0))


def reading(at_ns: int, chainage_m: float | None, **kw: Any) -> bytes:
    body: dict[str, Any] = {
        "kind": "friction", "event_id": "tribo-1", "time_ns": at_ns, "track": "T1",
        "rail": "right", "chainage_m": chainage_m, "interface": "gauge_face", "mu": 0.2,
        "sigma": 0.02, "instrument": "hand_tribometer", **kw,
    }
    return json.dumps(body).encode()


def before(inputs: list[tuple[str, bytes]], at_ns: int) -> TwinHandler:
    """A run of the inputs timed before ``at_ns`` only (no reading)."""
    h = handler()
    feed(h, [(k, p) for k, p in inputs if event_time(p) < at_ns])
    return h


def greased_place(inputs: list[tuple[str, bytes]], at_ns: int) -> tuple[float, float, float]:
    """(chainage, mu at the reading's time, mu at the end) where the two differ most on T1 right."""
    then = before(inputs, at_ns).model.mu_field("T1", "right")
    end = handler()
    feed(end, inputs)
    now = end.model.mu_field("T1", "right")
    i = int(np.argmax(np.abs(now - then)))
    assert now[i] != then[i]  # a later passage changed mu here: the test can tell the states apart
    dx = LINE.dx_m
    return (i + 0.5) * dx, float(then[i]), float(now[i])


def test_prediction_is_the_state_at_event_time_not_at_arrival() -> None:
    inputs, at = stream()
    chainage, mu_then, _ = greased_place(inputs, at)
    h = handler()
    feed(h, inputs)  # every passage first: the reading arrives last, timed between two
    out = h.handle_raw("measurement", reading(at, chainage))
    assert out.accepted and [a.kind for a in out.acks] == ["measurement"]
    assert out.fields == []  # a reading changes no field
    [res] = out.residuals
    assert res.predicted == mu_then
    assert res.residual == 0.2 - mu_then and res.normalised == (0.2 - mu_then) / 0.02
    assert (res.quantity, res.interface, res.seq) == ("mu", "gauge_face", h.seq)
    agg = h.residuals.by_curve()["T1"][res.curve]["gauge_face/mu"]
    assert (agg.count, agg.bias, agg.rms) == (1, res.residual, abs(res.residual))


def test_a_late_passage_before_the_reading_recomputes_it() -> None:
    inputs, at = stream()
    t1 = [i for i, (k, p) in enumerate(inputs) if k == "passage" and b'"T1"' in p]
    late = max(i for i in t1 if event_time(inputs[i][1]) < at)  # the last T1 one before it
    held = inputs[late]
    rest = [x for i, x in enumerate(inputs) if i != late]
    with_it = before(inputs, at).model.mu_field("T1", "right")
    without = before(rest, at).model.mu_field("T1", "right")
    i = int(np.argmax(np.abs(with_it - without)))
    assert with_it[i] != without[i]  # the held passage changed mu here
    chainage = (i + 0.5) * LINE.dx_m
    h = handler()
    feed(h, rest)
    first = h.handle_raw("measurement", reading(at, chainage)).residuals[0]
    assert first.predicted == without[i]
    out = h.handle_raw(*held)  # the passage comes late: the reading is re-applied after it
    assert out.accepted
    [again] = out.residuals
    assert again.predicted == with_it[i]
    assert again.seq == h.seq > first.seq
    assert h.residuals.residuals["tribo-1"] == again
    agg = h.residuals.by_curve()["T1"][again.curve]["gauge_face/mu"]
    assert (agg.count, agg.bias, agg.last_predicted) == (1, again.residual, again.predicted)


def test_readings_change_nothing_of_the_twin() -> None:
    inputs, at = stream()
    readings = [
        ("measurement", reading(at + k * 10**9, 100.0 * k + 5.0, event_id=f"r{k}"))
        for k in range(12)
    ]
    mixed = [x for pair in zip(inputs, readings, strict=False) for x in pair] + inputs[12:]
    a, b = handler(), handler()
    feed(a, inputs)
    feed(b, mixed)
    assert len(b.residuals) == 12
    assert a.model.snapshot().to_bytes() == b.model.snapshot().to_bytes()
    for track in LINE.geometry:
        for fa, fb in zip(a.current_fields(track), b.current_fields(track), strict=True):
            assert fa.mu.tobytes() == fb.mu.tobytes()
            assert fa.adhesion_mu.tobytes() == fb.adhesion_mu.tobytes()


def test_duplicates_and_bad_readings() -> None:
    inputs, at = stream()
    h = handler()
    feed(h, inputs[:3])
    assert h.handle_raw("measurement", reading(at, 10.0)).accepted
    dup = h.handle_raw("measurement", reading(at, 10.0))
    assert dup.duplicate and dup.acks[0].duplicate and dup.acks[0].kind == "measurement"
    assert dup.residuals == []
    bad = {
        reading(at, 10.0, event_id="b1", track="T9"): "unknown track 'T9'",
        reading(at, 99_999.0, event_id="b2"): "chainage_m 99999.0 m is beyond the end of track T1",
        reading(at, 10.0, event_id="b3", mu=-1.0): "mu: Input should be greater than 0",
        reading(at, 10.0, event_id="b4", from_m=1.0, to_m=2.0): "not both",
        b'{"kind": "friction"': "not UTF-8 JSON",
        reading(at, 10.0, event_id="b5", kind="seismic"): "does not match any of the expected tags",
        reading(at, 10.0, event_id="b6", note="x" * 20_000): "larger than the 16384 accepted",
        reading(at, None, event_id="b7", interface="top_of_rail", from_m=5.0,
                to_m=6_000.0): "to_m 6000.0 m is beyond the end of track T1",
    }
    for payload, why in bad.items():
        out = h.handle_raw("measurement", payload, topic="lubtwin/demo/events/measurement")
        assert not out.accepted and why in out.errors[0].reason, out.errors[0].reason
    assert h.handle_raw(*inputs[3]).accepted  # the twin keeps going
    assert len(h.residuals) == 1


def test_top_of_rail_and_inspections_and_energy() -> None:
    inputs, at = stream()
    h = handler()
    feed(h, inputs)
    tor = h.handle_raw("measurement", reading(at, 5.0, event_id="t1", interface="top_of_rail"))
    assert tor.residuals[0].predicted == LINE.params.top_of_rail.mu_dry  # nothing there
    seen = json.dumps({
        "kind": "inspection", "event_id": "i1", "time_ns": at, "track": "T1", "rail": "right",
        "from_m": 0.0, "to_m": 3.0, "interface": "gauge_face", "lubricant_seen": True,
    }).encode()
    [res] = h.handle_raw("measurement", seen).residuals
    assert (res.quantity, res.measured, res.sigma) == ("lubricant_seen", 1.0, 0.5)
    energy = json.dumps({
        "kind": "energy", "event_id": "e1", "time_ns": at, "track": "T1", "train_id": "x",
        "from_m": 0.0, "to_m": 500.0, "mass_kg": 2e5, "mean_speed_m_s": 12.0, "gradient": 0.0,
        "frontal_area_m2": 9.0, "catenary_voltage_v": 1500.0, "current_a": 400.0,
    }).encode()
    out = h.handle_raw("measurement", energy)
    assert out.accepted and out.acks[0].kind == "measurement" and out.residuals == []


def test_restored_state_keeps_residuals_and_their_items() -> None:
    inputs, at = stream()
    chainage, _, _ = greased_place(inputs, at)
    rest, held = inputs[:-3], inputs[-3:]
    h = handler()
    feed(h, rest)
    feed(h, [("measurement", reading(at + k, chainage + k, event_id=f"r{k}")) for k in range(4)])
    restored = restore_handler(LINE, h.snapshot(), h.settings)
    assert restored.snapshot() == h.snapshot()
    assert restored.residuals.residuals == h.residuals.residuals
    assert restored.residuals.aggregates == h.residuals.aggregates
    for x in (h, restored):
        feed(x, held)
    assert restored.snapshot() == h.snapshot()


def test_aggregates_by_hand_and_bounded_store() -> None:
    from schemas.measurements import Residual
    from services.core.residuals import ResidualStore

    def r(event_id: str, t: int, measured: float, predicted: float, curve: str = "C4") -> Residual:
        return Residual(
            line="demo", event_id=event_id, time_ns=t, track="T1", rail="right", chainage_m=1.0,
            interface="gauge_face", curve=curve, quantity="mu", measured=measured, sigma=0.1,
            predicted=predicted, residual=measured - predicted,
            normalised=(measured - predicted) / 0.1, seq=1,
        )

    store = ResidualStore(limit=3)
    assert store.record(r("a", 1, 0.3, 0.2))
    assert store.record(r("b", 2, 0.1, 0.2))
    assert store.record(r("c", 3, 0.5, 0.2))
    agg = store.aggregates[("T1", "C4", "gauge_face", "mu")]
    residuals = [0.3 - 0.2, 0.1 - 0.2, 0.5 - 0.2]
    assert agg.count == 3 and agg.bias == pytest.approx(sum(residuals) / 3, abs=1e-15)
    assert agg.rms == pytest.approx(math.sqrt(sum(v * v for v in residuals) / 3), abs=1e-15)
    assert (agg.last_time_ns, agg.last_measured) == (3, 0.5)
    assert not store.record(r("a", 1, 0.3, 0.2))  # the same again: no change
    assert store.record(r("a", 1, 0.3, 0.25))  # re-computed: replaces
    agg = store.aggregates[("T1", "C4", "gauge_face", "mu")]
    residuals[0] = 0.3 - 0.25
    assert agg.count == 3 and agg.bias == pytest.approx(sum(residuals) / 3, abs=1e-15)
    assert store.record(r("d", 4, 0.2, 0.2, curve="tangent"))  # a fourth: the oldest (a) goes
    assert set(store.residuals) == {"b", "c", "d"}
    assert store.aggregates[("T1", "C4", "gauge_face", "mu")].count == 2
    assert store.aggregates[("T1", "tangent", "gauge_face", "mu")].count == 1
    back = ResidualStore.from_meta(store.to_meta(), limit=3)
    assert back.aggregates == store.aggregates and back.residuals == store.residuals


def energy_reading(at_ns: int, train_id: str) -> bytes:
    return json.dumps({
        "kind": "energy", "event_id": "energy-1", "time_ns": at_ns, "track": "T1",
        "train_id": train_id, "from_m": 200.0, "to_m": 1400.0, "mass_kg": 2.2e5,
        "mean_speed_m_s": 11.0, "gradient": 0.0, "frontal_area_m2": 9.0,
        "catenary_voltage_v": 1500.0, "current_a": 450.0,
    }).encode()


def test_an_energy_reading_is_attributed_at_its_event_time() -> None:
    from schemas.measurements import EnergyReading
    from twin.energy_attribution import attribute_energy

    inputs, at = stream()
    t1 = [(i, json.loads(p)) for i, (k, p) in enumerate(inputs) if k == "passage" and b'"T1"' in p]
    _, held = max((x for x in t1 if x[1]["exit_time_ns"] < at), key=lambda x: x[0])
    payload = energy_reading(held["exit_time_ns"] - 30 * 10**9, held["train_id"])
    # by hand: attribute_energy on a run of the events before the reading's time only
    earlier = before(inputs, held["exit_time_ns"] - 30 * 10**9)
    expected = attribute_energy(
        LINE, earlier.model, EnergyReading.model_validate_json(payload),
        consist=held["consist"], direction=held.get("direction") or "forward",
    )
    h = handler()
    feed(h, inputs)  # every event first: the reading arrives last, before its train's exit
    [report] = h.handle_raw("measurement", payload).energy
    assert report.p_rest_w == expected.p_rest_w and report.contact_w == expected.contact_w
    assert report.per_curve_w == expected.per_curve_w and report.seq == h.seq
    assert report.contact_w != attribute_energy(  # not the fields at its arrival
        LINE, h.model, EnergyReading.model_validate_json(payload), consist=held["consist"],
    ).contact_w
    restored = restore_handler(LINE, h.snapshot(), h.settings)
    assert restored.energy == h.energy and restored.snapshot() == h.snapshot()
    # a train with no passage in the history: the line's one consist, run forward
    unknown = energy_reading(at, "no-such-train").replace(b"energy-1", b"energy-2")
    [other] = h.handle_raw("measurement", unknown).energy
    assert other.train_id == "no-such-train" and other.contact_w > 0.0
