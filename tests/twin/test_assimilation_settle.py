"""A reading meets the members as of its time: aged and washed first, as the twin is.

``assimilate`` settles the track (twin and members) to the reading's time. The members'
settling is queued work (``Ensemble.flush``): their prediction must be made after it. The
expected value is independent: a restored copy of the model settled and flushed by hand,
its members' predictions of the reading.
"""

from tests.twin.test_ensemble import NS, T0, drive, line, reading
from twin.assimilation import assimilate, member_predictions
from twin.model import TwinModel


def test_the_members_predict_a_late_reading_from_their_aged_state() -> None:
    model = TwinModel(line(16, ageing=True))  # ageing time constant 24 h
    drive(model, 0, 20)
    late = reading(0.3, time_ns=T0 + 20 * 600 * NS + 12 * 3600 * NS)  # 12 h after the traffic
    probe = TwinModel.restore(model.line, model.snapshot())
    probe.settle("T1", late.time_ns)
    assert probe.ensemble is not None
    expected = member_predictions(probe, late, probe.ensemble.rail_mg[("T1", "right")])
    analysis = assimilate(model, late)
    assert analysis is not None
    assert analysis.prior_mean == float(expected.mean())
