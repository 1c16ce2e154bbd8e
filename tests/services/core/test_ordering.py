"""The event-time timeline: in place, rolled back and re-applied, or late."""

from services.core.history import AppliedItem, History
from services.core.ordering import EventTimeline
from tests.services.demo_day import demo_line
from twin.events import Dispense
from twin.model import TwinModel

NS = 1_000_000_000


def timeline(window_s: int = 100) -> tuple[EventTimeline, list[int]]:
    """A timeline whose ``apply`` only notes the item's event time (s)."""
    applied: list[int] = []
    model = TwinModel(demo_line())
    history = History.empty(model.line.geometry)

    def note(track: str, item: AppliedItem) -> None:
        applied.append(item.time_ns // NS)

    return EventTimeline(model, history, window_s * NS, 1800 * NS, note), applied


def shot(time_s: int, train: str | None = None) -> Dispense:
    return Dispense(f"d{time_s}", "T1-C4-1", time_s * NS, 1.0, "rail", train_id=train)


def place(line: EventTimeline, time_s: int) -> bool:
    line.advance(time_s * NS)
    return line.place("T1", line.history.new_item(time_s * NS, None, [shot(time_s)]))


def test_an_item_inside_the_window_is_put_in_its_place_and_the_rest_re_applied() -> None:
    line, applied = timeline()
    assert place(line, 1000) and place(line, 1050)
    line.advance(1060 * NS)
    assert line.place("T1", line.history.new_item(1020 * NS, None, [shot(1020)]))
    assert applied == [1000, 1050, 1020, 1050]  # rolled back to before 1050
    assert [i.time_ns // NS for i in line.history.tracks["T1"]] == [1000, 1020, 1050]


def test_an_item_older_than_the_window_is_applied_at_once_after_the_newest() -> None:
    line, applied = timeline(window_s=10)
    assert place(line, 1000) and place(line, 1050)
    late = line.history.new_item(1020 * NS, None, [shot(1020)])
    assert not line.place("T1", late)
    assert applied == [1000, 1050, 1050] and late.time_ns == 1050 * NS  # sorts after 1050
    assert line.history.tracks["T1"][-1] is late


def test_a_shot_waits_for_its_train_and_leaves_with_its_passage_or_when_the_wait_runs_out() -> None:
    line, _ = timeline()
    assert line.place_dispense(shot(10, train="x")) == "waiting"
    assert line.place_dispense(shot(20, train="y")) == "waiting"
    line.advance(1815 * NS)  # 1805 s after the first shot: only its wait has run out
    assert [d.event_id for d in line.deposit_expired()] == ["d10"]
    assert list(line.history.pending) == ["y"]
