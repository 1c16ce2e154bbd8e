"""What-if answers carry the ensemble's spread per curve (p10/p90 of the members' mean mu).

Expected values: a handler driven here through the same planned passages, its members' mu
at the end averaged over each curve's outer rail, and numpy's percentiles of those means.
"""

import datetime as dt
from functools import cache

import numpy as np

from schemas.api import HoursHorizon, WhatIfRequest
from schemas.loading import load_line
from services.core.handler import TwinHandler
from services.core.state_codec import restore_handler
from services.tools.whatif.engine import WhatIfEngine
from services.tools.whatif.runs import StateCopy
from tests.services.tools.test_whatif import drive
from twin.ensemble import with_members
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day


@cache
def line(members: int) -> LineModel:
    return LineModel(with_members(load_line("demo"), members))


def state(members: int) -> StateCopy:
    handler = TwinHandler(TwinModel(line(members)))
    drive(handler, passages_for_day(line(members), dt.date(2026, 12, 14))[:20])
    return StateCopy(handler.seq, handler.watermark_ns, handler.snapshot())


def test_curves_carry_the_members_spread_of_mu() -> None:
    copy = state(8)
    engine = WhatIfEngine(line(8))
    ask = WhatIfRequest.model_validate({"horizon": {"type": "hours", "hours": 2},
                                        "overrides": {"T1-C4-1": {"every_n_trains": 1}}})
    answer = engine.run(copy, ask, deadline=None)
    plan = engine.plan(HoursHorizon(type="hours", hours=2), copy.watermark_ns, ["T1", "T2"])
    whole = restore_handler(line(8), copy.snapshot)
    drive(whole, list(plan.passages))
    assert whole.model.ensemble is not None
    geometry = line(8).geometry
    checked = 0
    for curve in answer.curves:
        span = next(c for c in geometry[curve.track].curves if c.id == curve.curve)
        base = curve.baseline
        assert base.mu_mean_p10 is not None and base.mu_mean_p90 is not None
        assert base.mu_mean_p10 <= base.mu_mean_p90
        members = whole.model.ensemble.mu(
            curve.track, span.outer_rail, whole.model.wet(curve.track)
        )
        means = members[:, span.first_segment : span.end_segment].mean(axis=1)
        p10, p90 = np.quantile(means, (0.1, 0.9))
        assert (base.mu_mean_p10, base.mu_mean_p90) == (float(p10), float(p90))
        # the members' top of rail: their mean adhesion mu over the curve, both rails
        tor = np.mean([whole.model.ensemble.tor_mu(curve.track, r)[
            :, span.first_segment : span.end_segment].mean(axis=1) for r in ("left", "right")],
            axis=0)
        t10, t90 = np.quantile(tor, (0.1, 0.9))
        assert (base.tor_mu_mean_p10, base.tor_mu_mean_p90) == (float(t10), float(t90))
        checked += 1
    assert checked == len(answer.curves) > 10


def test_no_ensemble_no_spread() -> None:
    answer = WhatIfEngine(line(0)).run(state(0), WhatIfRequest.model_validate(
        {"horizon": {"type": "hours", "hours": 1}}), deadline=None)
    assert all(c.baseline.mu_mean_p10 is None and c.scenario.mu_mean_p90 is None for c in answer.curves)
    assert all(c.baseline.tor_mu_mean_p10 is None for c in answer.curves)
