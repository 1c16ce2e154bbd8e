"""Events of a demo day, the state of an uninterrupted run of them, and the journal's ids."""

import datetime as dt
import json
import sqlite3
from functools import cache
from pathlib import Path

from schemas.loading import load_line
from services.core.handler import TwinHandler
from services.core.inputs import dispense_event, passage_event
from twin.controllers import controller_dispenses
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day


@cache
def events(n_passages: int) -> list[tuple[str, str, bytes]]:
    """(kind, event id, payload) of a demo day's first passages and their dispenses, in order."""
    line = LineModel(load_line("demo"))
    model = TwinModel(line)
    out = []
    for passage in passages_for_day(line, dt.date(2026, 12, 14))[:n_passages]:
        dispenses = controller_dispenses(model, passage)
        model.apply_passage(passage, dispenses)
        for d in dispenses:
            out.append(("dispense", d.event_id, dispense_event(d).model_dump_json().encode()))
        out.append(("passage", passage.event_id, passage_event(passage).model_dump_json().encode()))
    return out


def reference(items: list[tuple[str, str, bytes]]) -> TwinHandler:
    """A handler that took every event once, in order, with nothing in between."""
    handler = TwinHandler(TwinModel(LineModel(load_line("demo"))))
    for kind, _, payload in items:
        assert handler.handle_raw(kind, payload).accepted  # type: ignore[arg-type]
    return handler


def journaled_ids(state_dir: Path) -> list[str]:
    """Event ids in the journal, by position."""
    db = sqlite3.connect(f"file:{state_dir / 'journal.sqlite3'}?mode=ro", uri=True)
    try:
        rows = db.execute("SELECT payload FROM events WHERE kind != 'command' ORDER BY pos")
        return [json.loads(bytes(r[0]))["event_id"] for r in rows]
    finally:
        db.close()
