"""The assimilation ensemble inside the twin (twin.ensemble, twin.assimilation).

Members are checked against independent runs: a member of zero spread is the deterministic
twin bit for bit (same inputs, same kernel), and every member equals a plain ``TwinModel``
run at that member's parameters (wheel memory off, so wheels start clean in both).
"""

from typing import Any

import numpy as np
import pytest

from schemas.line import LineConfig
from schemas.loading import load_line
from schemas.measurements import FrictionReading
from tests.twin._helpers import small_line
from twin.assimilation import ASSIMILATED, assimilate
from twin.controllers import controller_dispenses
from twin.ensemble import (
    DAEMON_ENSEMBLE_MEMBERS,
    PERTURBED,
    QUANTILES,
    draw_normals,
    member_quantiles,
    member_transport,
    spreads_from_calibration,
    with_members,
)
from twin.events import Dispense, Passage, Weather
from twin.geometry import RAILS
from twin.line_model import LineModel
from twin.model import TwinModel, TwinSnapshot

NS = 1_000_000_000
T0 = 1_800_000_000 * NS
ZERO_SPREAD = {f: 0.0 for f in ("k_consume_log_sigma", "s_wheel_logit_sigma",
                                "c_per_mg_log_sigma", "mu_dry_log_sigma", "mu_lub_log_sigma")}


def line(members: int = 8, *, memory: bool = True, ageing: bool = True, **ensemble: Any) -> LineModel:
    """A 1000 m line, a left curve with a lubricator at its start (pulses every train)."""
    parameters: dict[str, Any] = {
        "ensemble": {"members": members, **ensemble},
        "wheels": {"memory": memory},
        "transport": {"rail_ageing_time_constant_h": 24.0} if ageing else {},
        "weather": {"rain_washoff_per_mm": 0.05, "wet_mu_dry": 0.3},
    }
    raw = small_line(
        curves=[{"id": "C1", "start_m": 200.0, "end_m": 700.0, "radius_m": 300.0,
                 "turns": "left", "transition_m": 20.0}],
        lubricators=[{"id": "L1", "track": "T1", "chainage_m": 210.0, "rails": ["right"],
                      "controller": {"type": "pulses", "pulses": 2, "every_n_trains": 1}}],
        parameters=parameters,
    )
    return LineModel(LineConfig.model_validate(raw.model_dump()))


def passage(k: int, direction: str = "forward") -> Passage:
    return Passage(
        event_id=f"p{k}", track="T1", consist="train", train_id=f"tr{k % 3}",
        entry_time_ns=T0 + k * 600 * NS, exit_time_ns=T0 + k * 600 * NS + 60 * NS,
        direction=direction,  # type: ignore[arg-type]
    )


def drive(model: TwinModel, start: int, count: int) -> None:
    """Passages both ways with their shots, a shot with no train and a shower between."""
    for k in range(start, start + count):
        p = passage(k, "reverse" if k % 4 == 3 else "forward")
        model.apply_passage(p, controller_dispenses(model, p))
        if k % 5 == 1:
            model.deposit(Dispense(event_id=f"d{k}", lubricator="L1",
                                   time_ns=p.exit_time_ns + 30 * NS, mass_g=1.2, target="rail"))
        if k % 7 == 2:
            model.apply_weather("T1", Weather(event_id=f"w{k}", time_ns=p.exit_time_ns + 40 * NS,
                                              rain_mm_h=3.0))


def test_the_deterministic_field_does_not_see_the_ensemble() -> None:
    plain, with_members = TwinModel(line(0)), TwinModel(line(8))
    assert plain.ensemble is None and with_members.ensemble is not None
    drive(plain, 0, 20)
    drive(with_members, 0, 20)
    for rail in RAILS:
        assert plain.rail_mg("T1", rail).tobytes() == with_members.rail_mg("T1", rail).tobytes()
    assert plain.ledgers["T1"].to_meta() == with_members.ledgers["T1"].to_meta()


def test_a_member_of_zero_spread_is_the_twin_bit_for_bit() -> None:
    """Same doses, deposits, wheel loads, weather, ageing and both directions of travel."""
    model = TwinModel(line(3, **ZERO_SPREAD))
    drive(model, 0, 24)
    assert model.ensemble is not None
    for rail in RAILS:
        det = model.rail_mg("T1", rail)
        assert det.any() or rail == "left"
        for row in model.ensemble.rail_mg[("T1", rail)]:
            assert row.tobytes() == det.tobytes()
        # and their field is the twin's, the wet law where it rains included
        wet = model.wet("T1")
        assert wet is not None and wet.any()
        for row in model.ensemble.mu("T1", rail, wet):
            assert row.tobytes() == model.mu_field("T1", rail).tobytes()


def test_every_member_is_a_plain_run_at_its_parameters() -> None:
    ens_line = line(4, memory=False)
    model = TwinModel(ens_line)
    drive(model, 0, 16)
    assert model.ensemble is not None
    for m, z in enumerate(model.ensemble.normals):
        transport = member_transport(ens_line.params.transport, ens_line.params.ensemble, z)
        raw = ens_line.config.model_dump()
        raw["parameters"]["transport"] = transport.model_dump()
        raw["parameters"]["ensemble"]["members"] = 0
        single = TwinModel(LineModel(LineConfig.model_validate(raw)))
        drive(single, 0, 16)
        for rail in RAILS:
            assert model.ensemble.rail_mg[("T1", rail)][m].tobytes() == single.rail_mg("T1", rail).tobytes()


def test_draws_are_seeded_by_the_line_geometry_and_the_seed() -> None:
    params = line(8).params.ensemble
    assert np.array_equal(draw_normals("small", params), draw_normals("small", params))
    assert not np.array_equal(draw_normals("small", params), draw_normals("other", params))
    other_seed = params.model_copy(update={"seed": params.seed + 1})
    assert not np.array_equal(draw_normals("small", params), draw_normals("small", other_seed))
    assert draw_normals("small", params).shape == (8, len(PERTURBED))
    a, b = TwinModel(line(8)), TwinModel(line(8))
    drive(a, 0, 10)
    drive(b, 0, 10)
    assert a.snapshot().to_bytes() == b.snapshot().to_bytes()
    # the same line under another name (a day replayed --as-line) draws the same members
    renamed = LineModel(line(8).config.model_copy(update={"id": "renamed"}))
    assert a.ensemble is not None
    assert np.array_equal(TwinModel(renamed).ensemble.normals, a.ensemble.normals)  # type: ignore[union-attr]


def test_member_parameters_stay_valid() -> None:
    params = line(8, k_consume_log_sigma=3.0, mu_lub_log_sigma=1.0, mu_dry_log_sigma=1.0).params
    for z in (np.full(5, 6.0), np.full(5, -6.0)):
        t = member_transport(params.transport, params.ensemble, z)
        assert 0.0 < t.k_consume_mg_per_j <= 1.0 and 0.0 < t.s_wheel < 1.0
        assert 0.001 <= t.mu_lub < t.mu_dry <= 1.0


def test_snapshot_round_trip_is_exact_and_goes_on_the_same() -> None:
    model = TwinModel(line(8))
    drive(model, 0, 12)
    data = model.snapshot().to_bytes()
    restored = TwinModel.restore(model.line, TwinSnapshot.from_bytes(data))
    assert restored.snapshot().to_bytes() == data
    assert model.ensemble is not None and restored.ensemble is not None
    assert np.array_equal(restored.ensemble.normals, model.ensemble.normals)
    for key in model.line.rails:  # the members themselves, not drawn again
        assert restored.ensemble.rail_mg[key].tobytes() == model.ensemble.rail_mg[key].tobytes()
    drive(model, 12, 6)
    drive(restored, 12, 6)
    assert restored.snapshot().to_bytes() == model.snapshot().to_bytes()
    for key in model.line.rails:
        assert restored.ensemble.rail_mg[key].tobytes() == model.ensemble.rail_mg[key].tobytes()


def test_a_snapshot_without_members_gets_them_drawn_around_its_rails() -> None:
    plain = TwinModel(line(0))
    drive(plain, 0, 12)
    snap = TwinSnapshot.from_bytes(plain.snapshot().to_bytes())
    assert snap.ensemble_normals is None
    opened = TwinModel.restore(line(8), snap)
    again = TwinModel.restore(line(8), snap)
    assert opened.ensemble is not None and again.ensemble is not None
    det = plain.rail_mg("T1", "right")
    members = opened.ensemble.rail_mg[("T1", "right")]
    ratio = members[:, det > 0] / det[det > 0]
    assert np.allclose(ratio, ratio[:, :1])  # one multiplier per member and rail
    assert len(set(ratio[:, 0].round(12))) == 8 and np.all(ratio > 0)
    assert np.array_equal(members, again.ensemble.rail_mg[("T1", "right")])
    # the deterministic state itself is unchanged
    assert opened.rail_mg("T1", "right").tobytes() == det.tobytes()


def test_a_roll_back_restores_the_members() -> None:
    model = TwinModel(line(8))
    drive(model, 0, 6)
    pre = model.track_state("T1")
    assert set(pre.members) == set(RAILS) and pre.members["right"].shape == (8, 1000)
    want = model.snapshot().to_bytes()
    drive(model, 6, 4)
    model.restore_track_state(pre)
    model.passage_order -= 4  # the arrival count is the handler's (not in a track state)
    # the wheels' newest versions are the handler's too: compare the track's arrays
    restored = model.snapshot()
    original = TwinSnapshot.from_bytes(want)
    for key in model.line.rails:
        assert restored.members[key].tobytes() == original.members[key].tobytes()
        assert restored.rail_mg[key].tobytes() == original.rail_mg[key].tobytes()


def reading(mu: float, chainage: float = 310.0, sigma: float = 0.02, **kw: Any) -> FrictionReading:
    base: dict[str, Any] = dict(
        kind="friction", event_id="r1", time_ns=T0 + 20 * 600 * NS, track="T1", rail="right",
        chainage_m=chainage, interface="gauge_face", mu=mu, sigma=sigma,
        instrument="hand_tribometer",
    )
    base.update(kw)
    return FrictionReading(**base)


def test_a_reading_pulls_the_members_and_the_twin_towards_it() -> None:
    model = TwinModel(line(16, ageing=False))
    drive(model, 0, 20)
    assert model.ensemble is not None
    model.settle("T1", reading(0.3).time_ns)  # the rain in force washes meanwhile
    members_before = model.ensemble.rail_mg[("T1", "right")].copy()
    det_before = model.rail_mg("T1", "right").copy()
    lost_before = model.ledgers["T1"].lost_mg.get(ASSIMILATED, 0.0)
    seg = model.line.geometry["T1"].segment_of(310.0)  # the grease's front: members differ
    mu_twin = float(model.mu_field("T1", "right")[seg])
    target = 0.30 if mu_twin < 0.25 else 0.15
    analysis = assimilate(model, reading(target))
    assert analysis is not None
    assert abs(analysis.posterior_mean - target) < abs(analysis.prior_mean - target)
    assert analysis.posterior_std < analysis.prior_std
    members = model.ensemble.rail_mg[("T1", "right")]
    det = model.rail_mg("T1", "right")
    assert np.all(members >= 0.0) and np.all(det >= 0.0)
    # nothing moves beyond 2c = 400 m of the reading
    far = np.abs(model.line.geometry["T1"].centres_m - 310.0) >= 400.0
    assert np.array_equal(members[:, far], members_before[:, far])
    assert np.array_equal(det[far], det_before[far])
    # the twin moved by the members' mean increment (clipped at 0): the ledger books it
    assert not np.array_equal(det, det_before)
    added = float(det.sum() - det_before.sum())
    assert analysis.added_mg == pytest.approx(added, rel=1e-12, abs=1e-9)
    assert model.ledgers["T1"].lost_mg[ASSIMILATED] - lost_before == pytest.approx(-added, abs=1e-9)
    zones = sum(z.lost_mg.get(ASSIMILATED, 0.0) for z in model.ledgers["T1"].zones.values())
    assert zones == pytest.approx(-added, abs=1e-9)


def test_readings_it_does_not_use() -> None:
    model = TwinModel(line(8))
    drive(model, 0, 5)
    before = model.snapshot().to_bytes()
    assert assimilate(model, reading(0.2, interface="top_of_rail")) is None
    # a rail dry in every member: the prediction's spread is the parameters' only
    assert assimilate(model, reading(0.2, chainage=900.0)) is None
    assert model.snapshot().to_bytes() == before
    assert assimilate(TwinModel(line(0)), reading(0.2)) is None


def test_spread_is_the_members_quantiles() -> None:
    model = TwinModel(line(11))
    drive(model, 0, 15)
    assert model.ensemble is not None
    spread = model.ensemble.spread("T1", "right")
    mu = model.ensemble.mu("T1", "right")
    ordered = np.sort(mu, axis=0)  # 11 members: p10 = 2nd, p50 = 6th, p90 = 10th value
    assert np.array_equal(spread[0], ordered[1]) and np.array_equal(spread[1], ordered[5])
    assert np.array_equal(spread[2], ordered[9])
    assert np.all(spread[0] <= spread[2])
    for n in (2, 5, 16, 17):  # numpy's own default method, bit for bit
        values = np.random.default_rng(n).gamma(2.0, size=(n, 300))
        assert np.array_equal(member_quantiles(values, QUANTILES), np.quantile(values, QUANTILES, axis=0))


def test_spreads_from_a_calibration(tmp_path: Any) -> None:
    path = tmp_path / "calibration.json"
    path.write_text('{"parameters": {"k_consume_mg_per_j": {"value": 0.004, "std": 0.001, '
                    '"low": 0.001, "high": 0.01}, "transport.s_wheel": {"value": 0.8, "std": 0.04}}}')
    params = spreads_from_calibration(path, line(8).params.ensemble)
    assert params.k_consume_log_sigma == pytest.approx(0.25)
    assert params.s_wheel_logit_sigma == pytest.approx(0.04 / (0.8 * 0.2))
    assert params.c_per_mg_log_sigma == line(8).params.ensemble.c_per_mg_log_sigma


def test_the_members_work_waits_and_comes_out_the_same() -> None:
    """Members advanced later (``flush`` on the first read) hold what at once would."""
    waiting, eager = TwinModel(line(8)), TwinModel(line(8))
    assert waiting.ensemble is not None and eager.ensemble is not None
    for k in range(10):
        p = passage(k, "reverse" if k % 4 == 3 else "forward")
        shots = controller_dispenses(waiting, p)
        waiting.apply_passage(p, shots)
        eager.apply_passage(p, shots)
        eager.ensemble.flush()
    assert waiting.ensemble.behind > 0 and eager.ensemble.behind == 0
    for key in waiting.line.rails:
        assert waiting.ensemble.rail_mg[key].tobytes() == eager.ensemble.rail_mg[key].tobytes()
    assert waiting.ensemble.behind == 0


def test_the_daemons_members_setting() -> None:
    config = load_line("demo")
    assert with_members(config, None).parameters.ensemble.members == DAEMON_ENSEMBLE_MEMBERS
    assert with_members(config, 0).parameters.ensemble.members == 0
    assert with_members(config, 5).parameters.ensemble.members == 5
    raw = config.model_dump(exclude_unset=True)
    raw.setdefault("parameters", {})["ensemble"] = {"members": 4}
    set_here = LineConfig.model_validate(raw)
    assert with_members(set_here, None).parameters.ensemble.members == 4  # the config's own
    assert with_members(set_here, 0).parameters.ensemble.members == 0  # the setting wins
    with pytest.raises(ValueError, match="members"):
        with_members(config, 65)
