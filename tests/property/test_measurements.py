"""Properties of field readings: schema round trips, and predictions that do not depend on dx."""

import json
from functools import cache

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.measurements import FrictionReading
from services.core.inputs import parse_event
from services.log.channels import channel_problem, input_channel
from tests.twin.test_observation import friction, inspection, line, model_with
from twin.line_model import LineModel
from twin.observation import predict

finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def readings(draw: st.DrawFn) -> FrictionReading:
    place: dict[str, float] = {}
    if draw(st.booleans()):
        place["chainage_m"] = draw(st.floats(0.0, 1000.0))
    else:
        a = draw(st.floats(0.0, 999.0))
        place |= {"from_m": a, "to_m": draw(st.floats(a + 1e-3, 1000.0))}
    return friction(
        event_id=draw(st.from_regex(r"[A-Za-z0-9_.:/@+-]{1,40}", fullmatch=True)),
        time_ns=draw(st.integers(0, 2**62)), rail=draw(st.sampled_from(["left", "right"])),
        interface=draw(st.sampled_from(["gauge_face", "top_of_rail"])),
        mu=draw(st.floats(1e-6, 1.5)), sigma=draw(st.floats(1e-6, 1.0)),
        instrument=draw(st.sampled_from(["hand_tribometer", "onboard_estimate", "pendulum"])),
        **place,
    )


@settings(max_examples=60, deadline=None)
@given(readings())
def test_a_reading_round_trips_through_the_bus_and_the_log(reading: FrictionReading) -> None:
    payload = reading.model_dump_json().encode()
    assert parse_event("measurement", payload) == reading
    channel = input_channel("measurement", "lubtwin/demo/events/measurement")
    assert channel_problem(channel, payload) is None
    assert parse_event("measurement", json.dumps(json.loads(payload)).encode()) == reading


@cache
def lines() -> dict[float, LineModel]:
    return {dx: line(dx) for dx in (0.5, 1.0, 2.0)}


@settings(max_examples=40, deadline=None)
@given(
    start=st.floats(0.0, 990.0), width=st.floats(0.01, 300.0),
    # no subnormal densities (below 2.2e-308 mg/m, nothing physical): they keep too few bits
    # for density * dx / dx to come back to 1e-12 (Hypothesis found 2.2e-309)
    density=st.floats(0.0, 40.0, allow_subnormal=False), film=st.booleans(),
)
def test_span_predictions_on_a_uniform_rail_do_not_depend_on_dx(
    start: float, width: float, density: float, film: bool,
) -> None:
    """A uniform ``density`` mg/m: the same prediction at dx 0.5, 1 and 2 m, any span."""
    end = min(1000.0, start + width)
    got = []
    for dx, line_model in lines().items():
        model = model_with(line_model, np.full(int(round(1000.0 / dx)), density * dx))
        make = inspection if film else friction
        got.append(predict(model, make(from_m=start, to_m=end)))
    assert np.allclose(got, got[0], rtol=1e-12, atol=0.0)
