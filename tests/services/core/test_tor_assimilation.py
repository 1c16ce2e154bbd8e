"""Top-of-rail readings through the one handler: they correct the members' top of rail and the twin's.

The top of rail's twin of ``test_assimilation.py``: in event time (a late passage before a
reading re-applies it, bit for bit as in-order arrival), two runs and a restored snapshot
give the same bytes, the gauge face does not move, the spread of adhesion mu is published.
The identifiability test makes synthetic top-of-rail readings from a twin of other
top-of-rail parameters and checks the assimilating run's adhesion field is closer to it.
"""

import io
import json
import zipfile
from typing import Any

import numpy as np

from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.core.state_codec import StateError, restore_handler
from tests.services.core.test_assimilation import (
    handler,
    reading,
    reading_slots,
    same_state,
    stream,
)
from tests.services.core.test_weather import event_time, feed
from tests.services.demo_day import controlled_day
from tests.twin.test_climate import line_with
from twin.geometry import RAILS
from twin.model import TwinModel

LINE = line_with(ensemble={"members": 16})
OPEN = line_with()


def tor_reading(event_id: str, at_ns: int, chainage_m: float, mu: float, **kw: Any) -> tuple[str, bytes]:
    """``reading`` of the gauge-face tests on the top of rail."""
    return reading(event_id, at_ns, chainage_m, mu, **{"interface": "top_of_rail", **kw})


def differing(h: TwinHandler, rail: str = "right") -> list[float]:
    """Chainages on T1 where the members' top of rail differs (a reading can tell them apart)."""
    assert h.model.ensemble is not None
    spread = np.ptp(h.model.ensemble.tor_mg[("T1", rail)], axis=0)
    segments = np.flatnonzero(spread > 0.0)
    return [(int(i) + 0.5) * LINE.dx_m for i in segments[:: max(1, len(segments) // 6)][:6]]


def tor_readings_between(inputs: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
    """Six top-of-rail readings timed between T1 passages, where the members differ."""
    slots, probe = reading_slots(inputs)
    places = differing(probe)
    assert places, "the unit's product should make the members differ somewhere"
    return [tor_reading(f"t{k}", t, places[k % len(places)], 0.42) for k, t in enumerate(slots)]


def same_tor(a: TwinModel, b: TwinModel) -> None:
    """Both the gauge face (``same_state``) and the top of rail, twin and members, bit for bit."""
    same_state(a, b)
    assert a.ensemble is not None and b.ensemble is not None
    for key in a.line.rails:
        assert a.tor_mg[key].tobytes() == b.tor_mg[key].tobytes(), key
        assert a.ensemble.tor_mg[key].tobytes() == b.ensemble.tor_mg[key].tobytes(), key
    assert a.tor_ledgers == b.tor_ledgers


def test_a_top_of_rail_reading_corrects_the_top_of_rail_and_its_spread_is_published() -> None:
    inputs = stream()
    readings = tor_readings_between(inputs)
    plain, corrected = handler(), handler()
    cut = next(i for i, (_, p) in enumerate(inputs) if event_time(p) > event_time(readings[0][1]))
    feed(plain, inputs[:cut])
    feed(corrected, inputs[:cut])
    out = corrected.handle_raw(*readings[0])
    assert out.accepted and [f.track for f in out.fields] == ["T1", "T1"]
    assert out.residuals[0].event_id == "t0" and out.residuals[0].interface == "top_of_rail"
    assert not np.array_equal(plain.model.tor_mg[("T1", "right")], corrected.model.tor_mg[("T1", "right")])
    assert corrected.model.tor_ledgers["T1"].lost_mg["assimilated"] != 0.0
    # the gauge face and its members do not move
    assert corrected.model.ensemble is not None and plain.model.ensemble is not None
    for key in LINE.rails:
        assert plain.model.rail_mg(*key).tobytes() == corrected.model.rail_mg(*key).tobytes()
        assert (plain.model.ensemble.rail_mg[key].tobytes()
                == corrected.model.ensemble.rail_mg[key].tobytes())
    assert "assimilated" not in corrected.model.ledgers["T1"].lost_mg
    # the spread of adhesion mu: numpy's quantiles of the members' adhesion fields, float32
    [left, right] = corrected.current_fields("T1")
    members = corrected.model.ensemble.tor_mu("T1", "right")
    assert right.adhesion_spread is not None and left.adhesion_spread is not None
    expected = np.quantile(members, (0.1, 0.5, 0.9), axis=0).astype(np.float32)
    assert np.array_equal(right.adhesion_spread, expected)
    assert right.mu_spread is not None and not np.array_equal(right.adhesion_spread, right.mu_spread)
    assert out.fields[1].adhesion_spread is None  # as the gauge face's: when asked for


def test_late_top_of_rail_readings_give_the_state_of_in_order_arrival() -> None:
    inputs = stream()
    readings = tor_readings_between(inputs)
    in_order = sorted([*inputs, *readings], key=lambda item: event_time(item[1]))
    a, b, c = handler(), handler(), handler()
    feed(a, in_order)
    assert a.model.tor_ledgers["T1"].lost_mg.get("assimilated", 0.0) != 0.0
    feed(b, [*inputs, *readings])  # every reading after the passages later than it
    first_reading_at = event_time(readings[0][1])
    late = max(
        i for i, (k, p) in enumerate(in_order)
        if k == "passage" and b'"T1"' in p and event_time(p) < first_reading_at
    )
    held = in_order[late]
    rest = [x for i, x in enumerate(in_order) if i != late]
    cut = rest.index(readings[0]) + 1
    feed(c, rest[:cut])  # up to the first reading, without the passage before it
    out = c.handle_raw(*held)  # late: the reading is re-applied after it (roll-back)
    assert out.accepted and "t0" in [r.event_id for r in out.residuals]
    feed(c, rest[cut:])
    same_tor(a.model, b.model)
    same_tor(a.model, c.model)


def test_two_runs_and_a_restored_snapshot_give_the_same_bytes() -> None:
    inputs = stream()
    readings = tor_readings_between(inputs)
    in_order = sorted([*inputs, *readings], key=lambda item: event_time(item[1]))
    a, b = handler(), handler()
    feed(a, in_order)
    feed(b, in_order)
    assert a.snapshot() == b.snapshot()
    half = len(in_order) // 2
    first = handler()
    feed(first, in_order[:half])
    again = restore_handler(LINE, first.snapshot(), HandlerSettings(reorder_window_s=7200.0))
    assert again.snapshot() == first.snapshot()
    kept = 0
    for track, items in first.history.tracks.items():  # the pre-states' members' top of rail
        for mine, theirs in zip(items, again.history.tracks[track], strict=True):
            if mine.pre is not None and mine.pre.tor_members:
                assert theirs.pre is not None and theirs.pre.tor_members is not None
                assert set(theirs.pre.tor_members) == set(mine.pre.tor_members)
                for rail, array in mine.pre.tor_members.items():
                    assert theirs.pre.tor_members[rail].tobytes() == array.tobytes()
                kept += 1
    assert kept > 0
    feed(first, in_order[half:])
    feed(again, in_order[half:])
    same_tor(a.model, again.model)
    assert again.snapshot() == a.snapshot() == first.snapshot()


def adhesion_rms(truth: TwinModel, model: TwinModel, first_m: float, end_m: float) -> float:
    lo, hi = int(first_m / truth.line.dx_m), int(end_m / truth.line.dx_m)
    errors = [model.adhesion_field("T1", r)[lo:hi] - truth.adhesion_field("T1", r)[lo:hi] for r in RAILS]
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))


def identifiability(n_passages: int = 60) -> tuple[int, float, float, float]:
    """(readings, RMS open loop, RMS assimilating, RMS of the members' p50) of adhesion mu.

    Truth: the top of rail with 3 times the consumption factor and a split s_wheel 0.3 (the
    demo's 0.12): the unit's product reaches other lengths. Readings sigma 0.02 every third
    passage at 4 random points per rail of 690..800 m on T1 (where the unit's product lies).
    """
    truth_line = line_with(top_of_rail={"k_consume_mg_per_j": 0.009, "s_wheel": 0.3})
    groups, _ = controlled_day(n_passages)
    truth = TwinModel(truth_line)
    rng = np.random.default_rng(61)
    events: list[tuple[str, bytes]] = []
    n = 0
    for k, (passage, dispenses) in enumerate(groups):
        truth.apply_passage(passage, dispenses)
        events += [("dispense", dispense_event(d).model_dump_json().encode()) for d in dispenses]
        events.append(("passage", passage_event(passage).model_dump_json().encode()))
        if k % 3 != 2 or passage.track != "T1":
            continue
        geometry = truth_line.geometry["T1"]
        for rail in RAILS:
            for x in rng.uniform(690.0, 800.0, 4):
                mu = float(truth.adhesion_field("T1", rail)[geometry.segment_of(float(x))])
                noisy = min(1.0, max(0.01, mu + float(rng.normal(0.0, 0.02))))
                n += 1
                events.append(tor_reading(f"t{n}", passage.exit_time_ns + 1, float(x), noisy,
                                          rail=rail))
    open_loop, assimilating = handler(OPEN), handler(LINE)
    feed(open_loop, events)
    feed(assimilating, events)
    before = adhesion_rms(truth, open_loop.model, 650.0, 900.0)
    after = adhesion_rms(truth, assimilating.model, 650.0, 900.0)
    ensemble = assimilating.model.ensemble
    assert ensemble is not None
    lo, hi = int(650.0 / LINE.dx_m), int(900.0 / LINE.dx_m)
    p50 = np.concatenate([
        np.quantile(ensemble.tor_mu("T1", r), 0.5, axis=0)[lo:hi]
        - truth.adhesion_field("T1", r)[lo:hi] for r in RAILS
    ])
    return n, before, after, float(np.sqrt(np.mean(p50**2)))


def test_top_of_rail_readings_bring_adhesion_closer_to_a_truth_of_other_parameters() -> None:
    n, before, after, p50 = identifiability()
    print(f"top-of-rail identifiability: {n} readings, RMS adhesion mu over T1 650..900 m: "
          f"open loop {before:.4f}, assimilated twin {after:.4f}, members' p50 {p50:.4f}")
    assert after < 0.8 * before


def test_open_loop_line_is_unchanged_by_top_of_rail_readings() -> None:
    """With the ensemble off a top-of-rail reading is a residual and changes nothing."""
    inputs = stream()
    plain, read = TwinHandler(TwinModel(OPEN)), TwinHandler(TwinModel(OPEN))
    feed(plain, inputs)
    feed(read, inputs)
    out = read.handle_raw(*tor_reading("t0", event_time(inputs[-1][1]) + 1, 730.0, 0.42))
    assert out.accepted and out.residuals
    for key in OPEN.rails:
        assert plain.model.tor_mg[key].tobytes() == read.model.tor_mg[key].tobytes()


def test_a_pre_state_block_past_its_track_is_refused() -> None:
    """A state whose members' top-of-rail block would lie past the track's end is not ours."""
    inputs = stream()
    h = handler()
    feed(h, inputs)
    data = h.snapshot()
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    meta = json.loads(np.load(io.BytesIO(members["meta.npy"])).tobytes().decode())
    text = json.dumps(meta)
    assert '"tor_members": {"left": ' in text
    n = LINE.geometry["T1"].n_segments
    start = text.index('"tor_members": {"left": ') + len('"tor_members": {"left": ')
    end = text.index(",", start)
    bad = text[:start] + str(n) + text[end:]
    buffer = io.BytesIO()
    np.save(buffer, np.frombuffer(bad.encode(), dtype=np.uint8))
    members["meta.npy"] = buffer.getvalue()
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as archive:
        for name, body in members.items():
            archive.writestr(name, body)
    try:
        restore_handler(LINE, out.getvalue())
    except StateError as exc:
        assert "does not fit a track" in str(exc)
    else:
        raise AssertionError("a block past the track's end was accepted")
