"""The observation operator (twin.observation), against values computed here by hand.

The expected mu values use the closed form of seed 000 eq. (1) with ``math.exp``, not the
project's friction functions; weights of spans are the metres of overlap, worked out by hand.
"""

import math
from typing import Any

import numpy as np
import pytest

from schemas.line import LineConfig
from schemas.measurements import FILM_CLASSES, FrictionReading, Inspection
from tests.twin._helpers import small_line
from twin.line_model import LineModel
from twin.model import TwinError, TwinModel
from twin.observation import observe, predict, reading_curve, reading_segments

NS = 1_000_000_000
H = 3600 * NS
T0 = 1_800_000_000 * NS


def line(dx_m: float = 1.0, **transport: Any) -> LineModel:
    """The small 1000 m line at segment length ``dx_m``, one curve C1 at 200-400 m."""
    raw = small_line(
        curves=[{"id": "C1", "start_m": 200.0, "end_m": 400.0, "radius_m": 300.0,
                 "turns": "left", "transition_m": 0.0}],
    ).model_dump()
    raw["segment_length_m"] = dx_m
    raw.setdefault("parameters", {}).setdefault("transport", {}).update(transport)
    return LineModel(LineConfig.model_validate(raw))


def model_with(line_model: LineModel, right_mg: np.ndarray, *, tor: bool = False) -> TwinModel:
    """A model whose right rail holds ``right_mg`` (mg per segment), settled at T0."""
    model = TwinModel(line_model)
    model.settle("T1", T0)
    state = model.track_state("T1")
    # a clean top of rail comes back as shared read-only zeros (TwinModel.track_state)
    (state.tor_mg if tor else state.rail_mg)["right"] = np.array(right_mg, dtype=float)
    model.restore_track_state(state)
    return model


def friction(**kw: Any) -> FrictionReading:
    base: dict[str, Any] = dict(
        kind="friction", event_id="f1", time_ns=T0, track="T1", rail="right",
        interface="gauge_face", mu=0.2, sigma=0.02, instrument="hand_tribometer",
    )
    return FrictionReading(**{**base, **kw})


def inspection(**kw: Any) -> Inspection:
    base: dict[str, Any] = dict(
        kind="inspection", event_id="i1", time_ns=T0, track="T1", rail="right",
        interface="gauge_face", film_g_per_m=0.01,
    )
    return Inspection(**{**base, **kw})


def law(v_mg_per_m: float) -> float:
    """Seed 000 eq. (1) with the default constants (0.127, 0.45, 0.5 m/mg), by hand."""
    if v_mg_per_m <= 0.0:
        return 0.45
    return 0.127 + (0.45 - 0.127) * math.exp(-0.5 * v_mg_per_m)


def test_point_reading_takes_its_segment() -> None:
    mg = np.arange(1000, dtype=np.float64) * 0.01  # segment i holds i/100 mg (dx = 1 m)
    model = model_with(line(), mg)
    assert predict(model, friction(chainage_m=12.3)) == pytest.approx(law(0.12), rel=1e-14)
    assert predict(model, friction(chainage_m=1000.0)) == pytest.approx(law(9.99), rel=1e-14)
    assert predict(model, friction(chainage_m=12.3, rail="left")) == 0.45  # a dry rail
    # film: segment 12's 0.12 mg over 1 m is 0.00012 g/m
    assert predict(model, inspection(chainage_m=12.3)) == pytest.approx(0.00012, rel=1e-14)


def test_span_is_the_overlap_weighted_mean() -> None:
    mg = np.arange(1000, dtype=np.float64) * 0.01
    model = model_with(line(), mg)
    # 10.5..13.0 m covers half of segment 10 and all of 11 and 12: weights 0.5, 1, 1
    expected = (0.5 * law(0.10) + law(0.11) + law(0.12)) / 2.5
    got = predict(model, friction(from_m=10.5, to_m=13.0))
    assert got == pytest.approx(expected, rel=1e-14)
    first, weights = reading_segments(model, friction(from_m=10.5, to_m=13.0))
    assert first == 10 and weights.tolist() == [0.5, 1.0, 1.0]
    film = (0.5 * 0.10 + 0.11 + 0.12) / 2.5 / 1000.0
    assert predict(model, inspection(from_m=10.5, to_m=13.0)) == pytest.approx(film, rel=1e-14)


@pytest.mark.parametrize("interface", ["gauge_face", "top_of_rail"])
def test_span_prediction_does_not_depend_on_dx(interface: str) -> None:
    """A uniform 1.5 mg/m on the rail: the same prediction at dx = 0.5, 1 and 2 m."""
    mus, films = [], []
    for dx in (0.5, 1.0, 2.0):
        n = int(round(1000.0 / dx))
        model = model_with(line(dx), np.full(n, 1.5 * dx), tor=interface == "top_of_rail")
        mus.append(predict(model, friction(from_m=101.3, to_m=250.7, interface=interface)))
        films.append(predict(model, inspection(from_m=101.3, to_m=250.7, interface=interface)))
    assert mus == pytest.approx([mus[0]] * 3, rel=1e-12)
    assert films == pytest.approx([0.0015] * 3, rel=1e-12)
    if interface == "gauge_face":
        assert mus[0] == pytest.approx(law(1.5), rel=1e-12)
    else:  # top-of-rail law: mu_fm 0.35 floor, its own mu_dry and constant (the line's)
        tor = line().params.top_of_rail
        by_hand = tor.mu_fm + (tor.mu_dry - tor.mu_fm) * math.exp(-tor.c_per_mg * 1.5)
        assert mus[0] == pytest.approx(by_hand, rel=1e-12)


def test_top_of_rail_without_product_is_the_dry_top_of_rail() -> None:
    model = model_with(line(), np.full(1000, 50.0))  # grease on the gauge face only
    got = predict(model, friction(chainage_m=300.0, interface="top_of_rail"))
    assert got == line().params.top_of_rail.mu_dry
    assert predict(model, inspection(chainage_m=300.0, interface="top_of_rail")) == 0.0


def test_equals_the_published_fields_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    model = model_with(line(), rng.uniform(0.0, 8.0, 1000))
    for chainage in (0.0, 1.7, 333.3, 999.99):
        i = int(chainage)
        assert predict(model, friction(chainage_m=chainage)) == model.mu_field("T1", "right")[i]


def test_ageing_is_on_a_copy_and_follows_the_closed_form() -> None:
    """tau = 24 h, the reading 12 h after the rails were settled: exp(-0.5) of the film."""
    model = model_with(line(rail_ageing_time_constant_h=24.0), np.full(1000, 4.0))
    before = model.snapshot().to_bytes()
    reading = inspection(chainage_m=50.0, time_ns=T0 + 12 * H)
    assert predict(model, reading) == pytest.approx(0.004 * math.exp(-0.5), rel=1e-14)
    assert predict(model, friction(chainage_m=50.0, time_ns=T0 + 12 * H)) == pytest.approx(
        law(4.0 * math.exp(-0.5)), rel=1e-14
    )
    assert model.snapshot().to_bytes() == before  # the model did not move
    # a reading timed before the rails' settled time: no negative ageing
    assert predict(model, inspection(chainage_m=50.0, time_ns=T0 - H)) == pytest.approx(0.004)


def test_lubricant_seen_is_the_visible_threshold() -> None:
    model = model_with(line(), np.r_[np.full(500, 0.0), np.full(500, 0.5)])
    assert predict(model, inspection(chainage_m=10.0, film_g_per_m=None, lubricant_seen=True)) == 0.0
    assert predict(model, inspection(chainage_m=600.0, film_g_per_m=None, lubricant_seen=False)) == 1.0


def test_off_the_track_is_a_clear_error() -> None:
    model = model_with(line(), np.zeros(1000))
    with pytest.raises(TwinError, match=r"chainage_m 1000.5 m is beyond the end of track T1"):
        predict(model, friction(chainage_m=1000.5))
    with pytest.raises(TwinError, match=r"to_m 1200.0 m is beyond"):
        predict(model, friction(from_m=900.0, to_m=1200.0))
    with pytest.raises(TwinError, match="unknown track 'T9'"):
        predict(model, friction(track="T9", chainage_m=1.0))


def test_curve_of_a_reading() -> None:
    model = model_with(line(), np.zeros(1000))
    assert reading_curve(model, friction(chainage_m=250.0)) == "C1"
    assert reading_curve(model, friction(chainage_m=400.0)) == "tangent"  # end exclusive
    assert reading_curve(model, friction(from_m=150.0, to_m=300.0)) == "C1"  # middle 225 m
    assert reading_curve(model, friction(from_m=0.0, to_m=300.0)) == "tangent"


def test_observed_side_of_readings() -> None:
    o = observe(friction(chainage_m=1.0, mu=0.31, sigma=0.03))
    assert (o.quantity, o.measured, o.sigma) == ("mu", 0.31, 0.03)
    low, high = FILM_CLASSES["thin"]
    o = observe(inspection(chainage_m=1.0, film_g_per_m=None, film_class="thin"))
    assert o.quantity == "film_g_per_m"
    assert o.measured == pytest.approx((low + high) / 2)
    assert o.sigma == pytest.approx((high - low) / math.sqrt(12.0))
    o = observe(inspection(chainage_m=1.0, film_g_per_m=0.04, sigma_g_per_m=0.01))
    assert (o.measured, o.sigma) == (0.04, 0.01)
    assert observe(inspection(chainage_m=1.0, film_g_per_m=0.04)).sigma == pytest.approx(0.01)
    assert observe(inspection(chainage_m=1.0, film_g_per_m=0.0)).sigma == 0.0005
    o = observe(inspection(chainage_m=1.0, film_g_per_m=None, lubricant_seen=False))
    assert (o.quantity, o.measured, o.sigma) == ("lubricant_seen", 0.0, 0.5)
