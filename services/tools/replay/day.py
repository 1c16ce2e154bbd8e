"""Opening a day file for a replay and choosing what of it is replayed.

SPEC §5 "Replays and the live twin". A day file (``services.log``) carries the line
config and the twin state it started from; its inputs, in the order they were logged, are
what a replay feeds (offline, ``services.tools.replay.offline``, or onto the bus,
``services.tools.replay.bus``).

Selection (``Selection``): topics (key expressions, relative to ``lubtwin/<line>/`` or
whole) and an event-time window ``[start, end)``; times on the command line as
``parse_time`` reads them.
"""

import datetime as dt
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import zenoh
from pydantic import ValidationError

from schemas.line import LineConfig
from services.bus.keys import LineKeys
from services.core.handler import HandlerSettings, TwinHandler
from services.core.state_codec import StateError, restore_handler
from services.log.errors import McapLogError
from services.log.reader import DayLog, read_day
from services.log.records import InputRecord
from twin.line_model import LineModel
from twin.model import TwinModel

NS = 1_000_000_000


EVENT_KINDS = ("passage", "dispense", "weather", "measurement")


SETTLE_S = 0.3
"""Pause between declaring the replay's subscribers and its first publication (s)."""


class ReplayError(ValueError):
    """A replay that cannot run as asked; the message says what was wrong and what to do."""


def open_day(path: Path) -> DayLog:
    """``read_day`` with errors a user can act on."""
    path = Path(path)
    if not path.exists():
        raise ReplayError(f"no day file {path}")
    try:
        return read_day(path)
    except (McapLogError, OSError, ValueError) as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from None


def service_day_of(day: DayLog, config: LineConfig) -> dt.date:
    """The file's service day: from its metadata, else from its first input."""
    if "service_day" in day.metadata:
        return dt.date.fromisoformat(day.metadata["service_day"])
    first = next(iter(day.inputs()), None)
    time_ns = first.event_time_ns if first is not None else 0
    return dt.datetime.fromtimestamp(time_ns // NS, tz=config.traffic.zone).date()


def parse_time(text: str, day: dt.date, zone: dt.tzinfo) -> int:
    """A time given on the command line, as ns UTC.

    ``HH:MM[:SS]`` (local time on the file's service day), an ISO 8601 date-time (local
    time of the line when it has no offset) or integer nanoseconds since the epoch.
    """
    text = text.strip()
    if text.isdigit():
        return int(text)
    try:
        if len(text) <= 8 and ":" in text and "T" not in text:
            moment = dt.datetime.combine(day, dt.time.fromisoformat(text), tzinfo=zone)
        else:
            moment = dt.datetime.fromisoformat(text)
            if moment.tzinfo is None:
                moment = moment.replace(tzinfo=zone)
    except ValueError:
        raise ReplayError(
            f"time {text!r}: expected HH:MM[:SS] (on the file's service day {day}), an ISO "
            "date-time such as 2026-12-14T07:30 or nanoseconds since the epoch"
        ) from None
    return (moment - dt.datetime(1970, 1, 1, tzinfo=dt.UTC)) // dt.timedelta(microseconds=1) * 1000


@dataclass(frozen=True)
class Selection:
    """Which inputs of a file a replay takes: topics and an event-time window [start, end)."""

    topics: tuple[str, ...] = ()
    start_ns: int | None = None
    end_ns: int | None = None

    def select(self, inputs: Iterable[InputRecord], line: str) -> Iterator[InputRecord]:
        """The selected inputs, in file order (``line``: the file's namespace)."""
        wanted = [
            zenoh.KeyExpr(LineKeys(line).resolve(t)) for t in self.topics
        ]
        for record in inputs:
            if wanted and not any(w.intersects(zenoh.KeyExpr(record.topic)) for w in wanted):
                continue
            if self.start_ns is not None and record.event_time_ns < self.start_ns:
                continue
            if self.end_ns is not None and record.event_time_ns >= self.end_ns:
                continue
            yield record


def file_line(day: DayLog) -> str:
    """The namespace the file's inputs were logged under (``lubtwin/<line>/...``)."""
    return day.metadata.get("line") or day.config().id


def replay_config(day: DayLog, config: LineConfig | None, line_name: str | None) -> LineConfig:
    """The config a replay runs on: given or the file's, under ``line_name`` if given."""
    chosen = config if config is not None else day.config()
    if line_name is not None and line_name != chosen.id:
        chosen = chosen.model_copy(update={"id": line_name})
        try:
            LineConfig.model_validate(chosen.model_dump())
        except ValidationError as exc:
            raise ReplayError(f"line name {line_name!r} is not valid: {exc.errors()[0]['msg']}") from None
    return chosen


def start_handler(
    day: DayLog, line: LineModel, settings: HandlerSettings | None = None,
    *, accept_old_model: bool = False,
) -> TwinHandler:
    """The twin at the start of the file: its snapshot, or empty.

    The file's events are measurements any model takes; its start state is a model's result,
    refused if an older model wrote it (``state_codec.OldModelError``) unless
    ``accept_old_model`` (``lubtwin replay --accept-old-model``).
    """
    if day.snapshot is None:
        return TwinHandler(TwinModel(line), settings)
    try:
        return restore_handler(
            line, day.snapshot.data, settings, accept_old_model=accept_old_model,
            how_to_accept="replay it with --accept-old-model",
        )
    except StateError as exc:
        raise ReplayError(f"the state {day.path} starts from: {exc}") from None

