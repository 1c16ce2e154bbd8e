"""The model's shortcuts for offline speed (issue 18) give the bits of the long way round.

``TwinModel.mu_at`` against the whole field, the ledgers' own ``copy`` against the generic
dataclass copy, pre-states sharing one array of zeros for a clean top of rail, and an
applicator's spread kept once: each checked against an independent computation.
"""

import dataclasses
from typing import Any

import numpy as np

from twin.events import Dispense, Passage, Weather
from twin.line_model import LineModel
from twin.model import Ledger, TwinModel, ZoneLedger

from ._helpers import small_line

CURVE = {"id": "C1", "start_m": 200, "end_m": 500, "radius_m": 300, "turns": "left",
         "cant_mm": 150, "transition_m": 30}
TOR_UNIT: dict[str, Any] = {
    "id": "fm", "track": "T1", "chainage_m": 300.2, "rails": ["left", "right"],
    "kind": "top_of_rail", "holes": {"count": 4, "spacing_m": 0.47},
    "controller": {"type": "pulses", "pulses": 2, "every_n_trains": 3,
                   "pulse_volume_cm3": 1.4, "grease_density_g_cm3": 1.0},
}
FLANGE_UNIT: dict[str, Any] = {"id": "gf", "track": "T1", "chainage_m": 215.3, "rails": ["right"]}


def line() -> LineModel:
    return LineModel(small_line(curves=[CURVE], lubricators=[TOR_UNIT, FLANGE_UNIT]))


def passage(n: int, time_s: float) -> Passage:
    return Passage(f"p{n}", "T1", "train", f"train{n % 2}",
                   int(time_s * 1e9), int((time_s + 60.0) * 1e9))


def greased(model: TwinModel, passages: int = 4) -> TwinModel:
    for n in range(passages):
        shot = Dispense(f"d{n}", "gf", int((10.0 + 100 * n) * 1e9), 0.3, target="rail")
        model.apply_passage(passage(n, 100.0 * n), [shot])
    return model


def test_a_span_of_the_mu_field_is_the_field_of_the_span_bit_for_bit() -> None:
    model = greased(TwinModel(line()))
    for first, end in ((0, 1000), (200, 500), (214, 216), (999, 1000), (300, 300)):
        field = model.mu_field("T1", "right")
        span = model.mu_at("T1", "right", slice(first, end))
        assert span.tobytes() == field[first:end].tobytes()
    picked = np.array([3, 214, 215, 216, 300, 999, 214], dtype=np.intp)
    assert model.mu_at("T1", "right", picked).tobytes() == field[picked].tobytes()
    assert np.any(model.mu_field("T1", "right") < model.line.params.transport.mu_dry)


def test_the_span_follows_the_wet_law_where_it_rains() -> None:
    config = small_line(curves=[CURVE], lubricators=[TOR_UNIT, FLANGE_UNIT])
    weather = config.parameters.weather.model_copy(update={"wet_mu_dry": 0.3})
    config = config.model_copy(
        update={"parameters": config.parameters.model_copy(update={"weather": weather})}
    )
    model = greased(TwinModel(LineModel(config)))
    model.apply_weather("T1", Weather("w", int(500e9), 3.0, from_m=250.0, to_m=400.0))
    wet = model.wet("T1")
    assert wet is not None and wet[300] and not wet[100]
    field = model.mu_field("T1", "right")
    for first, end in ((200, 500), (240, 260), (0, 1000)):
        assert model.mu_at("T1", "right", slice(first, end)).tobytes() == field[first:end].tobytes()
    index = np.arange(240, 320, dtype=np.intp)
    assert model.mu_at("T1", "right", index).tobytes() == field[index].tobytes()


def generic_copy(ledger: Any) -> Any:
    """The dataclass copy the ledgers had before (every field, zones copied the same way)."""
    values = []
    for f in dataclasses.fields(ledger):
        value = getattr(ledger, f.name)
        if isinstance(value, dict):
            value = {k: generic_copy(v) if dataclasses.is_dataclass(v) else v
                     for k, v in value.items()}
        values.append(value)
    return type(ledger)(*values)


def test_the_ledgers_own_copy_is_the_generic_copy_and_independent() -> None:
    model = greased(TwinModel(line()))
    ledger = model.ledgers["T1"]
    ledger.lose("washed", 0.25)  # losses by cause, in the ledger and a zone: copied too
    next(iter(ledger.zones.values())).lose("aged", 0.5)
    for k, f in enumerate(dataclasses.fields(ledger)):  # every float its own value
        if isinstance(getattr(ledger, f.name), float):
            setattr(ledger, f.name, getattr(ledger, f.name) + 0.125 * (k + 1))
    for k, zone in enumerate(ledger.zones.values()):
        zone.carried_in_mg, zone.carried_out_mg = 1.0 + k, 2.0 + k
    assert ledger.zones and ledger.lost_mg
    for original in (ledger, model.tor_ledgers["T1"], next(iter(ledger.zones.values()))):
        copied = original.copy()
        assert type(copied) is type(original)
        assert copied.to_meta() == generic_copy(original).to_meta() == original.to_meta()
    before = ledger.to_meta()
    copied = ledger.copy()
    copied.lose("aged", 1.0)
    zone = next(iter(copied.zones.values()))
    zone.dispensed_mg += 1.0
    zone.lose("washed", 1.0)
    assert ledger.to_meta() == before != copied.to_meta()  # the original is not touched
    assert isinstance(ledger, Ledger) and all(isinstance(z, ZoneLedger) for z in ledger.zones.values())


def test_a_clean_top_of_rail_is_shared_in_pre_states_and_a_dirty_one_copied() -> None:
    model = greased(TwinModel(line()))
    first, second = model.track_state("T1"), model.track_state("T1")
    for rail in ("left", "right"):
        shared = first.tor_mg[rail]
        assert shared is second.tor_mg[rail] and not shared.flags.writeable
        assert shared.tobytes() == np.zeros(1000).tobytes()
    model.deposit(Dispense("tor", "fm", int(1000e9), 2.8, target="rail"))
    dirty = model.track_state("T1")
    assert dirty.tor_mg["left"].flags.writeable and dirty.tor_mg["left"][300] > 0.0
    assert dirty.tor_mg["left"] is not model.tor_mg[("T1", "left")].base
    # a roll-back to the clean pre-state gives back a clean, writable top of rail
    model.restore_track_state(first)
    assert not model.tor_mg[("T1", "left")].any()
    model.deposit(Dispense("tor2", "fm", int(1001e9), 2.8, target="rail"))
    assert first.tor_mg["left"].tobytes() == np.zeros(1000).tobytes()  # not written through
    # "clean" is bitwise: a -0.0 is kept as it is (a value test would share +0.0 for it)
    model.restore_track_state(first)
    model._tor_mg[("T1", "right")][5] = -0.0
    signed = model.track_state("T1").tor_mg["right"]
    assert np.signbit(signed[5]) and signed is not first.tor_mg["right"]


def naive_spread(model: TwinModel, lub_id: str, mass_mg: float) -> np.ndarray:
    """An applicator's profile by its definition: each segment its share of the metres."""
    lub = model.line.lubricators[lub_id]
    dx = model.line.dx_m
    n = model.line.geometry[lub.track].n_segments
    first = int(lub.chainage_m // dx)
    start, stop = lub.chainage_m, lub.chainage_m + lub.applicator_length_m
    overlap = np.array([max(0.0, min((k + 1) * dx, stop) - max(k * dx, start)) for k in range(n)])
    return mass_mg * overlap / overlap[first:].sum()


def test_a_units_spread_kept_once_gives_every_shot_its_profile() -> None:
    model = TwinModel(line())
    for mass in (300.0, 123.456, 1e-3):
        profile = model._deposit_profile("gf", mass)
        np.testing.assert_allclose(profile, naive_spread(model, "gf", mass), rtol=1e-12, atol=0)
        assert abs(profile.sum() - mass) < 1e-9 * mass
    assert len(model._spreads) == 1  # one unit, one applicator length: computed once
    profile = model._deposit_profile("gf", 300.0)
    profile[:] = 0.0  # a caller's profile is its own: the kept shape is not touched
    assert model._deposit_profile("gf", 300.0).sum() > 0.0


def test_curve_lengths_from_the_curves_segments_are_those_of_the_whole_field() -> None:
    from twin.results import RunResults
    from twin.summary import lubricated_length_m

    curves = [CURVE, {**CURVE, "id": "C2", "start_m": 600, "end_m": 800, "turns": "right"},
              {**CURVE, "id": "C3", "start_m": 850, "end_m": 950}]
    model = greased(TwinModel(LineModel(small_line(curves=curves, lubricators=[FLANGE_UNIT]))))
    line = model.line
    results = RunResults.empty(line).tracks["T1"]
    results.add_lengths(line, 123, model)
    params = line.params.transport
    naive = {
        c.id: lubricated_length_m(model.mu_field("T1", c.outer_rail), params, line.dx_m,
                                  c.first_segment, c.end_segment)
        for c in line.curves("T1")
    }
    assert results.timeline == [(123, naive)]
    assert len(naive) == 3 and naive["C1"] > 0.0
    # fields of any values: every segment of every curve counts, none of a neighbour's
    rng = np.random.default_rng(5)
    mu_mid = params.mu_mid
    for k in range(3):
        fields = {rail: mu_mid + rng.choice([-0.01, 0.01], size=1000) for rail in ("left", "right")}
        results.add_lengths(line, k, fields)
        assert results.timeline[-1] == (k, {
            c.id: lubricated_length_m(fields[c.outer_rail], params, line.dx_m, c.first_segment,
                                      c.end_segment)
            for c in line.curves("T1")
        })


def test_counts_below_a_threshold_are_those_of_the_field_span_by_span() -> None:
    """``count_below`` against ``friction_mu`` made over the whole rail, masked and summed:
    random lubricant around the threshold, spans touching both ends, rain on some segments."""
    from schemas.parameters import TransportParameters
    from twin.friction import FrictionLaw, count_below, friction_mu

    params = TransportParameters()
    law = FrictionLaw.from_params(params)
    wet_law = FrictionLaw.from_params(params.model_copy(update={"mu_dry": 0.3}))
    rng = np.random.default_rng(11)
    n = 500
    lubricant = np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0.0, 8.0, n))
    first = np.array([0, 17, 100, 250, 499, 300], dtype=np.int64)
    end = np.array([17, 18, 250, 500, 500, 300], dtype=np.int64)
    for per_m, wet in ((1.0, None), (0.5, rng.random(n) < 0.4)):
        mu = friction_mu(lubricant * per_m, law)
        if wet is not None:
            mu[wet] = friction_mu((lubricant * per_m)[wet], wet_law)
        below = mu < params.mu_mid
        naive = [int(below[a:b].sum()) for a, b in zip(first, end, strict=True)]
        counts = count_below(lubricant, per_m, law, wet, wet_law, first, end, params.mu_mid)
        assert counts.tolist() == naive
        assert 0 < sum(naive) < n  # both sides of the threshold are met


def test_curve_lengths_of_a_rail_greased_end_to_end_count_every_curve_segment() -> None:
    """Every segment of every curve below mu_mid: each curve's whole length, no more."""
    from twin.results import RunResults

    curves = [CURVE, {**CURVE, "id": "C2", "start_m": 600, "end_m": 800, "turns": "right"}]
    model = TwinModel(LineModel(small_line(curves=curves, lubricators=[FLANGE_UNIT])))
    for rail in ("left", "right"):
        model._rail_mg[("T1", rail)][:] = 50.0  # mg per metre: mu far below mu_mid
    results = RunResults.empty(model.line).tracks["T1"]
    results.add_lengths(model.line, 7, model)
    expected = {c.id: float(c.end_segment - c.first_segment) * model.line.dx_m
                for c in model.line.curves("T1")}
    assert results.timeline == [(7, expected)]
    assert set(expected) == {"C1", "C2"} and all(v > 0.0 for v in expected.values())
