"""Workloads the benchmarks share: demo-line traffic with the dispenses of its settings."""

import datetime as dt

from schemas.loading import load_line
from services.core.inputs import dispense_event
from twin.controllers import apply_with_controllers
from twin.events import Passage
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day

DEMO_DAY = dt.date(2026, 12, 14)


def demo_traffic(n: int, start_day: dt.date = DEMO_DAY) -> list[tuple[Passage, list[bytes]]]:
    """n passages of consecutive demo days in order, each with its dispenses as bus payloads."""
    line = LineModel(load_line("demo"))
    model = TwinModel(line)
    out: list[tuple[Passage, list[bytes]]] = []
    day = start_day
    while len(out) < n:
        planned = passages_for_day(line, day)[: n - len(out)]
        for passage, dispenses in apply_with_controllers(model, planned):
            out.append((passage, [dispense_event(d).model_dump_json().encode() for d in dispenses]))
        day += dt.timedelta(days=1)
    return out
