"""The members' own top of rail (twin.tor_members) and its update by a top-of-rail reading.

Expected values are independent: a member's top of rail against a plain ``TwinModel`` run at
that member's top-of-rail parameters (wheel memory off, so the treads start clean in both), a
member of zero spread against the deterministic twin bit for bit, the draws against a numpy
Generator seeded by hand, the published spread against ``numpy.quantile``.
"""

import dataclasses
import datetime as dt
from functools import cache
from typing import Any

import numpy as np
import pytest

from schemas.line import LineConfig
from schemas.loading import load_line
from schemas.measurements import FrictionReading, Inspection
from twin.assimilation import ASSIMILATED, assimilate
from twin.controllers import controller_dispenses
from twin.ensemble import draw_normals, line_entropy, with_members
from twin.events import Passage
from twin.friction import tor_law, tor_mu_field
from twin.geometry import RAILS
from twin.line_model import LineModel
from twin.model import TwinModel, TwinSnapshot
from twin.tor_members import TOR_PERTURBED, member_tor
from twin.traffic import passages_for_day

TOR_ZERO = {f"tor_{n}": 0.0 for n in (
    "k_consume_log_sigma", "s_wheel_logit_sigma", "c_per_mg_log_sigma", "mu_dry_log_sigma",
    "mu_fm_log_sigma",
)}


def demo(members: int = 8, *, memory: bool = True, top_of_rail: dict[str, Any] | None = None,
         **ensemble: Any) -> LineModel:
    """The demo line (a top-of-rail unit at T1 705 m) with ``members`` and these changes."""
    raw = with_members(load_line("demo"), members).model_dump()
    raw["parameters"]["ensemble"].update(ensemble)
    raw["parameters"]["wheels"]["memory"] = memory
    raw["parameters"]["top_of_rail"].update(top_of_rail or {})
    return LineModel(LineConfig.model_validate(raw))


@cache
def day_passages() -> list[Passage]:
    """The demo day's first passages of T1 (the unit fires every third train)."""
    line = demo()
    return [p for p in passages_for_day(line, dt.date(2026, 12, 14)) if p.track == "T1"][:24]


def run(line: LineModel, passages: list[Passage] | None = None) -> TwinModel:
    model = TwinModel(line)
    for passage in passages if passages is not None else day_passages():
        model.apply_passage(passage, controller_dispenses(model, passage))
    return model


def front_m(model: TwinModel, rail: str = "right") -> float:
    """The centre of the segment of T1 where the members' top of rail differs most (the end of
    the unit's product: upstream every member is saturated, downstream every one is dry)."""
    assert model.ensemble is not None
    u = np.exp(-0.5 * model.ensemble.tor_mg[("T1", rail)] / model.line.dx_m)
    return (float(np.argmax(u.var(axis=0))) + 0.5) * model.line.dx_m


def tor_reading(mu: float, chainage_m: float = 730.0, rail: str = "right", **extra: Any) -> FrictionReading:
    at = day_passages()[-1].exit_time_ns + 60 * 10**9
    return FrictionReading(
        kind="friction", event_id=f"tor-{chainage_m}-{mu}", time_ns=at, track="T1", rail=rail,
        chainage_m=chainage_m, interface="top_of_rail", mu=mu, sigma=extra.get("sigma", 0.02),
        instrument="hand_tribometer",
    )


def test_the_draw_is_its_own_seeded_by_geometry_and_the_gauge_face_draw_is_unchanged() -> None:
    line = demo()
    model = TwinModel(line)
    ensemble = model.ensemble
    assert ensemble is not None and ensemble.tor is not None
    geometry = ensemble.identity
    by_hand = np.random.default_rng(
        line_entropy(geometry, line.params.ensemble.seed, "tor-members")
    ).standard_normal((8, len(TOR_PERTURBED)))
    assert np.array_equal(ensemble.tor.normals, by_hand)
    off = TwinModel(demo(tor_members=False))
    assert off.ensemble is not None and off.ensemble.tor is None
    assert np.array_equal(ensemble.normals, off.ensemble.normals)
    assert np.array_equal(ensemble.normals, draw_normals(geometry, line.params.ensemble))
    # another line id, same geometry (--as-line): the same members
    raw = line.config.model_dump()
    raw["id"] = "renamed"
    again = TwinModel(LineModel(LineConfig.model_validate(raw)))
    assert again.ensemble is not None and again.ensemble.tor is not None
    assert np.array_equal(again.ensemble.tor.normals, ensemble.tor.normals)


def test_the_members_top_of_rail_leaves_the_deterministic_twin_bit_for_bit() -> None:
    with_tor, without = run(demo()), run(demo(tor_members=False))
    for key in with_tor.tor_mg:
        assert with_tor.tor_mg[key].tobytes() == without.tor_mg[key].tobytes()
        assert with_tor.rail_mg(*key).tobytes() == without.rail_mg(*key).tobytes()
    assert with_tor.ensemble is not None and without.ensemble is not None
    for key, members in with_tor.ensemble.rail_mg.items():
        assert members.tobytes() == without.ensemble.rail_mg[key].tobytes()
    assert with_tor.total_tor_mg() > 0.0, "the unit should have put product on the top of rail"


def test_a_member_of_zero_spread_is_the_deterministic_top_of_rail() -> None:
    model = run(demo(**TOR_ZERO))
    assert model.ensemble is not None
    for key, det in model.tor_mg.items():
        members = model.ensemble.tor_mg[key]
        for m in range(members.shape[0]):
            assert members[m].tobytes() == det.tobytes(), (key, m)


def test_every_member_is_a_plain_twin_at_its_top_of_rail_parameters() -> None:
    line = demo(4, memory=False)
    model = run(line)
    assert model.ensemble is not None and model.ensemble.tor is not None
    for m, z in enumerate(model.ensemble.tor.normals):
        params = member_tor(line.params.top_of_rail, line.params.ensemble, z)
        plain = run(demo(0, memory=False, top_of_rail=params.model_dump()))
        for key, det in plain.tor_mg.items():
            assert np.array_equal(model.ensemble.tor_mg[key][m], det), (key, m)
        # and the published spread is numpy's quantiles of the members' own laws
    mu = np.stack([
        tor_mu_field(model.ensemble.tor_mg[("T1", "right")][m] / line.dx_m, member.law)
        for m, member in enumerate(model.ensemble.tor.members)
    ])
    spread = model.ensemble.tor_spread("T1", "right")
    assert spread is not None
    assert np.array_equal(spread, np.quantile(mu, (0.1, 0.5, 0.9), axis=0))
    assert not np.array_equal(spread, model.ensemble.spread("T1", "right"))


def test_members_differ_only_by_their_perturbed_parameters() -> None:
    line = demo()
    model = TwinModel(line)
    assert model.ensemble is not None and model.ensemble.tor is not None
    base = line.params.top_of_rail
    for member, z in zip(model.ensemble.tor.members, model.ensemble.tor.normals, strict=True):
        p = member.params
        assert p.k_consume_mg_per_j == pytest.approx(base.k_consume_mg_per_j * np.exp(0.5 * z[0]))
        assert p.mu_dry == pytest.approx(min(1.0, base.mu_dry * np.exp(0.05 * z[3])))
        assert p.mu_fm == pytest.approx(min(base.mu_fm * np.exp(0.1 * z[4]), 0.9 * p.mu_dry))
        assert p.rolling_radius_difference_m == base.rolling_radius_difference_m
        assert member.law == tor_law(p)


def gauge_face(model: TwinModel) -> list[bytes]:
    """Every gauge-face byte of the twin and its members, and the members' parameters."""
    assert model.ensemble is not None
    out = [model.rail_mg(*key).tobytes() for key in model.tor_mg]
    out += [a.tobytes() for a in model.ensemble.rail_mg.values()]
    out += [z.tobytes() for z in model.ensemble.track_normals.values()]
    return out


@pytest.mark.parametrize("offset", [-0.05, 0.05])  # below and above the members' mean there
def test_a_top_of_rail_reading_moves_the_top_of_rail_towards_it_and_nothing_else(
    offset: float,
) -> None:
    model = run(demo(16))
    assert model.ensemble is not None and model.ensemble.tor is not None
    at = front_m(model)
    assert 720.0 < at < 800.0, at
    model.settle("T1", tor_reading(0.4).time_ns)  # the state the reading meets (as assimilate)
    segment = int(at / model.line.dx_m)
    members_before = model.ensemble.tor_mu("T1", "right")[:, segment]
    measured = float(members_before.mean()) + offset
    reading = tor_reading(measured, at)
    before_face = gauge_face(model)
    det_before = float(model.adhesion_field("T1", "right")[segment])
    left_before = model.tor_mg[("T1", "left")].copy()
    ledger_before = model.tor_ledgers["T1"].lost_mg.get(ASSIMILATED, 0.0)
    analysis = assimilate(model, reading)
    assert analysis is not None
    # the members' prediction is their own law on their own product (by hand)
    assert analysis.prior_mean == pytest.approx(float(members_before.mean()), abs=1e-12)
    members_after = model.ensemble.tor_mu("T1", "right")[:, segment]
    det_after = float(model.adhesion_field("T1", "right")[segment])
    # towards the reading, not past it; the twin's top of rail moves the same way
    assert abs(members_after.mean() - measured) < abs(members_before.mean() - measured)
    assert 0.0 < (members_after.mean() - members_before.mean()) / offset < 1.0
    assert (det_after - det_before) / offset > 0.0
    assert members_after.std() < members_before.std()
    # the gauge face, its members and their parameters do not move; nor does the other rail
    assert gauge_face(model) == before_face
    assert np.array_equal(model.tor_mg[("T1", "left")], left_before)
    # what it added or removed is in the top of rail's ledger (the balance closes)
    booked = model.tor_ledgers["T1"].lost_mg.get(ASSIMILATED, 0.0) - ledger_before
    assert booked == pytest.approx(-analysis.added_mg, abs=1e-9)


def test_an_inspection_of_the_crown_is_assimilated_too() -> None:
    model = run(demo(16))
    assert model.ensemble is not None
    at = front_m(model)
    segment = int(at / model.line.dx_m)
    mg_before = float(model.tor_mg[("T1", "right")][segment])
    film = Inspection(
        kind="inspection", event_id="crown", time_ns=tor_reading(0.4).time_ns, track="T1",
        rail="right", chainage_m=at, interface="top_of_rail", film_g_per_m=0.0,
        sigma_g_per_m=0.001,
    )
    analysis = assimilate(model, film)
    assert analysis is not None and analysis.added_mg < 0.0  # an inspector saw none: less
    assert float(model.tor_mg[("T1", "right")][segment]) < mg_before


def test_a_top_of_rail_reading_corrects_nothing_without_the_members_top_of_rail() -> None:
    model = run(demo(16, tor_members=False))
    before = {k: a.copy() for k, a in model.tor_mg.items()}
    assert assimilate(model, tor_reading(0.4)) is None
    assert all(np.array_equal(a, before[k]) for k, a in model.tor_mg.items())


def test_the_snapshot_holds_the_members_top_of_rail_exactly() -> None:
    model = run(demo())
    assert assimilate(model, tor_reading(0.45, front_m(model))) is not None
    restored = TwinModel.restore(model.line, TwinSnapshot.from_bytes(model.snapshot().to_bytes()))
    assert model.ensemble is not None and restored.ensemble is not None
    for key, members in model.ensemble.tor_mg.items():
        assert restored.ensemble.tor_mg[key].tobytes() == members.tobytes(), key
    # and both go on alike
    nxt = dataclasses.replace(
        day_passages()[-1], event_id="next", entry_time_ns=tor_reading(0.4).time_ns + 10**9,
        exit_time_ns=tor_reading(0.4).time_ns + 60 * 10**9,
    )
    for twin in (model, restored):
        twin.apply_passage(nxt, controller_dispenses(twin, nxt))
    for key, members in model.ensemble.tor_mg.items():
        assert restored.ensemble.tor_mg[key].tobytes() == members.tobytes(), key


def test_a_format_6_snapshot_opens_with_members_drawn_around_the_twins_top_of_rail() -> None:
    model = run(demo())
    snapshot = model.snapshot()
    old = TwinSnapshot.from_bytes(snapshot.to_bytes())
    old.tor_normals, old.tor_members = None, {}  # what format 6 held (no members' top of rail)
    restored = TwinModel.restore(model.line, old)
    assert restored.ensemble is not None and model.ensemble is not None
    # by hand: each rail times exp(state_log_sigma z), z from the seeded "tor-around" draw
    keys = list(model.tor_mg)
    z = np.random.default_rng(
        line_entropy(model.ensemble.identity, model.line.params.ensemble.seed, "tor-around")
    ).standard_normal((8, len(keys)))
    for j, key in enumerate(keys):
        expected = model.tor_mg[key][None, :] * np.exp(0.3 * z[:, j])[:, None]
        assert np.array_equal(restored.ensemble.tor_mg[key], expected), key
    # the gauge face's members are the snapshot's, exactly
    for key, members in model.ensemble.rail_mg.items():
        assert np.array_equal(restored.ensemble.rail_mg[key], members)


def test_a_roll_back_restores_and_reapplies_the_members_top_of_rail() -> None:
    model = run(demo())
    assert model.ensemble is not None
    state = model.track_state("T1")
    assert state.tor_members is not None and set(state.tor_members) == set(RAILS)
    for rail, block in state.tor_members.items():  # only the stretch holding product is kept
        first = state.tor_offsets[rail]
        dense = model.ensemble.tor_mg[("T1", rail)]
        assert block.shape[1] < dense.shape[1] // 4
        assert not dense[:, :first].any() and not dense[:, first + block.shape[1]:].any()
        assert np.array_equal(block, dense[:, first:first + block.shape[1]])
    saved = {k: a.copy() for k, a in model.ensemble.tor_mg.items()}
    assert assimilate(model, tor_reading(0.5, front_m(model))) is not None
    assert not np.array_equal(model.ensemble.tor_mg[("T1", "right")], saved[("T1", "right")])
    model.restore_track_state(state)
    for key, members in saved.items():
        assert np.array_equal(model.ensemble.tor_mg[key], members), key


def test_a_member_holding_product_where_the_twin_has_none_is_still_advanced() -> None:
    """The twin's shortcut (a clean top of rail, no shot, clean treads: nothing to run) must not
    skip a member that still holds product (another consumption factor left it some)."""
    line = demo(4, memory=False)
    model = TwinModel(line)
    assert model.ensemble is not None and model.ensemble.tor is not None
    key = ("T1", "right")
    product = np.zeros(line.geometry["T1"].n_segments)
    product[int(720.0 / line.dx_m):int(760.0 / line.dx_m)] = 50.0
    model.ensemble.tor_mg[key][:] = product
    model.ensemble.tor.wet.add(key)
    passage = day_passages()[0]
    model.apply_passage(passage, [])  # no shot: the twin's top of rail stays clean
    assert not model.tor_mg[key].any()
    for m, z in enumerate(model.ensemble.tor.normals):
        params = member_tor(line.params.top_of_rail, line.params.ensemble, z)
        plain_line = demo(0, memory=False, top_of_rail=params.model_dump())
        snapshot = TwinModel(plain_line).snapshot()
        snapshot.tor_mg[key] = product.copy()
        plain = TwinModel.restore(plain_line, snapshot)
        plain.apply_passage(passage, [])
        assert np.array_equal(model.ensemble.tor_mg[key][m], plain.tor_mg[key]), m
        assert not np.array_equal(plain.tor_mg[key], product)  # it consumed some
