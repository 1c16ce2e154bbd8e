"""The fleet's wheels as state (issue 11 item 2): a train brings its wheels' lubricant back.

Expected values come from the kernel oracle (``tests.naive``) fed by hand, the decay from
``math.exp`` and the wheel mapping from the convention of docs/model.md written out here
(rows, sides), never from the model's own functions.
"""

import io
import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from tests.naive import naive_transport
from tests.twin._helpers import flange_demo_line as demo_line  # T1-C4-1 a flange greaser
from tests.twin.test_climate import flange_line_with
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import LOST_CARRIED_OFF, LOST_EXPIRED, TwinError, TwinModel, TwinSnapshot

NS = 1_000_000_000
TAU_S = 12 * 3600.0  # the default off-line time constant (schemas.parameters.WheelParameters)


def run(train: str, track: str, t_s: float, direction: str = "forward", n: int = 0) -> Passage:
    entry = int(t_s * NS)
    return Passage(
        f"p-{train}-{track}-{n}", track, "metro_3car", train, entry, entry + 400 * NS, direction  # type: ignore[arg-type]
    )


def wheel_shot(train: str, t_s: float, grams: float = 4.0) -> Dispense:
    return Dispense(f"d-{train}-{t_s}", "T1-C4-1", int(t_s * NS), grams, "wheels", train_id=train)


def greased(line: LineModel) -> TwinModel:
    """A model whose rails hold grease at the ends of the last curves flanged on each rail
    of T1 (C20 left, C22 right), so the wheels carry some off the track's end."""
    snapshot = TwinModel(line).snapshot()
    snapshot.rail_mg[("T1", "right")][5480:5500] = 200.0
    snapshot.rail_mg[("T1", "left")][4880:4900] = 200.0
    return TwinModel.restore(line, snapshot)


def exits(model: TwinModel, passage: Passage, dispenses: list[Dispense]) -> dict[str, np.ndarray]:
    result = model.apply_passage(passage, dispenses)
    return {rail: np.array(r.wheel_exit) for rail, r in result.rails.items()}


def test_a_trains_second_passage_starts_with_what_its_first_left_decayed() -> None:
    line = flange_line_with()  # the demo line without its rail losses: the oracle has the wheels only
    model = greased(line)
    first = exits(model, run("A", "T1", 0.0), [wheel_shot("A", 100.0)])
    assert sum(a.sum() for a in first.values()) > 100.0  # grease left T1 on the wheels
    gap_s = 3000.0 - 400.0  # entry of the second minus exit of the first
    share = math.exp(-gap_s / TAU_S)
    second = run("A", "T1", 3000.0, n=1)
    contact = model.passage_contact(second)
    rails_before = {rail: model.rail_mg("T1", rail).copy() for rail in ("left", "right")}
    result = model.apply_passage(second, [])
    p = line.params.transport
    for rail, rail_result in result.rails.items():
        rc = contact.rails[rail]
        oracle = naive_transport(
            rails_before[rail].tolist(), rc.q_max_j.tolist(), mu_lub=p.mu_lub, mu_dry=p.mu_dry,
            c_per_mg=p.c_per_mg, k_consume=p.k_consume_mg_per_j, s_wheel=p.s_wheel,
            dx_m=line.dx_m, area_mm2=rc.area_mm2.tolist(),
            wheel_mg_in=(first[rail] * share).tolist(),  # same track, same direction: same rows
        )
        scale = max(1.0, float(rails_before[rail].sum() + first[rail].sum()))
        np.testing.assert_allclose(model.rail_mg("T1", rail), oracle.rail_mg, rtol=1e-9,
                                   atol=1e-9 * scale)
        np.testing.assert_allclose(rail_result.wheel_exit, oracle.wheel_exit_mg, rtol=1e-9,
                                   atol=1e-9 * scale)
        np.testing.assert_allclose(rail_result.consumed_mg, oracle.consumed_mg, rtol=1e-9,
                                   atol=1e-9 * scale)
        assert math.isclose(rail_result.wheel_in_mg, first[rail].sum() * share, rel_tol=1e-12)
    expired = sum(a.sum() for a in first.values()) * (1.0 - share)
    assert math.isclose(model.ledgers["T1"].lost_mg[LOST_EXPIRED], expired, rel_tol=1e-9)


def test_on_the_reverse_track_run_back_the_same_wheels_meet_the_other_rail() -> None:
    """T1 forward then T2 (reverse_of T1) in reverse: the same axles lead, sides swap.

    Row k of both runs is the same physical wheelset (T1 forward: car 0 first; T2 reverse:
    the model's last car, which on T2 is physical car 0, first), and T2's left rail meets the
    wheels that ran on T1's right rail.
    """
    model = greased(demo_line())
    first = exits(model, run("A", "T1", 0.0), [wheel_shot("A", 100.0)])
    back = run("A", "T2", 1000.0, direction="reverse", n=1)
    share = math.exp(-(1000.0 - 400.0) / TAU_S)
    result = model.apply_passage(back, [])
    for rail, other in (("left", "right"), ("right", "left")):
        assert math.isclose(result.rails[rail].wheel_in_mg, first[other].sum() * share,
                            rel_tol=1e-12)
    assert result.rails["left"].wheel_in_mg > 0.0 and result.rails["right"].wheel_in_mg > 0.0


def test_on_the_reverse_track_run_forward_the_other_axles_lead_with_clean_wheels() -> None:
    model = greased(demo_line())
    exits(model, run("A", "T1", 0.0), [wheel_shot("A", 100.0)])
    result = model.apply_passage(run("A", "T2", 1000.0, n=1), [])  # shuttle: B ends lead
    assert all(r.wheel_in_mg == 0.0 for r in result.rails.values())
    result = model.apply_passage(run("A", "T1", 2000.0, n=2), [])  # A ends lead again
    assert all(r.wheel_in_mg > 0.0 for r in result.rails.values())


def test_an_unseen_train_starts_clean_as_with_memory_off() -> None:
    line = demo_line()
    off = LineModel(line.config.model_copy(update={"parameters": line.config.parameters.model_copy(
        update={"wheels": line.params.wheels.model_copy(update={"memory": False})}
    )}))
    with_memory, without = greased(line), greased(off)
    for model in (with_memory, without):
        model.apply_passage(run("A", "T1", 0.0), [wheel_shot("A", 100.0)])
    a = with_memory.apply_passage(run("B", "T1", 600.0, n=1), [])
    b = without.apply_passage(run("B", "T1", 600.0, n=1), [])
    for rail in ("left", "right"):
        assert a.rails[rail].wheel_in_mg == 0.0
        assert np.array_equal(with_memory.rail_mg("T1", rail), without.rail_mg("T1", rail))
    # memory off: what the wheels carry off is lost from the line
    carried = sum(r.wheel_exit_mg for r in b.rails.values())
    assert carried > 0.0
    assert without.lost_mg()[LOST_CARRIED_OFF] > carried
    assert LOST_CARRIED_OFF not in with_memory.lost_mg()


def test_off_line_decay_and_forgetting_book_what_is_lost() -> None:
    model = greased(demo_line())
    first = exits(model, run("A", "T1", 0.0), [wheel_shot("A", 100.0)])
    held = sum(a.sum() for a in first.values())
    exit_ns = 400 * NS
    on, pending = model.on_wheels_mg(exit_ns + int(TAU_S * NS))
    assert math.isclose(on, held * math.exp(-1.0), rel_tol=1e-12)
    assert math.isclose(on + pending, held, rel_tol=1e-12)
    model.forget_trains_before(exit_ns)  # not before its exit: kept
    assert "A" in model.wheels
    model.forget_trains_before(exit_ns + 1)
    assert "A" not in model.wheels
    assert math.isclose(model.lost_mg()[LOST_EXPIRED], held, rel_tol=1e-12)
    assert model.wheel_forget_after_ns() == int(20 * TAU_S * NS)
    # a train whose passage exits before the last cutoff (a late one) is still forgotten
    exits(model, run("B", "T1", -1000.0, n=1), [])
    model.forget_trains_before(exit_ns + 1)
    assert "B" not in model.wheels


def test_snapshot_round_trip_keeps_the_wheels_and_refuses_an_unknown_format() -> None:
    line = demo_line()
    model = greased(line)
    exits(model, run("A", "T1", 0.0), [wheel_shot("A", 100.0)])
    data = model.snapshot().to_bytes()
    restored = TwinModel.restore(line, TwinSnapshot.from_bytes(data))
    assert restored.snapshot().to_bytes() == data
    a = model.apply_passage(run("A", "T1", 3000.0, n=1), [])
    b = restored.apply_passage(run("A", "T1", 3000.0, n=1), [])
    for rail in ("left", "right"):
        assert a.rails[rail].wheel_in_mg > 0.0
        assert np.array_equal(a.rails[rail].wheel_exit, b.rails[rail].wheel_exit)
    tampered = rewrite_meta(data, lambda meta: {**meta, "format": 8})
    with pytest.raises(TwinError, match="format 8, expected format 7"):
        TwinSnapshot.from_bytes(tampered)


def rewrite_meta(data: bytes, change: Callable[[dict[str, Any]], dict[str, Any]]) -> bytes:
    """The snapshot ``data`` with its JSON header changed by ``change``."""
    with np.load(io.BytesIO(data)) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = change(json.loads(arrays["meta"].tobytes().decode()))
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def test_a_format_1_snapshot_is_migrated_with_clean_wheels_and_an_opening_ledger() -> None:
    line = demo_line()
    model = greased(line)
    exits(model, run("A", "T1", 0.0), [wheel_shot("A", 100.0)])
    new = ("format", "wheels", "ledgers", "passage_order", "wheels_forgotten_mg")
    data = rewrite_meta(
        model.snapshot().to_bytes(), lambda meta: {k: v for k, v in meta.items() if k not in new}
    )
    old = TwinSnapshot.from_bytes(data)
    assert old.wheels == {}
    t1 = sum(float(model.rail_mg("T1", r).sum()) for r in ("left", "right"))
    assert old.ledgers["T1"].opening_mg == t1 and old.ledgers["T1"].dispensed_mg == 0.0
