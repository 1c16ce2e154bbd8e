"""The measurement messages (schemas.measurements): one topic, a union on ``kind``, strict."""

import json
from typing import Any

import pytest
from pydantic import ValidationError

from schemas.measurements import EnergyReading, FrictionReading, Inspection, MeasurementEvent

FRICTION: dict[str, Any] = {
    "kind": "friction", "event_id": "m-1", "time_ns": 1_800_000_000_000_000_000, "track": "T1",
    "rail": "right", "chainage_m": 812.5, "interface": "gauge_face", "mu": 0.21, "sigma": 0.02,
    "instrument": "hand_tribometer",
}
ENERGY: dict[str, Any] = {
    "kind": "energy", "event_id": "e-1", "time_ns": 1, "track": "T1", "train_id": "r1",
    "from_m": 0.0, "to_m": 900.0, "mass_kg": 250_000.0, "mean_speed_m_s": 12.0,
    "gradient": 0.01, "frontal_area_m2": 10.0, "catenary_voltage_v": 1500.0, "power_w": 1e6,
}


def parse(data: dict[str, Any]) -> object:
    return MeasurementEvent.model_validate_json(json.dumps(data)).root


def test_each_kind_parses_to_its_model() -> None:
    assert isinstance(parse(FRICTION), FrictionReading)
    assert isinstance(parse(ENERGY), EnergyReading)
    inspection = {**FRICTION, "kind": "inspection", "event_id": "i-1", "film_class": "thin"}
    for key in ("mu", "sigma", "instrument"):
        del inspection[key]
    assert isinstance(parse(inspection), Inspection)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"kind": "gossip"}, "does not match any of the expected tags"),
        ({"mu": 0.0}, "greater than 0"),
        ({"mu": 1.6}, "less than or equal to 1.5"),
        ({"sigma": 0.0}, "greater than 0"),
        ({"mu": "0.2"}, "valid number"),  # strict: no coercion
        ({"from_m": 1.0, "to_m": 2.0}, "not both"),
        ({"chainage_m": None}, "give chainage_m"),
        ({"chainage_m": None, "from_m": 5.0, "to_m": 5.0}, "must be below"),
        ({"interface": "tread"}, "gauge_face"),
        ({"instrument": "guess"}, "hand_tribometer"),
        ({"event_id": "bad id"}, "pattern"),
        ({"extra": 1}, "Extra inputs"),
        ({"campaign": "x" * 129}, "at most 128"),
    ],
)
def test_bad_friction_readings_say_what_is_wrong(change: dict[str, Any], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        parse({**FRICTION, **change})


def test_nan_is_refused() -> None:
    with pytest.raises(ValidationError, match="finite"):
        MeasurementEvent.model_validate_json(json.dumps(FRICTION).replace("0.21", "NaN"))


def test_inspection_needs_exactly_one_finding() -> None:
    base = {k: v for k, v in FRICTION.items() if k not in ("mu", "sigma", "instrument")}
    base["kind"] = "inspection"
    with pytest.raises(ValidationError, match="exactly one of lubricant_seen"):
        parse(base)
    with pytest.raises(ValidationError, match="exactly one of lubricant_seen"):
        parse({**base, "lubricant_seen": True, "film_g_per_m": 0.01})
    with pytest.raises(ValidationError, match="sigma_g_per_m is the uncertainty"):
        parse({**base, "film_class": "dry", "sigma_g_per_m": 0.01})
    assert parse({**base, "film_g_per_m": 0.01, "sigma_g_per_m": 0.002})


def test_energy_needs_one_of_current_or_power_and_a_section() -> None:
    with pytest.raises(ValidationError, match="exactly one of current_a"):
        parse({**ENERGY, "current_a": 600.0})
    with pytest.raises(ValidationError, match="exactly one of current_a"):
        parse({k: v for k, v in ENERGY.items() if k != "power_w"})
    with pytest.raises(ValidationError, match="must be below"):
        parse({**ENERGY, "to_m": 0.0})
    reading = parse({**{k: v for k, v in ENERGY.items() if k != "power_w"}, "current_a": 600.0})
    assert isinstance(reading, EnergyReading) and reading.acceleration_m_s2 == 0.0
