"""Bus events <-> model events, and parsing of what arrives."""

import pytest

from schemas.events import DispenseEvent, PassageEvent
from schemas.lubricator import PerWheelController
from services.core.inputs import (
    InputError,
    dispense_event,
    dispense_of,
    dispensed_mass_g,
    parse_event,
    passage_event,
    passage_of,
    reported_dispense_event,
)
from tests.services.demo_day import controlled_day, demo_line
from twin.events import Dispense, Passage
from twin.model import TwinError

NS = 1_000_000_000


def test_a_passage_survives_the_bus_both_ways() -> None:
    passage = Passage("p/1", "T2", "metro_3car", "train-1", 5 * NS, 90 * NS, "reverse", 11.5)
    event = passage_event(passage)
    assert event.direction == "reverse" and event.mean_speed_m_s == 11.5
    assert passage_of(PassageEvent.model_validate_json(event.model_dump_json())) == passage


def test_a_passage_event_without_direction_runs_forward() -> None:
    event = PassageEvent(event_id="p", exit_time_ns=2, entry_time_ns=1, track="T1",
                         train_id="t", consist="metro_3car")
    assert passage_of(event).direction == "forward"


def test_controller_dispenses_survive_the_bus_both_ways() -> None:
    line = demo_line()
    groups, _ = controlled_day(6)
    shots = [d for _, dispenses in groups for d in dispenses]
    assert shots
    for shot in shots:
        assert dispense_of(dispense_event(shot), line.lubricators[shot.lubricator]) == shot


def test_pulses_become_grams_with_the_lubricators_pulse_volume_and_density() -> None:
    lub = demo_line().lubricators["T1-C4-1"]  # 1.4 cm3 per pulse, 0.9 g/cm3
    event = DispenseEvent(event_id="d", time_ns=1, lubricator=lub.id, pulses=5)
    assert dispensed_mass_g(event, lub) == pytest.approx(5 * 1.4 * 0.9)
    dispense = dispense_of(event, lub)
    assert dispense.target == "rail" and dispense.rails == lub.rails  # pulse defaults
    assert dispense.mass_g == pytest.approx(6.3)


def test_pulses_for_a_lubricator_without_a_pump_are_refused() -> None:
    lub = demo_line().lubricators["T1-C4-1"]
    per_wheel = lub.model_copy(update={"controller": PerWheelController(dose_g=0.1)})
    event = DispenseEvent(event_id="d", time_ns=1, lubricator=lub.id, pulses=5)
    with pytest.raises(TwinError, match="give mass_g"):
        dispensed_mass_g(event, per_wheel)


def test_a_lubricator_reports_a_whole_pulse_shot_as_pulses_and_anything_else_as_grams() -> None:
    lub = demo_line().lubricators["T1-C4-1"]  # 2 pulses a shot
    whole = Dispense("d1", lub.id, 7, mass_g=2 * 1.4 * 0.9, target="rail", rails=lub.rails,
                     train_id="t", reservoir_kg=3.5)
    event = reported_dispense_event(whole, lub)
    assert (event.pulses, event.mass_g, event.rails) == (2, None, None)
    assert (event.train_id, event.reservoir_kg, event.time_ns) == ("t", 3.5, 7)
    part = reported_dispense_event(Dispense("d2", lub.id, 7, mass_g=1.0, target="rail"), lub)
    assert (part.pulses, part.mass_g) == (None, 1.0)


def test_an_unknown_kind_of_event_is_an_input_error() -> None:
    with pytest.raises(InputError, match="unknown kind of event 'telemetry'"):
        parse_event("telemetry", b"{}")  # type: ignore[arg-type]
