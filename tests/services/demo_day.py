"""The demo line and the first passages of a demo day with their controller dispenses."""

import datetime as dt
from functools import cache

from schemas.loading import load_line
from services.core.inputs import dispense_event, passage_event
from twin.controllers import apply_with_controllers
from twin.ensemble import with_members
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day

DEMO_DAY = dt.date(2026, 12, 14)


@cache
def demo_line() -> LineModel:
    return LineModel(load_line("demo"))


@cache
def daemon_line() -> LineModel:
    """The demo line as a daemon runs it: with its default assimilation ensemble (none by default,
    ``twin.ensemble.with_members``), so a reference handler's state equals the daemon's."""
    return LineModel(with_members(load_line("demo"), None))


@cache
def controlled_day(n: int) -> tuple[list[tuple[Passage, list[Dispense]]], TwinModel]:
    """The first n passages of a demo day with their dispenses, and the model after them."""
    model = TwinModel(demo_line())
    groups = apply_with_controllers(model, passages_for_day(demo_line(), DEMO_DAY)[:n])
    return groups, model


@cache
def event_stream(n: int) -> list[tuple[str, str, bytes]]:
    """(kind, event id, payload) of the first n passages and their dispenses, as sent in order."""
    groups, _ = controlled_day(n)
    out = []
    for passage, dispenses in groups:
        for d in dispenses:
            out.append(("dispense", d.event_id, dispense_event(d).model_dump_json().encode()))
        out.append(("passage", passage.event_id, passage_event(passage).model_dump_json().encode()))
    return out
