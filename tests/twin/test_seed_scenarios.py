"""The seed's qualitative results on the seed-000 line, with the model and its controllers.

Seed 000: with every passage lubricated the lubricated length grows passage by passage;
once dosing stops the lubricant on the rail only decreases; at the application point the
first wheel carries the dose plus what it brought (its Figure 5), then an exponential decrease.
"""

import numpy as np
import pytest

from schemas.line import LineConfig
from twin.controllers import controller_dispenses
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import PassageResult, TwinModel

FIRST = "T1-C1-1"  # the first lubrication point: 650 m, left rail (seed 000, Figures 5-7)
SECOND = "T1-C1-2"  # 1150 m, inside the same curve


def passage(number: int) -> Passage:
    return Passage(
        event_id=f"p{number}", track="T1", consist="emu_4car", train_id=f"train{number}",
        entry_time_ns=number * 900_000_000_000, exit_time_ns=number * 900_000_000_000 + 1,
    )


def lubricated_length_m(model: TwinModel, lubricator: str) -> float:
    """Metres of the lubricator's zone where the published field is below the midpoint."""
    line = model.line
    (zone,) = [z for z in line.zones[("T1", "left")] if z.lubricator == lubricator]
    mu = model.mu_field("T1", "left")[zone.first_segment : zone.end_segment]
    return float(np.count_nonzero(mu < line.params.transport.mu_mid) * line.dx_m)


@pytest.fixture(scope="module")
def low_consumption_line(seed_config: LineConfig) -> LineModel:
    transport = seed_config.parameters.transport.model_copy(update={"k_consume_mg_per_j": 1e-5})
    parameters = seed_config.parameters.model_copy(update={"transport": transport})
    return LineModel(seed_config.model_copy(update={"parameters": parameters}))


def test_zones_of_the_seed_line(seed_line: LineModel) -> None:
    zones = seed_line.zones[("T1", "left")]
    assert [(z.lubricator, z.first_segment, z.end_segment) for z in zones] == [
        (FIRST, 650, 1150), (SECOND, 1150, 5000),
    ]


def test_lubricated_length_grows_with_every_lubricated_passage(
    low_consumption_line: LineModel,
) -> None:
    model = TwinModel(low_consumption_line)
    lengths = []
    for number in range(5):
        p = passage(number)
        dispenses = controller_dispenses(model, p)
        assert FIRST in {d.lubricator for d in dispenses}  # every passage is lubricated
        model.apply_passage(p, dispenses)
        lengths.append(lubricated_length_m(model, FIRST))
    assert lengths[0] > 0.0
    assert all(b >= a for a, b in zip(lengths, lengths[1:], strict=False)), lengths
    assert lengths[-1] > lengths[0], lengths
    assert lengths[-1] < 500.0  # still inside the zone: the growth is real, not saturation


def test_rail_lubricant_only_decreases_once_dosing_stops(seed_line: LineModel) -> None:
    model = TwinModel(seed_line)
    first = passage(0)
    model.apply_passage(first, controller_dispenses(model, first))
    totals = [model.total_on_rails_mg()]
    for number in range(1, 5):
        result = model.apply_passage(passage(number), [])  # dry passages
        assert all(r.dosed_mg == 0.0 for r in result.rails.values())
        totals.append(model.total_on_rails_mg())
        # what left the rails was consumed or carried off the track, nothing else
        out = sum(r.consumed_mg.sum() + r.wheel_exit_mg for r in result.rails.values())
        assert totals[-2] - totals[-1] == pytest.approx(out, rel=1e-9)
    assert totals[0] > 0.0
    assert all(b < a for a, b in zip(totals, totals[1:], strict=False)), totals
    # (the grease is still spread downstream by the dry passages: the lubricated length may
    # grow meanwhile; only the amount falls)


def _first_wheel(result: PassageResult) -> np.ndarray:
    left = result.rails["left"]
    assert left.recorded_wheels[0] == 0  # the front flange-contact wheel
    return left.records_wheel_mg[0]


def test_first_wheel_carries_dose_plus_what_it_brought(seed_line: LineModel) -> None:
    """Seed 000, Figure 5: at the application point the wheel holds dose + carried lubricant."""
    model = TwinModel(seed_line)
    dose_mg = 5000.0  # 5 g per flange-contact wheel
    first_segment = seed_line.lubricator_segment(seed_line.lubricators[FIRST])
    second_segment = seed_line.lubricator_segment(seed_line.lubricators[SECOND])

    # passage 1 on clean rail: nothing carried into the first point, so exactly the dose
    p = passage(0)
    result = model.apply_passage(p, controller_dispenses(model, p))
    wheel = _first_wheel(result)
    assert np.all(wheel[:first_segment] == 0.0)
    assert wheel[first_segment] == dose_mg
    # then the seed's exponential decrease once the flange touches the rail
    in_contact = np.flatnonzero(~np.isnan(result.rails["left"].records_mu[0]))
    start = int(in_contact[in_contact > first_segment][0])
    assert np.all(np.diff(wheel[start : start + 40]) <= 0.0)
    assert 0.74 < wheel[start + 1] / wheel[start] <= 0.75  # s_wheel, less a little consumption
    assert 0.74**2 < wheel[start + 2] / wheel[start] <= 0.75**2
    assert wheel[start + 40] < 0.01 * dose_mg

    # passage 2 from the same state, with and without the second point's dose: the only
    # difference at the second point is the dose, added to what the wheel brought
    snap = model.snapshot()
    # grease on the rail just upstream of the second point (left by earlier trains): the
    # first wheel picks some up and brings it to the second point
    snap.rail_mg[("T1", "left")][second_segment - 50 : second_segment] += 20.0
    p = passage(1)
    dispenses = controller_dispenses(model, p)
    with_dose = TwinModel.restore(seed_line, snap).apply_passage(p, dispenses)
    without: list[Dispense] = [d for d in dispenses if d.lubricator != SECOND]
    without_dose = TwinModel.restore(seed_line, snap).apply_passage(p, without)
    a, b = _first_wheel(with_dose), _first_wheel(without_dose)
    assert np.array_equal(a[:second_segment], b[:second_segment])
    carried = b[second_segment]
    assert carried > 1.0  # it picked up grease on the way
    assert a[second_segment] == carried + dose_mg
    # and at the first point: the dose plus what it brought from the tangent before (nothing)
    assert a[first_segment] == dose_mg + a[first_segment - 1]
