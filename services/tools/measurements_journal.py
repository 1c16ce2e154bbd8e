"""A campaign's readings into a stopped daemon's journal, as the daemon would store them.

``lubtwin measurements import FILE --journal STATE_DIR``, for a twin that is not running (a
laptop copy of the state, a depot machine without the bus): the state directory's lock is
taken (``services.daemon.state_lock``: a running daemon holds it, and the import is then
refused), the line's state is loaded the way the daemon starts (newest valid snapshot and
the journal after it, ``services.daemon.startup.load_line_state``), and every reading is
checked as the daemon checks an input (``parse_event``, its event time against the wall
clock, ``TwinHandler.admit``). The accepted ones are appended to the journal in one
transaction, the same rows the daemon writes (line, kind ``measurement``, topic
``lubtwin/<line>/events/measurement``, the JSON payload): the daemon re-applies them on its
next start, in their event-time place. The residuals reported are those of that replay,
computed on the loaded state.

What differs from a live import: the day's MCAP log does not hold the readings (the daemon
logs what it receives), so ``lubtwin replay`` of that day file goes without them.
"""

import sqlite3
import time
from collections.abc import Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

from schemas.line import LineConfig
from schemas.measurements import Residual
from services.core.inputs import InputError, check_event_time, parse_event
from services.daemon.journal import Journal, JournalError
from services.daemon.settings import DaemonSettings
from services.daemon.startup import StartError, load_line_state
from services.daemon.state_dir import JOURNAL_NAME
from services.daemon.state_lock import StateDirLocked, StateLock
from services.tools.measurements_file import FileReading
from services.tools.measurements_publish import Outcome, PublishReport, Status
from twin.line_model import LineModel

OWNER = "lubtwin measurements import --journal"


class JournalImportError(RuntimeError):
    """The readings cannot be journaled; the message says why and what to do."""


@dataclass(frozen=True)
class JournalTarget:
    """The state directory and line a journal import writes to."""

    state_dir: Path
    line: str
    config: LineConfig


def journal_target(state_dir: Path, line: str | None) -> JournalTarget:
    """The line of ``state_dir`` (``line``, or the only one it holds) and its stored config."""
    path = Path(state_dir) / JOURNAL_NAME
    if not path.is_file():
        raise JournalImportError(f"{state_dir}: no {JOURNAL_NAME} here; expected a daemon's "
                                 "--state-dir (start the daemon once to create it)")
    with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
        stored = dict(db.execute("SELECT line, config_json FROM lines").fetchall())
    if not stored:
        raise JournalImportError(f"{state_dir}: the journal holds no line yet")
    if line is None:
        if len(stored) > 1:
            raise JournalImportError(f"{state_dir} holds lines {', '.join(sorted(stored))}: "
                                     "give --line")
        line = next(iter(stored))
    if line not in stored:
        raise JournalImportError(f"{state_dir} holds no line {line!r}; expected one of "
                                 f"{', '.join(sorted(stored))}")
    return JournalTarget(Path(state_dir), line, LineConfig.model_validate_json(stored[line]))


def journal_readings(
    target: JournalTarget, readings: Sequence[FileReading], settings: DaemonSettings | None = None,
) -> PublishReport:
    """Check and append the readings (module docs); the report, as an import onto the bus's."""
    daemon = settings or DaemonSettings(state_dir=target.state_dir)
    try:
        lock = StateLock.acquire(target.state_dir, owner=OWNER)
    except StateDirLocked as exc:
        raise JournalImportError(f"{exc}; stop the daemon first, or import onto the bus "
                                 "(--publish) while it runs") from None
    try:
        journal = Journal(target.state_dir / JOURNAL_NAME)
        try:
            return _append(journal, target, readings, daemon)
        except (JournalError, StartError) as exc:
            raise JournalImportError(str(exc)) from None
        finally:
            journal.close()
    finally:
        lock.release()


def _append(
    journal: Journal, target: JournalTarget, readings: Sequence[FileReading], settings: DaemonSettings,
) -> PublishReport:
    line = LineModel(target.config.model_copy(update={"id": target.line}))
    handler = load_line_state(journal, settings, line).handler
    topic = f"lubtwin/{target.line}/events/measurement"
    future = None if settings.max_future_skew_s is None else int(settings.max_future_skew_s * 1e9)
    past = None if settings.max_past_age_s is None else int(settings.max_past_age_s * 1e9)
    report = PublishReport(target.line, [], [], verb="journaled",
                           destination=f"the journal of {target.state_dir}")
    oldest = handler.timeline.window_start_ns()
    late = [r.row for r in readings if r.event.time_ns < oldest]
    if late:
        rows = ", ".join(map(str, late[:10])) + (" ..." if len(late) > 10 else "")
        report.warnings.append(
            f"{len(late)} readings (rows {rows}) are older than the twin's roll-back window "
            f"({settings.reorder_window_s:g} s behind its newest event): it predicts them from "
            "its newest state, not from the state at their own time"
        )
    accepted = []
    verdicts: list[Outcome | None] = []
    for r in readings:
        payload = r.event.model_dump_json(exclude_none=True).encode()
        try:
            event = parse_event("measurement", payload)
            check_event_time(r.event.time_ns, time.time_ns(), future, past)
        except InputError as exc:
            verdicts.append(Outcome(r.row, r.event.event_id, "rejected", str(exc)))
            continue
        refused = handler.admit(event, topic=topic, payload=payload)
        if refused is not None:
            duplicate = not refused.errors
            reason = None if duplicate else refused.errors[0].reason
            status: Status = "duplicate" if duplicate else "rejected"
            verdicts.append(Outcome(r.row, r.event.event_id, status, reason, handler.seq))
            continue
        accepted.append((r, event, payload))
        verdicts.append(None)
    journal.append([(target.line, "measurement", topic, p) for _, _, p in accepted])
    applied = iter(accepted)
    for verdict in verdicts:
        if verdict is not None:
            report.outcomes.append(verdict)
            continue
        r, event, payload = next(applied)
        handler.handle(event, topic=topic, payload=payload)
        report.outcomes.append(Outcome(r.row, r.event.event_id, "applied", seq=handler.seq))
    kept: dict[str, Residual] = handler.residuals.residuals  # as re-computed by later readings
    report.residuals = sorted((kept[r.event.event_id] for r, _, _ in accepted
                               if r.event.event_id in kept), key=lambda x: x.event_id)
    return report
