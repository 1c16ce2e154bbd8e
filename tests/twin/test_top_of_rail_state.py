"""The top of rail's state (issue 12): arrays, a unit's holes, snapshots, roll-back, migration."""

import io
import json
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from schemas.lubricator import Lubricator
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import SNAPSHOT_FORMAT, TwinError, TwinModel, TwinSnapshot
from twin.wheels import tread_wheel

from ._helpers import small_line

CURVE = {"id": "C1", "start_m": 200, "end_m": 500, "radius_m": 300, "turns": "left",
         "cant_mm": 150, "transition_m": 30}
TOR_UNIT: dict[str, Any] = {
    "id": "fm", "track": "T1", "chainage_m": 300.2, "rails": ["left", "right"],
    "kind": "top_of_rail", "holes": {"count": 4, "spacing_m": 0.47},
    "controller": {"type": "pulses", "pulses": 2, "every_n_trains": 3,
                   "pulse_volume_cm3": 1.4, "grease_density_g_cm3": 1.0},
}
FLANGE_UNIT: dict[str, Any] = {"id": "gf", "track": "T1", "chainage_m": 215.0, "rails": ["right"]}


def line(**kw: Any) -> LineModel:
    return LineModel(small_line(curves=[CURVE], lubricators=[TOR_UNIT, FLANGE_UNIT], **kw))


def shot(lub: str, mass_g: float, time_s: float, n: int = 0, target: str = "rail") -> Dispense:
    return Dispense(f"d{n}", lub, int(time_s * 1e9), mass_g, target=target)  # type: ignore[arg-type]


def passage(n: int, time_s: float) -> Passage:
    return Passage(f"p{n}", "T1", "train", f"train{n % 2}",
                   int(time_s * 1e9), int((time_s + 60.0) * 1e9))


def test_a_top_of_rail_shot_feeds_each_hole_of_each_rail_equally_and_not_the_gauge_face() -> None:
    model = TwinModel(line())
    model.deposit(shot("fm", 2.8, 10.0))  # 2 pulses of 1.4 cm³ at 1.0 g/cm³
    for rail in ("left", "right"):
        tor = np.array(model.tor_mg[("T1", rail)])
        # holes at 300.2, 300.67, 301.14, 301.61 m: segments 300, 300, 301, 301 at dx = 1 m
        expected = np.zeros_like(tor)
        expected[300] = expected[301] = 2 * 350.0  # 1.4 g per rail, 0.35 g a hole, 2 a segment
        np.testing.assert_array_equal(tor, expected)
        assert not model.rail_mg("T1", rail).any()  # the gauge face holds none of it
    assert model.tor_ledgers["T1"].dispensed_mg == 2800.0
    assert model.reservoir_g["fm"] == 25000.0 - 2.8
    with pytest.raises(ValueError, match="read-only"):
        model.tor_mg[("T1", "left")][0] = 1.0


def test_the_adhesion_field_is_dry_where_there_is_no_product_and_lower_where_there_is() -> None:
    model = TwinModel(line())
    dry = model.adhesion_field("T1", "left")
    assert dry.shape == (1000,) and np.all(dry == dry[0]) and 0.4 < dry[0] < 0.7
    model.deposit(shot("fm", 2.8, 10.0))
    mu = model.adhesion_field("T1", "left")
    assert mu[300] < dry[0] and mu[299] == dry[0] and mu[302] == dry[0]


def test_kind_specific_fields_are_checked_with_clear_errors() -> None:
    base = {**TOR_UNIT}
    with pytest.raises(ValidationError, match="exactly one of holes .* got neither"):
        Lubricator.model_validate({**base, "holes": None})
    with pytest.raises(ValidationError, match="got both"):
        Lubricator.model_validate({**base, "bar_length_m": 1.5})
    with pytest.raises(ValidationError, match="controller must be of type pulses, got per_wheel"):
        Lubricator.model_validate({**base, "controller": {"type": "per_wheel"}})
    with pytest.raises(ValidationError, match="holes only apply to kind top_of_rail"):
        Lubricator.model_validate({**FLANGE_UNIT, "holes": {"count": 2, "spacing_m": 0.5}})
    assert Lubricator.model_validate(FLANGE_UNIT).kind == "flange"  # the default


def test_a_bar_spreads_its_shot_evenly_over_its_length() -> None:
    bar = {**TOR_UNIT, "holes": None, "bar_length_m": 3.0, "chainage_m": 300.0}
    model = TwinModel(LineModel(small_line(curves=[CURVE], lubricators=[bar])))
    model.deposit(shot("fm", 3.0, 1.0))
    tor = np.array(model.tor_mg[("T1", "left")])
    np.testing.assert_allclose(tor[300:303], 500.0, rtol=1e-12)
    assert tor.sum() == pytest.approx(1500.0, rel=1e-12) and not tor[303:].any()


def test_a_top_of_rail_unit_refuses_a_wheel_shot() -> None:
    model = TwinModel(line())
    with pytest.raises(TwinError, match="top_of_rail unit, which pumps onto the rail: target"):
        model.deposit(shot("fm", 1.0, 1.0, target="wheels"))
    assert model.total_tor_mg() == 0.0 and model.reservoir_g["fm"] == 25000.0  # nothing lost


def test_a_passage_puts_the_units_shot_on_the_top_of_rail_and_a_dry_line_reports_none() -> None:
    model = TwinModel(line())
    result = model.apply_passage(passage(1, 0.0), [])
    assert result.top_of_rail is None  # nothing on rails or treads: nothing to do
    result = model.apply_passage(passage(2, 600.0), [shot("fm", 2.8, 620.0)])
    assert result.top_of_rail is not None
    for rail in ("left", "right"):
        assert result.top_of_rail.rails[rail].deposit_mg.sum() == pytest.approx(1400.0)
    assert model.tor_ledgers["T1"].dispensed_mg == 2800.0


def test_snapshot_round_trip_and_roll_back_keep_the_top_of_rail_exactly() -> None:
    lm = line()
    model = TwinModel(lm)
    model.deposit(shot("fm", 2.8, 10.0))
    before = model.track_state("T1")
    model.apply_passage(passage(1, 60.0), [shot("fm", 2.8, 70.0, n=1)])
    changed = {k: np.array(a) for k, a in model.tor_mg.items()}
    model.restore_track_state(before)
    assert model.tor_ledgers["T1"].dispensed_mg == 2800.0
    assert all(np.array_equal(model.tor_mg[k], before.tor_mg[k[1]]) for k in lm.rails)
    model.apply_passage(passage(1, 60.0), [shot("fm", 2.8, 70.0, n=1)])  # re-applied
    assert all(np.array_equal(model.tor_mg[k], changed[k]) for k in lm.rails)
    data = model.snapshot().to_bytes()
    restored = TwinModel.restore(lm, TwinSnapshot.from_bytes(data))
    assert restored.snapshot().to_bytes() == data
    assert all(np.array_equal(restored.tor_mg[k], model.tor_mg[k]) for k in lm.rails)
    assert TwinSnapshot.from_bytes(data).migrated_from is None


def test_wheel_versions_carry_the_treads_loads_through_a_snapshot() -> None:
    lm = line()
    model = TwinModel(lm)
    model.apply_passage(passage(1, 0.0), [])
    model.wheels["train1"][-1].tor_mg["c0.b0.a0.left"] = 12.5
    data = model.snapshot().to_bytes()
    again = TwinSnapshot.from_bytes(data)
    assert again.wheels["train1"][-1].tor_mg == {"c0.b0.a0.left": 12.5}
    assert model.on_wheels_mg(top_of_rail=True) == (12.5, 0.0)
    assert model.on_wheels_mg()[0] == pytest.approx(sum(model.wheels["train1"][-1].mg.values()))


def _as_format_3(data: bytes) -> bytes:
    """``data`` as format 3 wrote it: no ``tor_<i>`` arrays, no top-of-rail header fields."""
    with np.load(io.BytesIO(data)) as npz:
        arrays = {k: npz[k] for k in npz.files if not k.startswith("tor_")}
    meta = json.loads(arrays["meta"].tobytes().decode())
    for name in ("tor_ledgers", "tor_wheels_forgotten_mg"):
        del meta[name]
    meta["format"] = 3
    for versions in meta["wheels"].values():
        for version in versions:
            del version["tor_mg"]
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def test_a_format_3_snapshot_opens_with_a_clean_top_of_rail_and_says_so(
    caplog: pytest.LogCaptureFixture,
) -> None:
    lm = line()
    model = TwinModel(lm)
    model.deposit(shot("fm", 2.8, 10.0))
    model.deposit(shot("gf", 1.0, 11.0, n=1))
    model.apply_passage(passage(1, 60.0), [])
    with caplog.at_level("INFO", logger="twin.model"):
        old = TwinSnapshot.from_bytes(_as_format_3(model.snapshot().to_bytes()))
    assert old.migrated_from == 3
    assert f"format 3 migrated to format {SNAPSHOT_FORMAT}: the top of rail opens clean" in caplog.text
    restored = TwinModel.restore(lm, old)
    assert restored.total_tor_mg() == 0.0
    assert all(not v.tor_mg for vs in restored.wheels.values() for v in vs)
    # the gauge face is the old state's, exactly
    assert all(np.array_equal(restored.rail_mg(*k), model.rail_mg(*k)) for k in lm.rails)


def test_tread_wheels_are_named_physically_on_a_reversed_track() -> None:
    consist = small_line(cars=[
        {"name": "A", "mass_t": 40.0, "length_m": 20.0, "bogie_centres_m": [3.0, 17.0],
         "bogie_wheelbase_m": 2.5, "axles_per_bogie": 2},
        {"name": "B", "mass_t": 40.0, "length_m": 20.0, "bogie_centres_m": [3.0, 17.0],
         "bogie_wheelbase_m": 2.5, "axles_per_bogie": 2},
    ]).consist("train")
    assert tread_wheel(consist, 0, 0, 0, "left", track_reversed=False) == "c0.b0.a0.left"
    # seen from the reversed track: the last car's last axle, the other side
    assert tread_wheel(consist, 0, 0, 0, "left", track_reversed=True) == "c1.b1.a1.right"
    names = {tread_wheel(consist, c, b, a, r, track_reversed=t)
             for c in (0, 1) for b in (0, 1) for a in (0, 1) for r in ("left", "right")
             for t in (False,)}
    assert len(names) == 16  # every wheel once


def test_treads_take_product_downstream_and_the_top_of_rail_balance_closes() -> None:
    from twin.summary import grease_balance, track_balance

    lm = line()
    model = TwinModel(lm)
    for n in range(12):
        shots = [shot("fm", 2.8, 600.0 * n + 5.0, n=n)] if n % 3 == 0 else []
        result = model.apply_passage(passage(n, 600.0 * n), shots)
        assert result.top_of_rail is not None
    tor = np.array(model.tor_mg[("T1", "left")])
    assert tor[310:].sum() > 0.0  # carried downstream of the holes by the treads
    assert not tor[:300].any()  # nothing upstream (every train runs forward)
    balance = grease_balance(model, interface="top_of_rail")
    assert balance.dispensed_mg == pytest.approx(4 * 2800.0)
    assert balance.consumed_mg > 0.0
    assert abs(balance.residual_mg) < 1e-9 * balance.dispensed_mg
    track = track_balance(model, "T1", interface="top_of_rail")
    assert abs(track.residual_mg) < 1e-9 * track.dispensed_mg
    # the gauge face's balance is untouched by the top of rail's product
    assert grease_balance(model).dispensed_mg == 0.0
    mu = model.adhesion_field("T1", "left")
    assert mu[320] < mu[299] == lm.params.top_of_rail.mu_dry
    with pytest.raises(ValueError, match="interface 'tread': expected one of"):
        grease_balance(model, interface="tread")


def test_a_train_brings_its_treads_load_to_its_next_passage() -> None:
    near_end = {**TOR_UNIT, "chainage_m": 990.0}  # the treads leave the track loaded
    lm = LineModel(small_line(curves=[CURVE], lubricators=[near_end]))
    model = TwinModel(lm)
    model.apply_passage(passage(0, 0.0), [shot("fm", 2.8, 5.0)])
    carried = model.wheels["train0"][-1].tor_mg
    assert sum(carried.values()) > 0.0 and len(carried) == 8  # 4 axles x 2 sides
    second = model.apply_passage(passage(2, 600.0), [])  # train0 again
    assert second.top_of_rail is not None
    brought = sum(r.wheel_in_mg for r in second.top_of_rail.rails.values())
    assert brought == pytest.approx(sum(carried.values()) * model.wheel_decay(600 * 10**9 - 60 * 10**9))


def test_the_top_of_rail_zones_and_the_treads_add_up_to_the_line_balance() -> None:
    from twin.summary import grease_balance, parts_total, wheel_balance, zone_balances

    near_end = {**TOR_UNIT, "id": "fm2", "chainage_m": 990.0}  # treads leave loaded
    lm = LineModel(small_line(curves=[CURVE], lubricators=[TOR_UNIT, near_end, FLANGE_UNIT],
                              parameters={"transport": {"rail_ageing_time_constant_h": 2.0}}))
    model = TwinModel(lm)
    for n in range(9):
        shots = [shot("fm", 2.8, 600.0 * n + 5.0, n=n), shot("fm2", 1.4, 600.0 * n + 6.0, n=100 + n)]
        model.apply_passage(passage(n, 600.0 * n), shots if n % 3 == 0 else [])
    zones = zone_balances(model, interface="top_of_rail")
    # per rail: upstream, fm's zone, fm2's zone; on both rails
    assert [(z.rail, z.lubricator) for z in zones] == [
        (r, lub) for r in ("left", "right") for lub in ("", "fm", "fm2")
    ]
    for zone in zones:
        assert abs(zone.residual_mg) <= 1e-9 * max(1.0, zone.dispensed_mg + zone.carried_in_mg)
    assert all(z.lost_mg.get("aged", 0.0) > 0.0 for z in zones if z.lubricator == "fm")
    # fm2's zone ends at the track's end: the treads take product off the track there
    assert all(z.carried_out_mg > 0.0 for z in zones if z.lubricator == "fm2")
    wheels = wheel_balance(model, interface="top_of_rail")
    assert wheels.on_rail_mg > 0.0  # on the treads
    total = parts_total(zones, wheels)
    line_balance = grease_balance(model, interface="top_of_rail")
    assert total.dispensed_mg == pytest.approx(line_balance.dispensed_mg, rel=1e-12)
    assert total.on_rails_mg + total.on_wheels_mg == pytest.approx(
        line_balance.on_rails_mg + line_balance.on_wheels_mg, rel=1e-9)
    assert abs(line_balance.residual_mg) < 1e-9 * line_balance.dispensed_mg
    # the gauge face's zones do not see the top-of-rail units
    assert {z.lubricator for z in zone_balances(model)} == {"", "gf"}


def test_a_settings_change_keeps_a_top_of_rail_unit_on_pulses() -> None:
    from schemas.lubricator import LubricatorChange, PerWheelController
    from twin.lubricator_change import SettingsChangeError, apply_change

    unit = line().lubricators["fm"]
    changed = apply_change(unit, LubricatorChange(pulses=3, every_n_trains=1))
    assert changed.controller.pulses == 3 and changed.kind == "top_of_rail"  # type: ignore[union-attr]
    with pytest.raises(SettingsChangeError, match="top_of_rail unit, .* pulses, got per_wheel"):
        apply_change(unit, LubricatorChange(controller=PerWheelController()), ("overrides", "fm"))


def test_a_refused_shot_in_a_passage_changes_nothing_first() -> None:
    """A wheel shot of a top-of-rail unit handed to ``apply_passage`` is refused before the
    rails age or the train's wheels are taken: the state is as before, byte for byte."""
    model = TwinModel(line(parameters={"transport": {"rail_ageing_time_constant_h": 2.0}}))
    model.apply_passage(passage(0, 0.0), [shot("fm", 2.8, 5.0)])
    before = model.snapshot().to_bytes()
    with pytest.raises(TwinError, match="top_of_rail unit, which pumps onto the rail"):
        model.apply_passage(passage(2, 3600.0), [shot("fm", 1.0, 3601.0, n=1, target="wheels")])
    assert model.snapshot().to_bytes() == before


def test_a_train_that_comes_back_shorter_keeps_the_missing_cars_treads_load() -> None:
    """Train X runs with two cars, then with one: the second car's treads keep their load
    (as the gauge face's wheels do), so the top of rail's balance still closes."""
    from twin.summary import grease_balance, parts_total, wheel_balance, zone_balances

    from ._helpers import METRO_CAR

    near_end = {**TOR_UNIT, "chainage_m": 990.0}  # the treads leave the track loaded
    raw = small_line(curves=[CURVE], lubricators=[near_end]).model_dump()
    raw["consists"] = [*raw["consists"],
                       {"id": "double", "max_speed_kmh": 80, "cars": [METRO_CAR, METRO_CAR]}]
    raw["traffic"]["runs"] = [{"track": "T1", "consists": ["train", "double"]}]
    model = TwinModel(LineModel(type(small_line()).model_validate(raw)))
    for n, consist in enumerate(["double", "double", "train", "train"]):
        t = 600.0 * n
        model.apply_passage(Passage(f"p{n}", "T1", consist, "X", int(t * 1e9), int((t + 60) * 1e9)),
                            [shot("fm", 2.8, t + 1.0, n=n)])
    balance = grease_balance(model, None, "top_of_rail")
    assert balance.dispensed_mg == pytest.approx(4 * 2800.0, rel=1e-12)
    parts = parts_total(zone_balances(model, interface="top_of_rail"),
                        wheel_balance(model, None, "top_of_rail"))
    assert abs(balance.residual_mg) <= 1e-9 and abs(parts.residual_mg) <= 1e-9
    second_car = {k: v for k, v in model.wheels["X"][-1].tor_mg.items() if k.startswith("c1.")}
    assert second_car and sum(second_car.values()) > 0.0  # kept from the two-car runs
