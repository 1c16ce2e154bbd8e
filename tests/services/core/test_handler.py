"""The one handler: pairing, event-time windows, roll-back, idempotence, bad input."""

import json
import math

import numpy as np
import pytest

from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.core.state_codec import restore_handler
from tests.services.demo_day import controlled_day, demo_line
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import TwinModel

NS = 1_000_000_000


def demo() -> LineModel:
    return demo_line()


def reference(n: int) -> tuple[list[tuple[Passage, list[Dispense]]], TwinModel]:
    """The first n passages of a demo day with their controller dispenses, applied in order."""
    return controlled_day(n)


def same_rails(a: TwinModel, b: TwinModel) -> bool:
    """Both interfaces of every rail: the gauge face and the top of rail (issue 12)."""
    return all(
        np.array_equal(a.rail_mg(*key), b.rail_mg(*key))
        and np.array_equal(a.tor_mg[key], b.tor_mg[key])
        for key in a.line.rails
    )


def feed(handler: TwinHandler, events: list[tuple[str, bytes]]) -> None:
    for kind, payload in events:
        out = handler.handle_raw(kind, payload)  # type: ignore[arg-type]
        assert not out.errors, out.errors


def raw(groups, dispense_first: bool = True) -> list[tuple[str, bytes]]:  # type: ignore[no-untyped-def]
    events = []
    for passage, dispenses in groups:
        p = [("passage", passage_event(passage).model_dump_json().encode())]
        d = [("dispense", dispense_event(x).model_dump_json().encode()) for x in dispenses]
        events += d + p if dispense_first else p + d
    return events


def test_in_order_events_give_the_model_state_and_fields_carry_sequence_numbers() -> None:
    groups, expected = reference(40)
    handler = TwinHandler(TwinModel(demo()))
    seqs = []
    for kind, payload in raw(groups):
        out = handler.handle_raw(kind, payload)  # type: ignore[arg-type]
        assert out.accepted and out.acks[-1].seq == handler.seq
        seqs += [f.seq for f in out.fields]
    assert same_rails(handler.model, expected)
    assert seqs == sorted(seqs) and len(seqs) == 2 * len(groups)
    assert handler.counters.passages_applied == 40
    # the reference model records its wheels (the simulator's figures); the handler, which
    # publishes none, does not, and its state is the same to the bit (same_rails above)
    assert expected.record_wheels and not handler.model.record_wheels
    for result in handler.last_results.values():
        assert all(r.records_mu.shape[0] == 0 == len(r.recorded_wheels) for r in result.rails.values())


def test_dispense_after_its_passage_is_reapplied_from_the_kept_state() -> None:
    groups, expected = reference(40)
    handler = TwinHandler(TwinModel(demo()))
    feed(handler, raw(groups, dispense_first=False))
    assert same_rails(handler.model, expected)
    assert handler.counters.reapplied == sum(len(d) for _, d in groups)


def test_passages_out_of_order_inside_the_window_are_put_in_their_place() -> None:
    groups, expected = reference(40)
    shuffled = []
    for i in range(0, len(groups) - 1, 2):
        shuffled += [groups[i + 1], groups[i]]
    handler = TwinHandler(TwinModel(demo()))
    feed(handler, raw(shuffled))
    assert same_rails(handler.model, expected)


def test_dispense_after_the_window_goes_on_the_rail_and_is_counted() -> None:
    groups, _ = reference(12)
    handler = TwinHandler(TwinModel(demo()), HandlerSettings(reorder_window_s=1.0))
    events = raw(groups, dispense_first=False)
    # hold back the first dispense until the end: far beyond the 1 s window
    first = next(i for i, (kind, _) in enumerate(events) if kind == "dispense")
    late = events.pop(first)
    feed(handler, events + [late])
    assert handler.counters.late_dispenses == 1
    before = handler.model.total_on_rails_mg()
    assert before > 0.0


def test_dispense_whose_train_never_comes_goes_on_the_rail_after_the_wait() -> None:
    line = demo()
    handler = TwinHandler(TwinModel(line), HandlerSettings(dispense_wait_s=60.0))
    lub = next(lub for lub in line.lubricators.values() if lub.kind == "flange")
    shot = {"event_id": "d1", "time_ns": 1000 * NS, "lubricator": lub.id, "mass_g": 2.0,
            "train_id": "ghost"}
    feed(handler, [("dispense", json.dumps(shot).encode())])
    assert handler.model.total_on_rails_mg() == 0.0  # waiting for its train
    later = {**shot, "event_id": "d2", "time_ns": 1061 * NS, "train_id": None, "mass_g": 0.0}
    feed(handler, [("dispense", json.dumps(later).encode())])
    assert handler.counters.orphan_dispenses == 1
    # on the rail at its own time (1000 s); the demo line's rails age (tau 24 h) until the
    # next event there, 61 s later: 2000 mg exp(-61 s / 86400 s)
    assert handler.model.total_on_rails_mg() == pytest.approx(2000.0 * math.exp(-61 / 86400))


def test_duplicates_are_ignored_and_counted() -> None:
    groups, expected = reference(5)
    handler = TwinHandler(TwinModel(demo()))
    events = raw(groups)
    feed(handler, events)
    for kind, payload in events[:3]:
        out = handler.handle_raw(kind, payload)  # type: ignore[arg-type]
        assert out.duplicate and out.acks[0].duplicate and not out.fields
    assert handler.counters.duplicates == 3
    assert same_rails(handler.model, expected)


@pytest.mark.parametrize(
    ("kind", "payload", "reason"),
    [
        ("passage", b"\xff\xfe", "not UTF-8 JSON"),
        ("passage", b"{not json", "not UTF-8 JSON"),
        ("passage", b" " * 20_000, "larger than"),
        ("passage", b'{"event_id": "x"}', "exit_time_ns"),
        ("passage", b'{"event_id":"x","exit_time_ns":"5","entry_time_ns":1,"track":"T1",'
                    b'"train_id":"t","consist":"metro_3car"}', "valid integer"),
        ("passage", b'{"event_id":"x","exit_time_ns":5,"entry_time_ns":1,"track":"T1",'
                    b'"train_id":"t","consist":"metro_3car","mean_speed_m_s":NaN}', "finite"),
        ("passage", b'{"event_id":"x","exit_time_ns":5,"entry_time_ns":1,"track":"T9",'
                    b'"train_id":"t","consist":"metro_3car"}', "unknown track"),
        ("passage", b'{"event_id":"x","exit_time_ns":5,"entry_time_ns":1,"track":"T1",'
                    b'"train_id":"t","consist":"tram"}', "unknown consist"),
        ("passage", b'{"event_id":"x","exit_time_ns":1,"entry_time_ns":5,"track":"T1",'
                    b'"train_id":"t","consist":"metro_3car"}', "must not be after"),
        ("dispense", b'{"event_id":"y","time_ns":1,"lubricator":"nope","mass_g":1}',
         "unknown lubricator"),
        ("dispense", b'{"event_id":"y","time_ns":1,"lubricator":"T1-C4-1","mass_g":-1}',
         "greater than or equal"),
        ("dispense", b'{"event_id":"y","time_ns":1,"lubricator":"T1-C4-1"}', "exactly one"),
        ("dispense", b'{"event_id":"y","time_ns":1,"lubricator":"T1-C4-1","mass_g":1,'
                     b'"extra":2}', "Extra inputs"),
        ("dispense", b'{"event_id":"y","time_ns":1,"lubricator":"T1-C4-1","mass_g":1,'
                     b'"rails":["middle"]}', "rails"),
        ("dispense", b'[1, 2]', "invalid dispense"),
    ],
)
def test_bad_input_is_rejected_with_a_reason_and_the_next_good_event_applies(
    kind: str, payload: bytes, reason: str
) -> None:
    groups, _ = reference(1)
    handler = TwinHandler(TwinModel(demo()))
    out = handler.handle_raw(kind, payload)  # type: ignore[arg-type]
    assert not out.accepted and len(out.errors) == 1
    assert reason in out.errors[0].reason
    assert out.errors[0].payload  # the offending payload, truncated
    assert len(out.errors[0].payload) <= 1400
    assert handler.counters.rejected == 1
    good = handler.handle(passage_event(groups[0][0]))
    assert good.accepted and good.fields


def test_pulses_are_converted_with_the_lubricators_pulse_volume() -> None:
    handler = TwinHandler(TwinModel(demo()))
    # a flange greaser (the demo's T1-C4-1 puts its shots on the top of rail, issue 12)
    shot = {"event_id": "p1", "time_ns": NS, "lubricator": "T1-C2-1", "pulses": 2}
    feed(handler, [("dispense", json.dumps(shot).encode())])
    assert handler.model.total_on_rails_mg() == pytest.approx(2 * 1.4 * 0.9 * 1000.0)


def test_snapshot_restore_continues_bit_identically() -> None:
    groups, expected = reference(40)
    events = raw(groups, dispense_first=False)
    a = TwinHandler(TwinModel(demo()))
    feed(a, events[:97])
    blob = a.snapshot()
    b = restore_handler(demo(), blob)
    assert b.snapshot() == blob
    feed(a, events[97:])
    feed(b, events[97:])
    assert same_rails(b.model, expected) and a.snapshot() == b.snapshot()


def test_health_flags_a_lubricator_that_reports_no_shots() -> None:
    groups, _ = reference(12)
    handler = TwinHandler(TwinModel(demo()))
    silent = "T1-C4-1"
    events = []
    for passage, dispenses in groups:
        events += [("dispense", dispense_event(d).model_dump_json().encode())
                   for d in dispenses if d.lubricator != silent]
        events.append(("passage", passage_event(passage).model_dump_json().encode()))
    feed(handler, events)
    health = handler.lubricator_health()
    assert health[silent]["status"].startswith("no shots reported")
    assert health["T1-C5-1"]["status"] == "ok"
    assert health[silent]["reservoir_source"] == "modelled"


def test_published_summary_validates_against_its_schema_model() -> None:
    from schemas.summary import SummaryMessage
    from services.core.summaries import line_summary, track_summary

    groups, _ = reference(6)
    handler = TwinHandler(TwinModel(demo()))
    feed(handler, raw(groups))
    tracks = {t: track_summary(handler, t) for t in demo().geometry}
    message = SummaryMessage.model_validate(line_summary(handler, tracks))
    assert message.tracks["T1"].curves[3].curve == "C4"
    assert message.counters.passages_applied == 6


def test_deeply_nested_json_under_the_size_limit_is_rejected_not_raised() -> None:
    handler = TwinHandler(TwinModel(demo()))
    out = handler.handle_raw("passage", b"[" * 15_000)
    assert not out.accepted and "nested too deeply" in out.errors[0].reason


def test_a_message_refused_before_the_handler_sees_it_is_counted_with_its_report() -> None:
    handler = TwinHandler(TwinModel(demo()))
    out = handler.reject("lubtwin/demo/events/odd", "unknown kind of event 'odd'", b"\xff")
    assert handler.counters.rejected == 1 and handler.seq == 0 and not out.accepted
    report = out.errors[0]
    assert (report.line, report.topic, report.payload_encoding) == (
        "demo", "lubtwin/demo/events/odd", "base64")


def test_an_unknown_kind_of_event_is_rejected_not_raised() -> None:
    handler = TwinHandler(TwinModel(demo()))
    out = handler.handle_raw("telemetry", b"{}")  # type: ignore[arg-type]
    assert not out.accepted and "unknown kind of event" in out.errors[0].reason
