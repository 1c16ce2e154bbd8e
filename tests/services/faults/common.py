"""The state of an uninterrupted run of a stream of events, and the journal's ids."""

import json
import sqlite3
from pathlib import Path

from services.core.handler import TwinHandler
from tests.services.demo_day import daemon_line
from twin.model import TwinModel


def reference(items: list[tuple[str, str, bytes]]) -> TwinHandler:
    """A handler that took every event once, in order, with nothing in between."""
    handler = TwinHandler(TwinModel(daemon_line()))  # the config as the daemon runs it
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
