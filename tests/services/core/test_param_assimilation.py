"""Readings update the members' parameters too, through the one handler (issue 13 item 4).

The identifiability test makes synthetic readings from a twin of another consumption factor
on the bundled demo day and checks that the handler's estimate moves towards it and covers it
with its stated std, and that the members' median mu field comes closer to the truth than
with the state update alone. The parameters are part of each track's state: late arrivals
give the bits of in-order arrival (the roll-back restores them and re-applies the readings),
two runs and a recovery from a snapshot give the same bytes, and the summary publishes them.
"""

from typing import Any

import numpy as np

from schemas.line import LineConfig
from schemas.summary import SummaryMessage
from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.core.state_codec import restore_handler
from services.core.summaries import line_summary, track_summary
from tests.services.core.test_assimilation import (
    LINE,
    OPEN,
    handler,
    reading,
    readings_between,
    rms_to,
    same_state,
    stream,
)
from tests.services.core.test_weather import event_time, feed
from tests.services.demo_day import controlled_day
from tests.twin.test_climate import line_with
from twin.geometry import RAILS
from twin.kernel import KernelParameters
from twin.line_model import LineModel
from twin.model import TwinModel

K_TRUE = 0.006  # mg/J, twice the configured 0.003
STATE_ONLY = line_with(ensemble={"members": 16, "parameter_gain": 0.0})


def same_parameters(a: TwinModel, b: TwinModel) -> None:
    assert a.ensemble is not None and b.ensemble is not None
    for track in a.line.geometry:
        assert a.ensemble.track_normals[track].tobytes() == b.ensemble.track_normals[track].tobytes()


def moved(h: TwinHandler) -> bool:
    assert h.model.ensemble is not None
    return any(
        not np.array_equal(z, h.model.ensemble.normals) for z in h.model.ensemble.track_normals.values()
    )


def p50_rms(truth: TwinModel, model: TwinModel) -> float:
    assert model.ensemble is not None
    errors = [
        model.ensemble.spread(t, r)[1] - truth.mu_field(t, r) for t in truth.line.geometry for r in RAILS
    ]
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))


def synthetic_day(truth_line: LineModel, passages: int) -> tuple[TwinModel, list[tuple[str, bytes]]]:
    """The demo day's first passages on a truth twin, readings on every curve every 3rd one."""
    groups, _ = controlled_day(passages)
    truth = TwinModel(truth_line)
    rng = np.random.default_rng(13)
    events: list[tuple[str, bytes]] = []
    n = 0
    for k, (passage, dispenses) in enumerate(groups):
        truth.apply_passage(passage, dispenses)
        events += [("dispense", dispense_event(d).model_dump_json().encode()) for d in dispenses]
        events.append(("passage", passage_event(passage).model_dump_json().encode()))
        if k % 3 != 2:
            continue
        geometry = truth_line.geometry[passage.track]
        for curve in geometry.curves:
            for rail in RAILS:
                x = float(rng.uniform(curve.start_m, curve.end_m))
                mu = float(truth.mu_field(passage.track, rail)[geometry.segment_of(x)])
                noisy = min(1.0, max(0.01, mu + float(rng.normal(0.0, 0.02))))
                n += 1
                events.append(reading(f"r{n}", passage.exit_time_ns + 1, x, noisy,
                                      track=passage.track, rail=rail))
    return truth, events


def test_the_estimate_moves_to_a_truth_of_another_consumption_and_covers_it() -> None:
    """Truth: k_consume 0.006 mg/J (config 0.003); 120 passages, 1760 readings, sigma 0.02.

    Quoted (16 members, gain 0.2): per track the estimate before and after with its std,
    and the RMS of mu against the truth: open loop, then the published deterministic field
    and the members' median, each with the state update alone and with the parameters too.
    """
    truth, events = synthetic_day(line_with(transport={"k_consume_mg_per_j": K_TRUE}), 120)
    learning, state_only, open_loop = handler(), handler(STATE_ONLY), handler(OPEN)
    assert learning.model.ensemble is not None
    before = {t: learning.model.ensemble.parameter_estimate(t) for t in ("T1", "T2")}
    feed(learning, events)
    feed(state_only, events)
    feed(open_loop, events)
    for track in ("T1", "T2"):
        k0 = before[track]["k_consume_mg_per_j"]
        k1 = learning.model.ensemble.parameter_estimate(track)["k_consume_mg_per_j"]
        print(f"{track} k_consume before {k0.value:.5f} +- {k0.std:.5f}, "
              f"after {k1.value:.5f} +- {k1.std:.5f} mg/J (truth {K_TRUE})")
        assert abs(k1.value - K_TRUE) < 0.6 * abs(k0.value - K_TRUE)  # moved towards it
        assert abs(k1.value - K_TRUE) <= 2.0 * k1.std  # and its std covers it
        assert k1.low < K_TRUE < k1.high
    line_k = learning.model.ensemble.line_estimate()["k_consume_mg_per_j"]
    print(f"line k_consume {line_k.value:.5f} +- {line_k.std:.5f}")
    assert abs(line_k.value - K_TRUE) <= 2.0 * line_k.std
    rms_open = rms_to(truth, open_loop.model)
    det_state, det_both = rms_to(truth, state_only.model), rms_to(truth, learning.model)
    p50_state, p50_both = p50_rms(truth, state_only.model), p50_rms(truth, learning.model)
    print(f"RMS mu: open loop {rms_open:.4f}; published (deterministic) field: state update "
          f"alone {det_state:.4f}, with parameters {det_both:.4f}; members' median {p50_state:.4f} "
          f"/ {p50_both:.4f}")
    assert det_both < 0.95 * det_state < rms_open  # the corrected parameters help the field
    assert p50_both < p50_state < rms_open
    for track in ("T1", "T2"):  # the deterministic twin runs at the track's corrected values
        corrected = learning.model.ensemble.corrected_transport(track).k_consume_mg_per_j
        assert abs(corrected - K_TRUE) < abs(0.003 - K_TRUE)


def test_late_arrivals_give_the_parameters_of_in_order_arrival() -> None:
    inputs = stream()
    readings = readings_between(inputs)
    in_order = sorted([*inputs, *readings], key=lambda item: event_time(item[1]))
    a, b, c = handler(), handler(), handler()
    feed(a, in_order)
    assert moved(a)
    feed(b, [*inputs, *readings])  # every reading after the passages later than it
    first_reading_at = event_time(readings[0][1])
    late = max(
        i for i, (k, p) in enumerate(in_order)
        if k == "passage" and b'"T1"' in p and event_time(p) < first_reading_at
    )
    held = in_order[late]
    rest = [x for i, x in enumerate(in_order) if i != late]
    cut = rest.index(readings[0]) + 1
    feed(c, rest[:cut])
    out = c.handle_raw(*held)  # late: the track is rolled back, the reading re-applied
    assert out.accepted
    feed(c, rest[cut:])
    for other in (b, c):
        same_parameters(a.model, other.model)
        same_state(a.model, other.model)
    for h in (a, b, c):  # each deterministic track runs at its members' current correction
        assert h.model.ensemble is not None
        for track in h.model.line.geometry:
            corrected = h.model.ensemble.corrected_transport(track)
            assert h.model.kernel_params(track) == KernelParameters.from_params(
                corrected, LINE.dx_m, LINE.params.weather.wet_mu_dry
            )
    assert a.model.kernel_params("T1").k_consume_mg_per_j != LINE.params.transport.k_consume_mg_per_j


def test_two_runs_and_a_recovery_give_the_same_bytes_with_parameters_moved() -> None:
    inputs = stream()
    readings = readings_between(inputs)
    events = [*inputs[:30], *readings, *inputs[30:]]
    a, b = handler(), handler()
    feed(a, events)
    feed(b, events)
    assert moved(a) and a.snapshot() == b.snapshot()
    half = handler()
    feed(half, events[:40])
    assert moved(half)
    settings = HandlerSettings(reorder_window_s=7200.0)
    restored = restore_handler(LINE, half.snapshot(), settings)
    same_parameters(half.model, restored.model)
    pre_normals = [
        (item.pre.member_normals, theirs.pre)
        for track, items in half.history.tracks.items()
        for item, theirs in zip(items, restored.history.tracks[track], strict=True)
        if item.pre is not None and theirs.pre is not None
    ]
    assert pre_normals and all(
        mine is not None and theirs.member_normals is not None
        and mine.tobytes() == theirs.member_normals.tobytes()
        for mine, theirs in pre_normals
    )
    feed(restored, events[40:])
    assert restored.snapshot() == a.snapshot()


def test_the_summary_publishes_the_estimate_and_a_fragment_that_loads() -> None:
    inputs = stream()
    h = handler()
    feed(h, [*inputs, *readings_between(inputs)])
    summary = line_summary(h, {t: track_summary(h, t) for t in h.model.line.geometry})
    report = SummaryMessage.model_validate(summary).parameters
    assert report is not None and report.members == 16
    assert report.updated == ["k_consume_mg_per_j", "s_wheel"]
    assert h.model.ensemble is not None
    t1 = h.model.ensemble.parameter_estimate("T1")["k_consume_mg_per_j"]
    assert report.tracks["T1"]["k_consume_mg_per_j"].value == t1.value
    assert report.tracks["T1"]["k_consume_mg_per_j"].prior == 0.003
    fragment: dict[str, Any] = report.fragment
    raw = LINE.config.model_dump()
    raw["parameters"]["transport"].update(fragment["parameters"]["transport"])
    pasted = LineConfig.model_validate(raw)
    assert pasted.parameters.transport.k_consume_mg_per_j == report.line["k_consume_mg_per_j"].value
    off = handler(OPEN)
    assert "parameters" not in line_summary(off, {})
