"""``twin.energy_attribution``: P_rest of an on-board reading and its split over the curves.

The hand-computed cases use a small line with two curves and a contact given by hand (as a
multibody file would give it, ``LineModel.set_contact``), so every joule is known: the shares
and powers below are worked out on paper in the comments, not by the code under test.
"""

import dataclasses

import numpy as np
import pytest

from schemas.loading import load_line
from schemas.measurements import EnergyReading, MeasurementEvent
from schemas.parameters import DragParameters
from tests.twin._helpers import small_line
from tests.twin.test_tread_thesis import thesis_rest_kw
from twin.contact import PassageContact, RailContact
from twin.energy_attribution import (
    TANGENT,
    GivenFields,
    SectionEnergy,
    attribute_energy,
    baseline_from_dry_run,
    dry_fields,
    rest_power,
    section_weights,
)
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.speed import SpeedProfile
from twin.tread import TreadContact

N = 1000  # segments of 1 m
C1 = {"id": "C1", "start_m": 200.0, "end_m": 350.0, "radius_m": 300.0, "turns": "left"}
C2 = {"id": "C2", "start_m": 500.0, "end_m": 650.0, "radius_m": 300.0, "turns": "right"}


def hand_contact(line: LineModel, *, reverse: bool = False) -> PassageContact:
    """Two wheels; 10 m/s everywhere. Flange q at mu = 1 (J per segment and wheel): C1 (left
    turn, right rail outside) 100 and 50, C2 (right turn, left rail outside) 200 and 100.
    Tread q per wheel on each rail: 5 in the curves, 1 on tangent track."""
    nominal = line.contact("T1", "reverse" if reverse else "forward", "train")
    right = np.zeros((2, N))
    right[:, 200:350] = [[100.0], [50.0]]
    left = np.zeros((2, N))
    left[:, 500:650] = [[200.0], [100.0]]
    tread = np.ones((2, N))
    tread[:, 200:350] = 5.0
    tread[:, 500:650] = 5.0
    if reverse:  # columns in travel order
        right, left, tread = right[:, ::-1], left[:, ::-1], tread[:, ::-1]
    zero = np.zeros((2, N))
    area = np.full((2, N), 50.0)
    load = np.full(2, 60e3)
    return dataclasses.replace(
        nominal,
        reverse=reverse,
        speed=SpeedProfile(np.full(N, 10.0), N / 10.0, float(N)),
        rails={
            "right": RailContact.build(right, zero, zero, area),
            "left": RailContact.build(left, zero, zero, area),
        },
        tread={rail: TreadContact.build(tread, load) for rail in ("left", "right")},
    )


def hand_line(*, reverse: bool = False) -> LineModel:
    line = LineModel(small_line(curves=[C1, C2], length_m=float(N)))
    direction = "reverse" if reverse else "forward"
    line.set_contact("T1", direction, "train", hand_contact(line, reverse=reverse))
    return line


def greased(line: LineModel) -> GivenFields:
    """Gauge face: right rail 0.15 on 200-300 m, else 0.45 (dry). Top of rail: 0.35 on both
    rails in C2, else 0.5."""
    right = np.full(N, 0.45)
    right[200:300] = 0.15
    tor = np.full(N, 0.5)
    tor[500:650] = 0.35
    return GivenFields(
        {("T1", "right"): right, ("T1", "left"): np.full(N, 0.45)},
        {("T1", "right"): tor, ("T1", "left"): tor},
        {"T1": N},
    )


def reading(**update: float) -> SectionEnergy:
    """100 t at 10 m/s, +0.2 m/s², 1 % up, 10 m², 1500 V, 400 A, over 250-600 m."""
    base = SectionEnergy(
        track="T1", from_m=250.0, to_m=600.0, mass_kg=1e5, mean_speed_m_s=10.0,
        frontal_area_m2=10.0, catenary_voltage_v=1500.0, train_id="train-7", current_a=400.0,
        acceleration_m_s2=0.2, gradient=0.01,
    )
    return dataclasses.replace(base, **update)


# P_rest by hand (W): P_tot 400 × 1500 = 600 000; P_kin 1e5 × 10 × 0.2 = 200 000;
# P_pot 1e5 × 9.81 × 10 × 0.01 = 98 100; P_drag 0.5 × 1.09 × 0.81 × 10 × 10³ = 4 414.5.
P_REST_W = 600_000.0 - 200_000.0 - 98_100.0 - 4_414.5  # 297 485.5
# The twin's energy over 250-600 m (J), greased fields:
#   C1 250-350: flange right (100 + 50) × (50 × 0.15 + 50 × 0.45) = 4 500; tread 2 rails ×
#               2 wheels × 5 × 100 × 0.5 = 1 000                                    -> 5 500
#   tangent 350-500: 2 × 2 × 1 × 150 × 0.5                                          ->   300
#   C2 500-600: flange left (200 + 100) × 100 × 0.45 = 13 500; tread 2 × 2 × 5 × 100 × 0.35
#               = 700                                                               -> 14 200
#   total 20 000 J over 350 m / 10 m/s = 35 s.
# Dry (flange 0.45, top of rail 0.53, the defaults): C1 150 × 100 × 0.45 + 2 × 2 × 5 × 100 ×
# 0.53 = 6 750 + 1 060; tangent 2 × 2 × 150 × 0.53 = 318; C2 13 500 + 1 060: 22 688 J.
DRY_J = 6_750.0 + 1_060.0 + 318.0 + 13_500.0 + 1_060.0
SHARES = {"C1": 5_500 / 20_000, TANGENT: 300 / 20_000, "C2": 14_200 / 20_000}


def test_rest_power_by_hand() -> None:
    decomposition, sigma = rest_power(reading())
    assert float(decomposition.kinetic_w[0]) == pytest.approx(200_000.0, rel=1e-12)
    assert float(decomposition.drag_w[0]) == pytest.approx(4_414.5, rel=1e-12)
    assert float(decomposition.rest_w[0]) == pytest.approx(P_REST_W, rel=1e-12)
    assert sigma == pytest.approx(0.02 * 600_000.0)  # the assumed 2 % of P_tot
    # power instead of current, and the reading's own sigma
    decomposition, sigma = rest_power(
        reading(current_a=None, power_w=600_000.0, p_rest_sigma_w=5_000.0)  # type: ignore[arg-type]
    )
    assert float(decomposition.rest_w[0]) == pytest.approx(P_REST_W, rel=1e-12)
    assert sigma == 5_000.0
    # braking downhill: the kinetic and potential terms change sign
    decomposition, _ = rest_power(reading(acceleration_m_s2=-0.2, gradient=-0.01))
    assert float(decomposition.rest_w[0]) == pytest.approx(
        600_000.0 + 200_000.0 + 98_100.0 - 4_414.5, rel=1e-12
    )
    thesis, _ = rest_power(reading(), DragParameters(thesis_form=True))
    assert float(thesis.rest_w[0]) == pytest.approx(P_REST_W - 4_414.5, rel=1e-12)


def test_shares_and_powers_over_two_curves_by_hand() -> None:
    line = hand_line()
    assert (line.params.transport.mu_dry, line.params.top_of_rail.mu_dry) == (0.45, 0.53)
    out = attribute_energy(line, greased(line), reading(), consist="train")
    assert out.passage_train_id == "train-7"
    assert out.duration_s == pytest.approx(35.0)
    assert out.shares == pytest.approx(SHARES, rel=1e-12)
    assert list(out.shares) == ["C1", "C2", TANGENT]
    assert out.p_rest_w == pytest.approx(P_REST_W, rel=1e-12)
    assert out.per_curve_w == pytest.approx({k: s * P_REST_W for k, s in SHARES.items()})
    assert sum(out.per_curve_w.values()) == pytest.approx(P_REST_W, rel=1e-12)
    assert out.contact_w == pytest.approx(20_000.0 / 35.0, rel=1e-12)
    assert out.dry_contact_w == pytest.approx(DRY_J / 35.0, rel=1e-12)
    assert out.predicted_change_w == pytest.approx((20_000.0 - DRY_J) / 35.0, rel=1e-12)
    assert out.predicted_w is None and out.residual_w is None


def test_the_same_from_the_other_end() -> None:
    """Running reverse (columns in travel order from the far end) attributes the same way."""
    line = hand_line(reverse=True)
    out = attribute_energy(
        line, greased(line), reading(), consist="train", direction="reverse"
    )
    assert out.shares == pytest.approx(SHARES, rel=1e-12)
    assert out.contact_w == pytest.approx(20_000.0 / 35.0, rel=1e-12)


def test_power_is_energy_over_the_readings_time_on_the_section() -> None:
    """At 12 m/s the train spends 350 / 12 s on the section; the hand contact (given for every
    speed, as a contact file is) dissipates the same 20 000 J: 685.71 W. The kinetic term is
    1e5 × 12 × 0.2 = 240 000 W."""
    line = hand_line()
    out = attribute_energy(line, greased(line), reading(mean_speed_m_s=12.0), consist="train")
    assert out.duration_s == pytest.approx(350.0 / 12.0, rel=1e-12)
    assert out.contact_w == pytest.approx(20_000.0 * 12.0 / 350.0, rel=1e-12)
    assert float(out.decomposition.kinetic_w[0]) == pytest.approx(240_000.0, rel=1e-12)


def test_prediction_with_a_baseline_from_the_dry_run() -> None:
    """Baseline = dry run's P_rest less the twin's dry contact; prediction = baseline + contact.

    Greased run drawing 399.9 A: P_rest 297 485.5 - 150 = 297 335.5 W; predicted 297 485.5 -
    22 688 / 35 + 20 000 / 35 = 297 408.70 W; residual -73.20 W; the split is of P_rest less
    the baseline."""
    line = hand_line()
    dry = attribute_energy(line, dry_fields(line), reading(), consist="train")
    assert dry.predicted_change_w == 0.0
    baseline = baseline_from_dry_run(dry)
    assert baseline == pytest.approx(P_REST_W - DRY_J / 35.0, rel=1e-12)
    out = attribute_energy(
        line, greased(line), reading(current_a=399.9), consist="train", baseline_w=baseline
    )
    assert out.p_rest_w == pytest.approx(P_REST_W - 150.0, rel=1e-12)
    assert out.predicted_w == pytest.approx(297_408.7, abs=0.01)
    assert out.residual_w == pytest.approx(-73.2, rel=1e-9)
    assert out.sigma_w == pytest.approx(0.02 * 599_850.0)  # 11 997 W
    assert out.normalised_residual == pytest.approx(-73.2 / 11_997.0, rel=1e-9)
    attributed = P_REST_W - 150.0 - baseline  # 22 688 / 35 - 150 = 498.23 W
    assert out.per_curve_w == pytest.approx({k: s * attributed for k, s in SHARES.items()})


def test_section_edges_inside_segments_count_by_overlap() -> None:
    line = hand_line()
    geometry = line.geometry["T1"]
    weights = section_weights(geometry, 249.25, 600.5)
    assert weights[249] == pytest.approx(0.75) and weights[600] == pytest.approx(0.5)
    assert weights[250:600].min() == 1.0 and weights.sum() == pytest.approx(351.25)
    out = attribute_energy(
        line, greased(line), reading(from_m=249.25, to_m=600.5), consist="train"
    )
    # C1 gains 0.75 m of 150 J × 0.15 + 2 × 2 × 5 × 0.5 = 32.5 J/m: 24.375 J; C2 0.5 m of
    # 300 × 0.45 + 2 × 2 × 5 × 0.35 = 142 J/m: 71 J; tangent unchanged
    c1, c2 = 5_500.0 + 24.375, 14_200.0 + 71.0
    assert out.shares["C1"] == pytest.approx(c1 / (c1 + c2 + 300.0), rel=1e-12)


@pytest.mark.parametrize("cut_m", [425.0, 517.3, 800.5])
def test_contact_energy_adds_over_adjacent_sections(cut_m: float) -> None:
    """Demo T1 (estimator contact, dry), each section read at the profile's own mean speed over
    it: energy over 400-cut and cut-1300 m is that over 400-1300 m, in total and per curve (a
    section cut inside a segment or a curve)."""
    line = LineModel(load_line("demo"))
    fields = TwinModel(line)
    speed = line.contact("T1", "forward", "metro_3car").speed.speed_m_s

    def energy(lo: float, hi: float) -> dict[str, float]:
        geometry = line.geometry["T1"]
        time_s = float(np.sum(section_weights(geometry, lo, hi) * geometry.dx_m / speed))
        r = reading(from_m=lo, to_m=hi, mean_speed_m_s=(hi - lo) / time_s, mass_kg=142_900.0)
        out = attribute_energy(line, fields, r, consist="metro_3car")
        total = out.contact_w * out.duration_s
        return {key: share * total for key, share in out.shares.items()} | {"all": total}

    whole, first, second = energy(400.0, 1300.0), energy(400.0, cut_m), energy(cut_m, 1300.0)
    for key, joules in whole.items():
        assert first.get(key, 0.0) + second.get(key, 0.0) == pytest.approx(joules, rel=1e-9)
    assert whole["C4"] > whole["C3"] > whole["C5"] > 0.0  # the 300 m curve takes the most


@pytest.mark.parametrize("dx", [0.5, 2.0])
def test_estimated_contact_power_does_not_depend_on_dx(dx: float) -> None:
    """Estimator contact (dry) over 233.3-611.7 m at dx = 0.5 / 2 m against dx = 1 m: within
    0.1 % (measured 0.02 / 0.03 %; the curve ends fall on segment edges differently)."""
    def power(dx_m: float) -> tuple[float, dict[str, float]]:
        config = small_line(curves=[C1, C2], length_m=float(N))
        config = config.model_copy(update={"segment_length_m": dx_m})
        line = LineModel(config)
        r = reading(from_m=233.3, to_m=611.7, mean_speed_m_s=16.0)
        out = attribute_energy(line, dry_fields(line), r, consist="train")
        return out.contact_w, out.shares
    ref_w, ref_shares = power(1.0)
    got_w, got_shares = power(dx)
    assert ref_w > 0.0
    assert got_w == pytest.approx(ref_w, rel=1e-3)
    assert got_shares["C1"] == pytest.approx(ref_shares["C1"], abs=1e-3)


def test_demo_curve_4_dry_and_hlk_against_the_thesis() -> None:
    """Demo C4 (690-1010 m), metro_3car at its profile's mean speed there: the twin's dry
    contact power is test_tread_thesis' 58.9 kW; a fresh TwinModel is dry rail; at HLK top of
    rail (0.35 on C4) the predicted change is -8.0 kW, 0.44 of the thesis' P_rest drop."""
    line = LineModel(load_line("demo"))
    geometry = line.geometry["T1"]
    contact = line.contact("T1", "forward", "metro_3car")
    run_s = float(np.sum(geometry.dx_m / contact.speed.speed_m_s[690:1010]))
    r = reading(from_m=690.0, to_m=1010.0, mean_speed_m_s=320.0 / run_s, mass_kg=142_900.0)
    dry = attribute_energy(line, TwinModel(line), r, consist="metro_3car")
    assert dry.contact_w == pytest.approx(58.9e3, abs=0.05e3)
    assert dry.contact_w == dry.dry_contact_w
    assert dry.shares == {"C4": 1.0}
    tor = np.full(geometry.n_segments, line.params.top_of_rail.mu_dry)
    tor[690:1010] = 0.35
    hlk = GivenFields(
        line.params.transport.mu_dry, {("T1", "left"): tor, ("T1", "right"): tor},
        {t: g.n_segments for t, g in line.geometry.items()},
    )
    out = attribute_energy(line, hlk, r, consist="metro_3car")
    thesis = thesis_rest_kw()
    ratio = -out.predicted_change_w / 1e3 / (thesis["dry"] - thesis["hlk"])
    assert ratio == pytest.approx(0.44, abs=0.03)


def test_a_faster_train_gets_the_contact_of_its_speed() -> None:
    """Demo C4 at 1.2 times the profile's mean speed there: the contact is the estimator's for
    the profile scaled by 1.2 (dry: flange 0.45 × q_max + top of rail 0.53 × q_tor, summed by
    hand here), over the reading's 320 m / v."""
    line = LineModel(load_line("demo"))
    geometry = line.geometry["T1"]
    nominal = line.contact("T1", "forward", "metro_3car")
    speed = 1.2 * 320.0 / float(np.sum(geometry.dx_m / nominal.speed.speed_m_s[690:1010]))
    fast = line.contact("T1", "forward", "metro_3car", 1.2)
    energy_j = sum(
        0.45 * float(fast.rails[rail].q_max_j[:, 690:1010].sum())
        + 0.53 * float(fast.tread[rail].q_tor_j[:, 690:1010].sum())
        for rail in ("left", "right")
    )
    r = reading(from_m=690.0, to_m=1010.0, mean_speed_m_s=speed)
    out = attribute_energy(line, dry_fields(line), r, consist="metro_3car")
    assert out.contact_w == pytest.approx(energy_j * speed / 320.0, rel=1e-9)
    assert out.contact_w > 1.2 * 58.9e3  # the flange force grows with v²


def test_a_bus_energy_reading_is_attributed_like_the_plain_one() -> None:
    """H40's ``EnergyReading`` (the measurement topic's payload) has the fields it needs."""
    payload = {
        "kind": "energy", "event_id": "e-1", "time_ns": 1_000, "track": "T1",
        "train_id": "train-7", "from_m": 250.0, "to_m": 600.0, "mass_kg": 1e5,
        "mean_speed_m_s": 10.0, "acceleration_m_s2": 0.2, "gradient": 0.01,
        "frontal_area_m2": 10.0, "catenary_voltage_v": 1500.0, "current_a": 400.0,
    }
    bus = MeasurementEvent.model_validate(payload).root
    assert isinstance(bus, EnergyReading)
    line = hand_line()
    out = attribute_energy(line, greased(line), bus, consist="train")
    plain = attribute_energy(line, greased(line), reading(), consist="train")
    assert (out.p_rest_w, out.sigma_w, out.contact_w, out.shares, out.passage_train_id) == (
        plain.p_rest_w, plain.sigma_w, plain.contact_w, plain.shares, plain.passage_train_id
    )
    assert out.p_rest_w == pytest.approx(P_REST_W, rel=1e-12)


@pytest.mark.parametrize(
    ("update", "message"),
    [
        ({"power_w": 600_000.0}, "exactly one of current_a or power_w"),
        ({"current_a": None}, "exactly one of current_a or power_w"),
        ({"mean_speed_m_s": 0.0}, "mean_speed_m_s must be finite and > 0"),
        ({"mass_kg": float("nan")}, "mass_kg must be finite and > 0"),
        ({"gradient": float("inf")}, "gradient must be finite"),
        ({"to_m": 1200.0}, "0 <= from_m < to_m <= 1000.0 m"),
        ({"from_m": 600.0, "to_m": 250.0}, "0 <= from_m < to_m"),
        ({"track": "T9"}, "unknown track 'T9'"),
        ({"p_rest_sigma_w": -1.0}, "p_rest_sigma_w must be finite and > 0"),
        ({"mean_speed_m_s": 100.0}, "not within 0.05..3 times"),
    ],
)
def test_bad_readings_say_what_is_wrong(update: dict[str, object], message: str) -> None:
    line = hand_line()
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
        attribute_energy(line, greased(line), reading(**update), consist="train")  # type: ignore[arg-type]


def test_an_unknown_consist_or_direction_is_named() -> None:
    line = hand_line()
    with pytest.raises(ValueError, match=r"unknown consist 'tram', expected one of \['train'\]"):
        attribute_energy(line, greased(line), reading(), consist="tram")
    with pytest.raises(ValueError, match="direction 'up' must be 'forward' or 'reverse'"):
        attribute_energy(line, greased(line), reading(), consist="train", direction="up")  # type: ignore[arg-type]
