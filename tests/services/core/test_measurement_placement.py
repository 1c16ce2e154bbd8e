"""A reading placed in the past: the fast path (nothing after it re-applied) equals the full one."""

from services.core.handler import HandlerSettings, TwinHandler
from tests.services.core.test_measurements import LINE, feed, reading, stream
from twin.model import TwinModel


def test_the_fast_placement_gives_the_residuals_and_state_of_a_full_roll_back() -> None:
    inputs, at = stream()
    readings = [("measurement", reading(at - k * 60 * 10**9, 50.0 + 37.0 * k, event_id=f"r{k}"))
                for k in range(10)]
    runs = []
    for full in (False, True):
        h = TwinHandler(TwinModel(LINE), HandlerSettings(reorder_window_s=7200.0))
        h.timeline.readings_change_state = full  # True: placed like a passage
        feed(h, [*inputs, *readings])
        runs.append(h)
    fast, full = runs
    assert fast.residuals.residuals.keys() == full.residuals.residuals.keys()
    for key, residual in fast.residuals.residuals.items():
        assert residual.predicted == full.residuals.residuals[key].predicted, key
    assert fast.model.snapshot().to_bytes() == full.model.snapshot().to_bytes()
