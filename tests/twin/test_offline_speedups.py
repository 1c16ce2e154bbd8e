"""The model's second round of offline shortcuts (issue 18) give the bits of the long way.

Each is checked against an independent computation: the contact rows of wheelsets with the
same inputs (computed once, copied) against the formulas row by row; the booking of a shot's
zones on its slices against the whole rail's ``np.add.reduceat``; the fast clean-array checks
against numpy's ``any``; the horizon's event fields against ``dataclasses.asdict``.
"""

import dataclasses
import json
import math
from typing import Any

import numpy as np
import pytest

from schemas.parameters import TopOfRailParameters
from services.core.reading_horizon import event_fields
from twin.contact import _runs, estimate_contact
from twin.events import Dispense, Passage, Weather
from twin.geometry import RAILS
from twin.hertz import flange_contact_area_mm2, tread_contact_area_mm2
from twin.line_model import LineModel
from twin.model import TwinModel, _any_bit, _nonzero, region_slices
from twin.speed import speed_profile
from twin.tread import tread_wheelsets
from twin.wear import wear_rate_array
from twin.wheels import guiding_wheelsets

from ._helpers import METRO_CAR, small_line

CURVES = [
    {"id": "C1", "start_m": 200, "end_m": 500, "radius_m": 300, "turns": "left",
     "cant_mm": 150, "transition_m": 30},
    {"id": "C2", "start_m": 650, "end_m": 900, "radius_m": 450, "turns": "right",
     "cant_mm": 100, "transition_m": 40},
]
TRAILER = {**METRO_CAR, "name": "B", "wheel_radius_m": 0.41}  # only the radius differs
LIGHT = {**METRO_CAR, "name": "C", "mass_t": 38.0}  # only the mass differs
UNITS: list[dict[str, Any]] = [
    {"id": f"g{k}", "track": "T1", "chainage_m": c, "rails": ["left", "right"]}
    for k, c in enumerate((120.4, 215.3, 215.3, 480.0, 700.9, 999.5))
]


def line() -> LineModel:
    return LineModel(small_line(curves=CURVES, cars=[METRO_CAR, TRAILER, LIGHT, METRO_CAR],
                                lubricators=UNITS))


@pytest.mark.parametrize("reverse", [False, True])
def test_rows_of_alike_wheelsets_are_the_formulas_row_by_row(reverse: bool) -> None:
    model = line()
    geometry = model.geometry["T1"]
    consist = model.config.consist("train")
    params = model.params.contact
    tor = TopOfRailParameters()
    contact = estimate_contact(geometry, consist, params, reverse=reverse, speed_scale=1.1,
                               top_of_rail=tor)
    kappa = geometry.curvature_1_m[::-1] if reverse else geometry.curvature_1_m
    cant = geometry.cant_m[::-1] if reverse else geometry.cant_m
    v = speed_profile(geometry, consist, params, reverse=reverse, scale=1.1).speed_m_s
    g = params.gravity_m_s2
    sin_gamma = math.sin(math.radians(params.flange_angle_deg))
    for row, ws in enumerate(guiding_wheelsets(consist, reverse=reverse)):
        psi = ws.semi_wheelbase_m * np.abs(kappa)
        a_q = v**2 * np.abs(kappa) - g * cant / params.contact_spacing_m
        steering = params.tread_friction * (ws.axle_mass_kg * g) * np.minimum(
            1.0, psi / params.psi_saturation_rad)
        guiding = np.maximum(0.0, ws.axle_mass_kg * a_q + steering)
        touch = (guiding >= params.flange_force_threshold_n) & (np.abs(kappa) > 0.0)
        normal = np.where(touch, guiding / sin_gamma, 0.0)
        creep = np.where(touch, np.sqrt(
            (params.flange_radius_increase_m / ws.wheel_radius_m) ** 2 + psi**2), 0.0)
        area = flange_contact_area_mm2(normal, params, ws.wheel_radius_m)
        for rail in RAILS:
            outer = kappa > 0.0 if rail == "right" else kappa < 0.0
            got = contact.rails[rail]
            assert got.q_max_j[row].tobytes() == np.where(
                outer, normal * creep * geometry.dx_m, 0.0).tobytes()
            assert got.area_mm2[row].tobytes() == np.where(
                outer, area, params.contact_area_mm2).tobytes()
            assert got.normal_force_n[row].tobytes() == np.where(outer, normal, 0.0).tobytes()
            assert got.creepage[row].tobytes() == np.where(outer, creep, 0.0).tobytes()
    accel = v * np.gradient(v, geometry.dx_m)
    wheelsets = tread_wheelsets(consist, reverse=reverse)
    assert len({(w.axle_mass_kg, w.wheel_radius_m, w.leading) for w in wheelsets}) < len(wheelsets)
    for row, ws in enumerate(wheelsets):
        load = 0.5 * ws.axle_mass_kg * g
        xi_c = np.maximum(0.0, 0.5 * params.contact_spacing_m * np.abs(kappa)
                          - tor.rolling_radius_difference_m / (2.0 * ws.wheel_radius_m))
        xi_t = 0.5 * ws.axle_mass_kg * accel / tor.longitudinal_creep_coefficient_n
        xi_y = ws.semi_wheelbase_m * np.abs(kappa) if ws.leading else np.zeros_like(kappa)
        for rail in RAILS:
            outer = kappa > 0.0 if rail == "right" else kappa < 0.0
            xi_x = np.where(outer, xi_c, -xi_c) + xi_t
            tread = contact.tread[rail]
            assert tread.q_tor_j[row].tobytes() == (
                load * np.sqrt(xi_x**2 + xi_y**2) * geometry.dx_m).tobytes()
            assert tread.wheel_load_n[row] == load
            assert tread.area_mm2[row] == float(tread_contact_area_mm2(load, params, ws.wheel_radius_m))


def test_a_shots_zones_booked_on_their_slices_are_the_whole_rails_sums() -> None:
    rng = np.random.default_rng(18)
    slow, fast = TwinModel(line()), TwinModel(line())
    n = slow.line.geometry["T1"].n_segments
    for _ in range(200):
        for rail in RAILS:
            first = int(rng.integers(0, n))
            end = int(min(n, first + rng.integers(1, 40)))
            profile = np.zeros(n)
            profile[first:end] = rng.random(end - first) * 10.0 ** rng.uniform(-3, 3)
            slow._book_zones("T1", rail, dispensed=profile)  # the whole rail's reduceat
            fast._book_dispensed("T1", rail, profile, first, end)
    assert fast.ledgers["T1"].to_meta() == slow.ledgers["T1"].to_meta()
    assert any(z.dispensed_mg for z in fast.ledgers["T1"].zones.values())


def test_region_slices_are_what_reduceat_sums() -> None:
    model = TwinModel(line())
    for rail in RAILS:
        regions = model.line.regions[("T1", rail)]
        assert regions.empty.any()  # two units at 215.3 m: an empty zone between them
        lo, hi = region_slices(regions)
        values = np.random.default_rng(1).random(regions.n_segments)
        for k, expected in enumerate(regions.sums(values)):
            got = np.add.reduceat(values[lo[k]:hi[k]], [0])[0] if hi[k] > lo[k] else 0.0
            assert float(got).hex() == float(expected).hex(), k


@pytest.mark.parametrize("values", [
    [], [0.0, 0.0], [-0.0, 0.0], [0.0, -0.0, 0.0], [0.0, 5e-324], [0.0, float("nan")],
    [1.0], [0.0, -2.0], [float("inf"), 0.0],
])
def test_the_fast_clean_checks_answer_as_numpy(values: list[float]) -> None:
    array = np.array(values, dtype=np.float64)
    assert _any_bit(array) == bool(array.view(np.uint64).any())
    assert _nonzero(array) == bool(array.any())


def test_event_fields_are_asdict_and_write_the_same_json() -> None:
    events = [
        Passage("p1", "T1", "train", "t1", 10, 20, "reverse", 12.5),
        Passage("p2", "T1", "train", "t1", 10, 20),
        Dispense("d1", "g1", 15, 0.25, "wheels", ("left", "right"), "t1", 3.5),
        Dispense("d2", "g1", 15, 0.0, "rail"),
        Weather("w1", 30, 2.0, 80.0, -3.5, "T1", 10.0, 20.0),
    ]
    for event in events:
        fast = event_fields(event)
        assert fast == dataclasses.asdict(event)
        assert json.dumps(fast) == json.dumps(dataclasses.asdict(event))
        assert list(fast) == [f.name for f in dataclasses.fields(event)]


def naive_book_zones(model: TwinModel, track: str, rail: str, flows: dict[str, Any],
                     reverse: bool) -> None:
    """The booking zone by zone on a stacked whole-rail ``reduceat`` (the code before)."""
    regions = model.line.regions[(track, rail)]
    ledgers = model.ledgers[track].zones
    names = [n for n in flows if n != "flux"]
    sums = regions.sums(np.stack([flows[n] for n in names])).tolist()
    for k, zone in enumerate(regions.zones):
        ledger = ledgers[zone.key]
        for name, row in zip(names, sums, strict=True):
            if name == "dispensed":
                ledger.dispensed_mg += row[k]
            elif name == "consumed":
                ledger.consumed_mg += row[k]
            elif row[k]:
                ledger.lose(name, row[k])
        if "flux" in flows:
            lo = float(flows["flux"][regions.lo_edge[k]])
            hi = float(flows["flux"][regions.hi_edge[k]])
            ledger.carried_in_mg += hi if reverse else lo
            ledger.carried_out_mg += lo if reverse else hi


def test_booking_flow_by_flow_gives_the_zone_by_zone_ledgers() -> None:
    rng = np.random.default_rng(7)
    slow, fast = TwinModel(line()), TwinModel(line())
    n = slow.line.geometry["T1"].n_segments
    for step in range(60):
        rail = RAILS[step % 2]
        reverse = bool(step % 3)
        edges = len(slow.line.regions[("T1", rail)].edges)

        def sparse() -> np.ndarray:
            return rng.random(n) * (rng.random(n) < 0.2) * 10.0 ** rng.uniform(-4, 2)

        flows: dict[str, Any] = {"dispensed": sparse(), "consumed": sparse(),
                                 "off_contact": sparse() * (step % 4 == 0),
                                 "aged": sparse(), "flux": rng.random(edges)}
        naive_book_zones(slow, "T1", rail, flows, reverse)
        fast._book_zones("T1", rail, dispensed=flows["dispensed"], consumed=flows["consumed"],
                         lost={"off_contact": flows["off_contact"], "aged": flows["aged"],
                               "washed": None},
                         flux=flows["flux"], reverse=reverse)
    assert json.dumps(fast.ledgers["T1"].to_meta()) == json.dumps(slow.ledgers["T1"].to_meta())
    zones = fast.ledgers["T1"].zones.values()
    assert any(z.lost_mg.get("off_contact") for z in zones) and any(z.carried_in_mg for z in zones)


def test_a_wheel_shots_doses_are_the_track_long_profiles_segments() -> None:
    model = TwinModel(line())
    passage = Passage("p", "T1", "train", "t", 0, int(60e9))
    contact = model.passage_contact(passage)
    for lub_id, mass_g in (("g1", 0.37), ("g5", 1.3), ("g0", 0.0)):
        shot = Dispense(f"d-{lub_id}", lub_id, int(10e9), mass_g, "wheels", ("right",), "t")
        rail_contact = contact.rails["right"]
        _, doses, _ = model._doses_on_rail(passage, [shot], "right", rail_contact)
        profile = model._deposit_profile(lub_id, 1000.0 * mass_g)  # the whole track's
        wheels = list(rail_contact.flange_wheels)
        expected = {}
        for segment in np.flatnonzero(profile).tolist():
            per_wheel = np.zeros(rail_contact.q_max_j.shape[0])
            per_wheel[wheels] += profile[segment] / len(wheels)
            expected[segment] = per_wheel.tobytes()
        assert {s: d.tobytes() for s, d in doses.items()} == expected
        assert bool(expected) == (mass_g > 0.0)


@pytest.mark.parametrize("dx_m", [1.0, 0.7, 2.5])
def test_the_dry_wear_where_the_flange_touches_is_the_whole_arrays(dx_m: float) -> None:
    model = LineModel(line().config.model_copy(update={"segment_length_m": dx_m}))
    params = model.params.transport
    for direction in ("forward", "reverse"):
        for scale in (1.0, 0.8, 1.3):
            contact = model.contact("T1", direction, "train", scale)
            for rail in RAILS:
                rc = contact.rails[rail]
                energy = params.mu_dry * rc.q_max_j  # the formula over every element
                rate = wear_rate_array(energy / (model.dx_m * rc.area_mm2))
                wear = np.where(rc.q_max_j > 0.0, rate * model.dx_m * rc.area_mm2, 0.0)
                expected = np.sum(wear, axis=0)
                got = rc.dry_wear_ug(params, model.dx_m)
                assert got.tobytes() == expected.tobytes()
                assert got.any()


def test_the_runs_of_a_mask_cover_its_true_segments_exactly() -> None:
    # the contact's slice copies (twin.contact._outer_rail_contact) walk these runs
    rng = np.random.default_rng(5)
    for n in (0, 1, 2, 17, 400):
        for _ in range(20):
            mask = rng.random(n) < rng.random()
            covered = np.zeros(n, dtype=np.bool_)
            runs = _runs(mask)
            for first, end in runs:
                assert first < end and not covered[first:end].any()
                covered[first:end] = True
            assert np.array_equal(covered, mask)
            assert all(a[1] < b[0] for a, b in zip(runs, runs[1:], strict=False))  # apart


def test_a_passages_sums_added_where_a_flange_touches_are_the_whole_arrays_sums() -> None:
    from twin.results import RunResults, passage_top_of_rail

    model = TwinModel(line())
    sums = RunResults.empty(model.line).tracks["T1"]
    n = model.line.geometry["T1"].n_segments
    naive = {name: {rail: np.zeros(n) for rail in RAILS}
             for name in ("energy_j", "dry_energy_j", "consumed_mg", "wear_ug")}
    naive_tor = {name: {rail: np.zeros(n) for rail in RAILS}
                 for name in ("energy_j", "dry_energy_j", "consumed_mg")}
    touched = 0
    for k in range(12):  # forward and reverse, measured speeds, shots onto wheels and rail
        direction = "reverse" if k % 3 == 2 else "forward"
        passage = Passage(f"p{k}", "T1", "train", f"t{k}", k * 100, k * 100 + 90, direction,
                          None if k % 2 else 10.0 + k)
        shots = [Dispense(f"d{k}", f"g{k % 6}", k * 100 + 50, 0.5 + 0.1 * k,
                          "wheels" if k % 2 else "rail", train_id=f"t{k}")]
        result = model.apply_passage(passage, shots)
        tor = passage_top_of_rail(model, result)  # a dry top of rail: shared read-only arrays
        assert tor is not None
        sums.add_passage(result, top_of_rail=tor)
        for name, per_rail in naive.items():
            for rail in RAILS:
                per_rail[rail] += getattr(result.rails[rail], name)
        for name, per_rail in naive_tor.items():
            for rail in RAILS:
                per_rail[rail] += getattr(tor.rails[rail], name)
        touched += sum(int(r.consumed_mg.any()) for r in result.rails.values())
    assert touched > 0  # grease was consumed: the sums are not all dry
    for name, per_rail in naive.items():
        for rail in RAILS:
            assert getattr(sums, name)[rail].tobytes() == per_rail[rail].tobytes(), (name, rail)
    for name, per_rail in naive_tor.items():
        for rail in RAILS:
            got = getattr(sums, f"tor_{name}")[rail]
            assert got.tobytes() == per_rail[rail].tobytes(), (name, rail)
    assert sums.tor_dry_energy_j["left"].any()
