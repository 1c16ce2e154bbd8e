import json
import math

import numpy as np
import pytest

from schemas.line import LineConfig
from schemas.loading import CONFIG_DIR, load_consist
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.summary import (
    RailBalance,
    curve_summaries,
    lubricated_length_m,
    mean_wear_index_n_mm2,
    rail_balance,
    regime_name,
    zone_summaries,
)
from twin.wear import wear_regime

# mu(V) < mu_mid  <=>  exp(-c V) < 1/2  <=>  V > ln 2 / c  (1.386 mg with c = 0.5 1/mg)
THRESHOLD_MG = math.log(2.0) / 0.5


def small_line() -> LineModel:
    """1 km, one left-hand curve 200-600 m (outer rail: right), three listed lubricators."""
    consist = load_consist(CONFIG_DIR / "consists" / "emu_4car_seed000.yaml")
    config = LineConfig.model_validate(
        {
            "id": "small",
            "consists": [consist.model_dump()],
            "tracks": [
                {
                    "id": "T1",
                    "length_m": 1000.0,
                    "line_speed_kmh": 80.0,
                    "curves": [
                        {"id": "CA", "start_m": 200.0, "end_m": 600.0, "radius_m": 300.0,
                         "turns": "left", "cant_mm": 100.0, "transition_m": 30.0},
                    ],
                }
            ],
            "lubricators": [
                {"id": "L1", "track": "T1", "chainage_m": 240.5, "rails": ["right"],
                 "controller": {"type": "pulses", "pulses": 2, "every_n_trains": 1}},
                {"id": "L2", "track": "T1", "chainage_m": 400.0, "rails": ["right"],
                 "reservoir": {"capacity_kg": 25.0, "initial_kg": 1.0, "low_level_kg": 2.5}},
                {"id": "L3", "track": "T1", "chainage_m": 300.0, "rails": ["left"]},
            ],
            "traffic": {
                "periods": [{"start": "06:00", "end": "22:00", "headway_min": 10}],
                "runs": [{"track": "T1", "consists": ["emu_4car"]}],
            },
        }
    )
    return LineModel(config)


@pytest.fixture(scope="module")
def line() -> LineModel:
    return small_line()


def with_state(line: LineModel, **rails: np.ndarray) -> TwinModel:
    """A twin holding the given rail arrays (keys ``left``/``right``) on T1."""
    snapshot = TwinModel(line).snapshot()
    for rail, array in rails.items():
        snapshot.rail_mg[("T1", rail)] = np.asarray(array, dtype=np.float64)
    return TwinModel.restore(line, snapshot)


def passage(n: int = 0) -> Passage:
    return Passage(f"p{n}", "T1", "emu_4car", f"train{n}", n * 10**12, n * 10**12 + 10**11)


def test_lubricated_length_counts_segments_below_mu_mid(line: LineModel) -> None:
    right = np.zeros(1000)
    right[250:260] = THRESHOLD_MG * 1.05  # just lubricated
    right[260:270] = THRESHOLD_MG * 0.95  # just not
    right[700:705] = 100.0
    model = with_state(line, right=right)
    mu = model.mu_field("T1", "right")
    params = line.params.transport
    assert lubricated_length_m(mu, params, 1.0) == 15.0
    assert lubricated_length_m(mu, params, 1.0, 0, 400) == 10.0
    assert lubricated_length_m(mu, params, 2.0, 255, 702) == 2.0 * 7
    zones = {z.lubricator: z for z in zone_summaries(model, "T1")}
    assert zones["L1"].lubricated_length_m == 10.0
    assert zones["L2"].lubricated_length_m == 5.0
    assert zones["L3"].lubricated_length_m == 0.0
    assert zones["L1"].on_rail_mg == pytest.approx(20 * THRESHOLD_MG)
    assert zones["L2"].on_rail_mg == pytest.approx(500.0)


def test_zone_boundaries_run_to_the_next_lubricator_on_the_same_rail(line: LineModel) -> None:
    right = np.zeros(1000)
    right[239] = 1000.0  # upstream of the first lubricator: in no zone
    right[240] = 1.0  # L1's own segment (240.5 m)
    right[399] = 2.0  # last segment of L1's zone
    right[400] = 4.0  # first of L2's
    right[999] = 8.0  # track end: still L2's
    left = np.zeros(1000)
    left[300] = 16.0
    model = with_state(line, right=right, left=left)
    zones = {z.lubricator: z for z in zone_summaries(model, "T1")}
    assert [(z.rail, z.start_m, z.end_m) for z in zones.values()] == [
        ("left", 300.0, 1000.0), ("right", 240.0, 400.0), ("right", 400.0, 1000.0),
    ]
    assert zones["L1"].on_rail_mg == 3.0
    assert zones["L2"].on_rail_mg == 12.0
    assert zones["L3"].on_rail_mg == 16.0
    # state only: no passage quantities; reservoirs and their alerts
    assert all(z.applied_mg == z.consumed_mg == z.energy_j == 0.0 for z in zones.values())
    assert zones["L1"].reservoir_kg == 25.0 and not zones["L1"].low_level
    assert zones["L2"].reservoir_kg == 1.0 and zones["L2"].low_level


def test_zone_figures_of_a_passage(line: LineModel) -> None:
    model = TwinModel(line)
    shot = Dispense("d1", "L1", 0, mass_g=2.52, target="rail", train_id="train0")
    result = model.apply_passage(passage(), [shot])
    zones = {z.lubricator: z for z in zone_summaries(model, "T1", result)}
    right = result.rails["right"]
    assert zones["L1"].applied_mg == pytest.approx(2520.0)
    assert zones["L2"].applied_mg == 0.0
    assert zones["L1"].consumed_mg == pytest.approx(right.consumed_mg[240:400].sum())
    total_consumed = zones["L1"].consumed_mg + zones["L2"].consumed_mg
    assert total_consumed == pytest.approx(right.consumed_mg[240:].sum())
    assert zones["L1"].on_rail_mg + zones["L1"].consumed_mg <= 2520.0 + 1e-9
    assert zones["L1"].energy_saving_j > 0.0
    assert zones["L1"].energy_saving_j == pytest.approx(
        zones["L1"].dry_energy_j - zones["L1"].energy_j
    )
    assert zones["L2"].energy_saving_j >= 0.0
    assert zones["L1"].reservoir_kg == pytest.approx(25.0 - 0.00252)
    json.dumps([z.model_dump() for z in zones.values()], allow_nan=False)
    other = Passage("x", "T2", "emu_4car", "t", 0, 1)
    with pytest.raises(ValueError, match="not on the track T1"):
        zone_summaries(model, "T1", result.__class__(other, result.rails))


def test_curve_figures_over_the_outer_rail(line: LineModel) -> None:
    right = np.zeros(1000)
    right[300:320] = 100.0  # mu_lub there
    left = np.full(1000, 100.0)  # inner rail: not counted
    model = with_state(line, right=right, left=left)
    (curve,) = curve_summaries(model, "T1")
    params = line.params.transport
    spans = (curve.curve, curve.outer_rail, curve.start_m, curve.end_m)
    assert spans == ("CA", "right", 200.0, 600.0)
    assert curve.mu_min == pytest.approx(params.mu_lub)
    assert curve.mu_max == params.mu_dry
    assert curve.mu_mean == pytest.approx((20 * params.mu_lub + 380 * params.mu_dry) / 400)
    assert curve.lubricated_length_m == 20.0
    assert curve.on_rail_mg == 2000.0
    assert curve.energy_j == 0.0 and curve.wear_regime == "none"


def test_curve_wear_index_of_a_dry_passage(line: LineModel) -> None:
    model = TwinModel(line)
    result = model.apply_passage(passage(), [])
    (curve,) = curve_summaries(model, "T1", result)
    contact = model.passage_contact(result.passage).rails["right"]
    in_contact = contact.q_max_j[:, 200:600] > 0.0
    assert in_contact.any()
    energy = result.rails["right"].energy_j[200:600].sum()
    expected_iw = energy / np.sum(np.where(in_contact, contact.area_mm2[:, 200:600], 0.0))
    assert curve.energy_j == pytest.approx(energy)
    assert curve.energy_saving_j == pytest.approx(0.0, abs=1e-9 * energy)
    assert curve.wear_saving_ug == pytest.approx(0.0, abs=1e-9 * curve.dry_wear_ug)
    assert curve.wear_index_n_mm2 == pytest.approx(expected_iw)
    assert curve.wear_index_n_mm2 == pytest.approx(curve.dry_wear_index_n_mm2)
    assert curve.wear_regime == regime_name(expected_iw) != "none"
    assert curve.flange_contact_length_m == float(np.count_nonzero(in_contact.any(axis=0)))
    assert curve.lubricated_length_m == 0.0
    json.dumps(curve.model_dump(), allow_nan=False)


def test_lubrication_lowers_curve_energy_and_wear(line: LineModel) -> None:
    model = TwinModel(line)
    shot = Dispense("d1", "L1", 0, mass_g=5.0, target="rail", train_id="train0")
    result = model.apply_passage(passage(), [shot])
    (curve,) = curve_summaries(model, "T1", result)
    assert curve.energy_saving_j > 0.0
    assert curve.wear_saving_ug > 0.0
    assert curve.wear_index_n_mm2 < curve.dry_wear_index_n_mm2
    assert curve.lubricated_length_m > 0.0


def test_regime_names_follow_thesis_eq_22() -> None:
    for iw in (0.0, 5.0, 10.4, 50.0, 77.2, 80.0):
        assert regime_name(iw) == ["none", "mild", "severe", "catastrophic"][
            int(wear_regime(iw))
        ]
    assert regime_name(5.0) == "mild" and regime_name(50.0) == "severe"
    assert regime_name(100.0) == "catastrophic"
    assert mean_wear_index_n_mm2(10.0, 0.0) == 0.0
    assert mean_wear_index_n_mm2(500.0, 50.0) == 10.0


def test_rail_balance_closes_and_chains(line: LineModel) -> None:
    model = TwinModel(line)
    cumulative: dict[str, RailBalance] = {}
    for n in range(3):
        before = {r: float(model.rail_mg("T1", r).sum()) for r in ("left", "right")}
        shots = [
            Dispense(f"d{n}", "L1", 0, mass_g=2.52, target="rail", train_id=f"train{n}"),
            Dispense(f"w{n}", "L3", 0, mass_g=5.0, target="wheels", train_id=f"train{n}"),
        ]
        result = model.apply_passage(passage(n), shots)
        for rail, rail_result in result.rails.items():
            after = float(model.rail_mg("T1", rail).sum())
            balance = rail_balance(rail_result, before[rail], after)
            assert abs(balance.residual_mg) <= 1e-9 * max(1.0, balance.dosed_mg)
            cumulative[rail] = cumulative[rail].then(balance) if rail in cumulative else balance
    right = cumulative["right"]
    assert right.initial_on_rail_mg == 0.0 and right.dosed_mg == pytest.approx(3 * 2520.0)
    assert right.on_rail_mg == pytest.approx(float(model.rail_mg("T1", "right").sum()))
    assert abs(right.residual_mg) <= 1e-9 * right.dosed_mg
    assert cumulative["left"].dosed_mg == pytest.approx(3 * 5000.0)
    assert json.loads(json.dumps(right.to_dict()))["residual_mg"] == right.residual_mg
    with pytest.raises(ValueError, match="same rail"):
        right.then(cumulative["left"])

