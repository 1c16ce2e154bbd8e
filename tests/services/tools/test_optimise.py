"""The dosing optimiser: its proposal re-checked by runs it did not make (issue 14).

A small line (tests/twin/_helpers.small_line): one track, two left-hand curves with their own
flange greaser on the outer (right) rail, a right-hand curve with nothing on its outer (left)
rail, a left-hand curve with no greaser of its own far after the second, and a wide curve with
no target. Today's settings are generous (3 pulses every train), so the optimiser has grease
to save. The re-checks:

- an **independent replay**: a fresh twin driven passage by passage with the dispenses the
  proposed settings give (``twin.controllers``), the coverage of every target counted segment
  by segment in plain Python on ``TwinModel.mu_field`` after each passage;
- a plain ``WhatIfRequest`` with the proposal's changes as overrides through the what-if
  engine, for the grease.
"""

import datetime as dt
import math
import threading
from functools import cache
from typing import Any

import numpy as np
import pytest

from schemas.api import HoursHorizon, WhatIfRequest
from schemas.line import LineConfig
from schemas.loading import load_line
from schemas.lubricator import Lubricator
from schemas.optimise import OptimiseProgress, OptimiseResult, SettingsRange
from services.core.handler import TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.tools.optimise import OptimiseCancelled, OptimiseError, OptimiseProblem, optimise
from services.tools.optimise.ladder import ladder
from services.tools.optimise.result import change_between
from services.tools.whatif.engine import WhatIfEngine
from services.tools.whatif.runs import StateCopy
from tests.twin._helpers import small_line
from twin.controllers import controller_dispenses
from twin.line_model import LineModel
from twin.lubricator_change import apply_change
from twin.model import TwinModel

NOW = dt.datetime(2026, 12, 20, 12, 0, tzinfo=dt.UTC)
HOURS = 24.0
GENEROUS = {"type": "pulses", "pulses": 3, "every_n_trains": 1}


def greaser(lub_id: str, chainage_m: float) -> dict[str, Any]:
    return {"id": lub_id, "track": "T1", "chainage_m": chainage_m, "rails": ["right"],
            "controller": GENEROUS, "applicator_length_m": 2.0}


def make_config(**optimise_block: Any) -> LineConfig:
    base = small_line(
        length_m=2400.0,
        curves=[
            {"id": "C1", "start_m": 200, "end_m": 500, "radius_m": 300, "turns": "left",
             "cant_mm": 100, "transition_m": 30},
            {"id": "C2", "start_m": 700, "end_m": 950, "radius_m": 400, "turns": "left",
             "cant_mm": 100, "transition_m": 30},
            {"id": "C3", "start_m": 1100, "end_m": 1350, "radius_m": 300, "turns": "right",
             "cant_mm": 100, "transition_m": 30},
            {"id": "C4", "start_m": 1500, "end_m": 1600, "radius_m": 2000, "turns": "left",
             "transition_m": 20},
            {"id": "C5", "start_m": 1900, "end_m": 2150, "radius_m": 300, "turns": "left",
             "cant_mm": 100, "transition_m": 30},
        ],
        lubricators=[greaser("L1", 215.0), greaser("L2", 715.0)],
    )
    raw = base.model_dump(mode="json", exclude_none=True)
    raw["traffic"] = {
        "periods": [{"start": "06:00", "end": "12:00", "headway_min": 5}],
        "runs": [{"track": "T1", "consists": ["train"]}],
    }
    # a 0.6 share: these curves start dry and the horizon is short
    raw["optimise"] = {"settings": {"pulses_max": 4, "every_max": 4},
                       "flange": [{"radius_below_m": 1000.0, "min_fraction": 0.6}],
                       **optimise_block}
    return LineConfig.model_validate(raw)


def problem(config: LineConfig | None = None, **kwargs: Any) -> OptimiseProblem:
    config = config or make_config()
    handler = TwinHandler(TwinModel(LineModel(config)))
    state = StateCopy(handler.seq, handler.watermark_ns, handler.snapshot())
    # a fixed start (an empty twin starts at the next service day of the wall clock)
    state = StateCopy(state.seq, int(NOW.timestamp()) * 1_000_000_000, state.snapshot)
    return OptimiseProblem(config, state=state, hours=HOURS, **kwargs)


@cache
def solved() -> OptimiseResult:
    return optimise(problem(), jobs=1)


def horizon_passages(line: LineModel, start_ns: int) -> list[Any]:
    return list(WhatIfEngine(line).plan(HoursHorizon(type="hours", hours=HOURS), start_ns,
                                        list(line.geometry)).passages)


def naive_replay(
    config: LineConfig, settings: dict[str, Lubricator], start_ns: int,
) -> tuple[dict[str, float], dict[str, float]]:
    """(share per target, grease per lubricator (g)), independently counted.

    Gauge face: curves below 1000 m, outer rail where a flange touches, mu <= the class's
    mu_max after every passage on the track; top of rail: 210 m from each unit on its rails,
    top-of-rail mu in [0.30, 0.40] (the defaults, written out here).
    """
    line = LineModel(config)
    handler = TwinHandler(TwinModel(line))
    handler.model.settings.update(settings)
    mu_max = config.optimise.flange[0].mu_max
    targets: dict[str, tuple[str, str, list[tuple[str, list[int]]]]] = {}
    for track in line.geometry:
        for curve in line.curves(track):
            if curve.radius_m >= 1000.0:
                continue
            spans = line.contact_spans(track, curve.outer_rail)
            segments = [i for i in range(curve.first_segment, curve.end_segment)
                        if any(a <= i < b for a, b in spans)]
            if segments:
                targets[f"{track}/{curve.id}"] = ("flange", track, [(curve.outer_rail, segments)])
    for lub in line.lubricators.values():
        if lub.kind == "top_of_rail":
            first = line.lubricator_segment(lub)
            stretch = list(range(first, min(first + 210, line.geometry[lub.track].n_segments)))
            targets[f"{lub.track}/{lub.id}/top_of_rail"] = (
                "tor", lub.track, [(rail, stretch) for rail in lub.rails])
    met = dict.fromkeys(targets, 0)
    on_track: dict[str, int] = {}
    grease: dict[str, float] = {}
    for passage in horizon_passages(line, start_ns):
        for dispense in controller_dispenses(handler.model, passage):
            assert handler.handle(dispense_event(dispense)).accepted
            grease[dispense.lubricator] = grease.get(dispense.lubricator, 0.0) + dispense.mass_g
        assert handler.handle(passage_event(passage)).accepted
        on_track[passage.track] = on_track.get(passage.track, 0) + 1
        for key, (kind, track, where) in targets.items():
            if track != passage.track:
                continue
            for rail, segments in where:
                if kind == "flange":
                    mu = handler.model.mu_field(track, rail).astype(np.float32)
                    met[key] += sum(1 for i in segments if float(mu[i]) <= mu_max)
                else:
                    tor = handler.model.adhesion_field(track, rail).astype(np.float32)
                    met[key] += sum(1 for i in segments if 0.30 <= float(tor[i]) <= 0.40)
    share = {
        key: met[key] / (on_track.get(track, 0) * sum(len(s) for _, s in where))
        for key, (_, track, where) in targets.items()
    }
    return share, grease


def proposed_settings(result: OptimiseResult, config: LineConfig) -> dict[str, Lubricator]:
    """Today's settings with the proposal's changes applied (the apply path's rule)."""
    line = LineModel(config)
    settings = dict(TwinModel(line).settings)
    for lub in result.lubricators:
        if lub.change is not None:
            settings[lub.id] = apply_change(settings[lub.id], lub.change)
    return settings


def test_the_proposal_meets_every_feasible_target_in_an_independent_replay() -> None:
    result = solved()
    config = make_config()
    start = result.horizon.start_time_ns
    today_cov, today_grease = naive_replay(config, dict(TwinModel(LineModel(config)).settings),
                                           start)
    cov, grease = naive_replay(config, proposed_settings(result, config), start)
    feasible = {c.target: c for c in result.curves if c.feasible}
    assert set(feasible) == {"T1/C1", "T1/C2"}
    for key in feasible:
        assert today_cov[key] >= 0.6  # today's generous settings meet them: grease to save
        assert cov[key] >= 0.6, (key, cov[key])
        assert cov[key] == pytest.approx(feasible[key].proposed_fraction, abs=1e-6)
        assert today_cov[key] == pytest.approx(feasible[key].today_fraction, abs=1e-6)
    assert sum(grease.values()) < sum(today_grease.values())
    assert result.proposed.grease_g_per_day == pytest.approx(sum(grease.values()) / 1.0)
    assert result.today.grease_g_per_day == pytest.approx(sum(today_grease.values()))
    assert result.proposed.targets_met == result.proposed.targets_feasible == 2
    # the front: by grease, each point more coverage than the last; the proposal among the sets
    grease_axis = [p.grease_g_per_day for p in result.front]
    assert grease_axis == sorted(grease_axis)
    assert all(a.coverage < b.coverage for a, b in zip(result.front, result.front[1:], strict=False))
    (mine,) = [p for p in result.evaluated if p.label == "proposed"]
    assert mine.grease_g_per_day == pytest.approx(result.proposed.grease_g_per_day)


def test_a_plain_whatif_with_the_proposal_as_overrides_fires_the_same_grease() -> None:
    result = solved()
    line = LineModel(make_config())
    engine = WhatIfEngine(line, now=lambda: NOW)
    state = problem().state
    assert state is not None
    overrides = {
        lub.id: lub.change.model_dump(exclude_none=True)
        for lub in result.lubricators if lub.change is not None
    }
    assert overrides, "the generous settings leave grease to save"
    answer = engine.run(state, WhatIfRequest.model_validate(
        {"horizon": {"type": "hours", "hours": HOURS}, "overrides": overrides}))
    by_id = {lub.id: lub for lub in answer.lubricators}
    for lub in result.lubricators:
        assert by_id[lub.id].scenario.grease_g == pytest.approx(lub.proposed_grease_g_per_day)
        assert by_id[lub.id].baseline.grease_g == pytest.approx(lub.today_grease_g_per_day)
    assert answer.totals.scenario.grease_g <= answer.totals.baseline.grease_g


def test_infeasible_targets_are_reported_with_their_reason() -> None:
    result = solved()
    why = {i.target: i for i in result.infeasible}
    assert why["T1/C3"].code == "no_lubricator"
    assert "no flange lubricator stands upstream" in why["T1/C3"].reason
    assert "left" in why["T1/C3"].reason  # its outer rail
    c5 = why["T1/C5"]
    assert c5.code == "out_of_reach" and c5.nearest_lubricator == "L2"
    assert c5.distance_m == pytest.approx(1900.0 - 715.0)
    assert f"{c5.best_fraction:.0%}" in c5.reason and "target 60%" in c5.reason
    assert "T1/C4" not in {c.target for c in result.curves}  # R 2000 m: no radius class
    # the proposal never makes an infeasible target worse than today (C5 lives on L2's carry)
    outcome = {c.target: c for c in result.curves}
    assert outcome["T1/C5"].today_fraction > 0.0
    assert outcome["T1/C5"].required_fraction == pytest.approx(outcome["T1/C5"].today_fraction)
    assert outcome["T1/C5"].proposed_fraction >= outcome["T1/C5"].today_fraction
    assert outcome["T1/C3"].required_fraction is None  # blocked: nothing to hold


def test_one_job_and_two_jobs_give_the_same_result() -> None:
    two = optimise(problem(), jobs=2)
    assert two.model_dump(exclude={"elapsed_s"}) == solved().model_dump(exclude={"elapsed_s"})


def test_progress_is_reported_and_a_cancel_stops_between_rounds() -> None:
    seen: list[OptimiseProgress] = []
    cancel = threading.Event()

    def watch(p: OptimiseProgress) -> None:
        seen.append(p)
        if p.stage == "bisect":
            cancel.set()

    with pytest.raises(OptimiseCancelled, match="cancelled"):
        optimise(problem(), jobs=1, progress=watch, cancel=cancel)
    assert [p.stage for p in seen][:2] == ["start", "bounds"]
    assert seen[-1].stage == "bisect" and seen[-1].runs_done >= 2


def test_a_fixed_lubricator_keeps_its_settings_and_bad_targets_are_refused() -> None:
    fixed = optimise(problem(make_config(lubricators={"L2": {"fixed": True}})), jobs=1)
    lub = {lub.id: lub for lub in fixed.lubricators}["L2"]
    assert lub.fixed and lub.change is None and lub.proposed == lub.today
    # a problem's own targets replace the line's block (the API's request body)
    own = make_config(curves={"T1/C1": {"skip": True}}).optimise
    skipped = optimise(problem(targets=own), jobs=1)
    assert "T1/C1" not in {c.target for c in skipped.curves} and skipped.targets == own
    with pytest.raises(OptimiseError, match=r"unknown lubricators \['L9'\]"):
        optimise(problem(make_config(lubricators={"L9": {"fixed": True}})), jobs=1)
    with pytest.raises(OptimiseError, match="unknown curves"):
        optimise(problem(make_config(curves={"T1/C99": {"skip": True}})), jobs=1)
    with pytest.raises(OptimiseError, match="hours"):
        optimise(OptimiseProblem(make_config(), hours=0.0), jobs=1)
    wide = {"settings": {"pulses_max": 50, "every_max": 1000}}
    with pytest.raises(OptimiseError, match="50000 settings, more than 5000; narrow"):
        optimise(problem(make_config(**wide)), jobs=1)
    with pytest.raises(OptimiseError, match="jobs"):
        optimise(problem(), jobs=0)


def test_per_curve_targets_and_radius_classes() -> None:
    targets = make_config(
        flange=[{"radius_below_m": 350.0, "mu_max": 0.18, "min_fraction": 0.9},
                {"radius_below_m": 1000.0}],
        curves={"T1/C2": {"min_fraction": 0.5}, "T1/C3": {"skip": True}},
    ).optimise
    c1 = targets.flange_target("T1", "C1", 300.0)
    assert c1 is not None and (c1.mu_max, c1.min_fraction) == (0.18, 0.9)
    c2 = targets.flange_target("T1", "C2", 400.0)
    assert c2 is not None and (c2.mu_max, c2.min_fraction) == (0.2, 0.5)
    assert targets.flange_target("T1", "C3", 300.0) is None
    assert targets.flange_target("T1", "C4", 2000.0) is None
    assert math.isclose(targets.refill_days_of("L1"), 14.0)


def test_the_change_of_every_rung_turns_today_into_that_rung() -> None:
    today = TwinModel(LineModel(make_config())).settings["L1"]
    rungs = ladder(today, SettingsRange(pulses_max=3, every_max=3))
    assert not rungs[0].enabled  # off first, then rising grease per train
    rates = [r.controller.shot_mass_g / r.controller.every_n_trains for r in rungs[1:]]
    assert rates == sorted(rates) and len(set(rates)) == len(rates) == 7  # 1/3 .. 3 pulses
    # of equal rates the most frequent shot is kept: 1x1, never 2x2 or 3x3
    assert all(math.gcd(r.controller.pulses, r.controller.every_n_trains) == 1 for r in rungs[1:])
    for rung in rungs:
        change = change_between(today, rung)
        if rung == today:
            assert change is None
            continue
        assert change is not None
        applied = apply_change(today, change)
        assert (applied.enabled, applied.controller) == (rung.enabled, rung.controller)


@pytest.mark.slow
def test_the_demo_lines_proposal_holds_in_an_independent_replay() -> None:
    """The demo line, all 30 lubricators, 24 h: every feasible target met, less grease."""
    config = load_line("demo")
    result = optimise(problem(config), jobs=2)
    start = result.horizon.start_time_ns
    today_share, today_grease = naive_replay(config, dict(TwinModel(LineModel(config)).settings),
                                             start)
    share, grease = naive_replay(config, proposed_settings(result, config), start)
    outcome = {c.target: c for c in result.curves}
    assert set(outcome) == set(share)
    for key, c in outcome.items():
        assert share[key] == pytest.approx(c.proposed_fraction, abs=1e-6), key
        assert today_share[key] == pytest.approx(c.today_fraction, abs=1e-6), key
        if c.feasible:
            assert share[key] >= c.min_fraction, key
        elif c.required_fraction is not None:
            assert share[key] >= today_share[key], key
    assert sum(grease.values()) <= sum(today_grease.values())
    assert result.proposed.targets_met == result.proposed.targets_feasible


def test_a_long_curve_sizes_every_unit_standing_in_it() -> None:
    raw = make_config().model_dump(mode="json", exclude_none=True)
    raw["tracks"][0]["curves"] = [
        {"id": "C1", "start_m": 200, "end_m": 1000, "radius_m": 300, "turns": "left",
         "cant_mm": 100, "transition_m": 30},
    ]
    raw["lubricators"] = [greaser("A", 215.0), greaser("B", 600.0)]
    config = LineConfig.model_validate(raw)
    result = optimise(problem(config), jobs=1)
    (curve,) = result.curves
    assert curve.owners == ["A", "B"] and curve.owner == "A" and curve.feasible
    assert {lub.id: lub.owns for lub in result.lubricators} == {"A": ["T1/C1"], "B": ["T1/C1"]}
    share, grease = naive_replay(config, proposed_settings(result, config),
                                 result.horizon.start_time_ns)
    assert share["T1/C1"] >= 0.6
    assert share["T1/C1"] == pytest.approx(curve.proposed_fraction, abs=1e-6)
    assert sum(grease.values()) == pytest.approx(result.proposed.grease_g_per_day)
    assert result.proposed.grease_g_per_day < result.today.grease_g_per_day


def test_the_proposal_lets_every_reservoir_last_to_its_refill() -> None:
    raw = make_config().model_dump(mode="json", exclude_none=True)
    raw["lubricators"][0]["reservoir"] = {"capacity_kg": 25.0, "initial_kg": 0.3}  # L1
    config = LineConfig.model_validate(raw)
    result = optimise(problem(config), jobs=1)
    lub = {lub.id: lub for lub in result.lubricators}["L1"]
    assert lub.reservoir_kg == pytest.approx(0.3)
    # today's 3x1 (272 g/day) empties it in about a day; 14 days allow 21.4 g/day, less
    # than its least setting on (1x4, 22.7 g/day): off is all it may do
    assert lub.today_reservoir_life_days is not None and lub.today_reservoir_life_days < 14.0
    assert not result.today.reservoirs_last and result.proposed.reservoirs_last
    assert lub.proposed_grease_g_per_day * 14.0 <= 300.0 and not lub.proposed.enabled
    why = {i.target: i for i in result.infeasible}["T1/C1"]
    assert why.code == "max_setting_short"
    assert "L1's reservoir (0.3 kg) allows no more until its refill in 14 days" in why.reason
