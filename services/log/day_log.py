"""MCAP day logs: every input and output of one line, one file per service day (SPEC §5).

Layout
------
``<directory>/<line>/<line>-<YYYY-MM-DD>.mcap``, the date being the service day: the local
date, in the line's time zone (``config.traffic.time_zone``), of the event time. A file
started again for a day that already has one (a daemon restart, or after a write failure)
is a new *part*: ``<line>-<YYYY-MM-DD>.2.mcap``, ``.3.mcap``, ... (``day_files`` lists them
in order). Every part stands alone: it begins with the line config and the exact twin state
it started from, so a replay of a part from its snapshot reproduces the twin.
``write_day_file`` writes a whole file of given inputs in the same layout in one go
(generated traffic days, ``services.tools.traffic_day``).

Channels (all ``message_encoding="json"`` with a ``jsonschema`` schema, so Foxglove decodes
them; each schema and channel is registered once per file):

- ``lubtwin/<line>/config``: the ``LineConfig`` (first message of every file);
- ``lubtwin/<line>/state/snapshot``: ``{seq, watermark_ns, format: "npz", data}``, the
  ``TwinHandler.snapshot()`` bytes in base64 (second message; absent where no state was
  known, e.g. a recorder no twin answered);
- inputs, under the key they arrived on: ``events/passage``, ``events/dispense``,
  ``command/lubricator``, each with its pydantic schema; the payload is stored verbatim
  (a command's ``api_key`` is blanked). A payload that is not a JSON object goes to
  ``lubtwin/<line>/inputs/raw`` as ``{topic, kind, data}`` (base64) so nothing is lost;
- outputs, under their bus key: ``friction/<track>/<rail>`` and ``lubricant/<track>/<rail>``
  as the ``FieldMeta`` fields plus ``data``, the float32 little-endian values in base64
  (exact); ``summary`` (any object), ``acks`` (``Ack``), ``errors`` (``ErrorReport``).

Channel metadata ``role`` (config, snapshot, input, output) and ``kind`` tell readers what a
channel holds. Chunks are zstd-compressed. Times are integer nanoseconds since the Unix
epoch: ``log_time`` is the wall-clock time the daemon received (inputs) or produced
(outputs) a message, ``publish_time`` its event time; ``sequence`` counts the messages of
the file from 0, in the order they were logged.

Rotation, in event time
-----------------------
Only inputs move the log to another day. ``log_input`` with an event time past the current
file's day closes the file and opens the new day's, whose snapshot is taken from the state
source at that moment; so ``log_input`` must be called *before* the handler applies the
event (the snapshot is then the state the event is applied to). Late events (event time
before the current day) stay in the current file: the log, like the twin's watermark, never
goes back. Pass ``event_time_ns=None`` for an input the twin refuses (bad, duplicate): it is
logged where the log is and cannot move it. A file opened before any event time is known
(the first message of a fresh twin is an error) is dated by the wall clock, and the first
input with an event time moves the log to its own day.

Durability and crashes
----------------------
``flush(durable=True)`` ends the chunk in progress and calls ``os.fsync`` on the file: every
message logged before it survives a crash. ``maybe_flush()`` does that once the oldest
unflushed message is ``flush_interval_s`` old; call it after every batch and when idle.
Between durable flushes messages can be lost in a crash; the journal, not this log, is the
daemon's record of truth. A file whose writer died has no summary or footer and MCAP
readers refuse it. Recover it::

    from services.log.day_log import recover, recover_unfinished
    recover(Path("logs/demo/demo-2026-12-14.mcap"))  # in place; original kept as .unfinished
    recover_unfinished(Path("logs/demo"))            # every unfinished file of a directory

``recover`` copies every complete chunk (schemas, channels, messages, times and sequence
numbers unchanged) into a new, finished file. ``McapDayLog`` runs ``recover_unfinished`` on
its line directory when it starts (``recover=True``). After a crash the daemon re-applies
from its journal what the log may have lost, and the next part starts from that state: the
parts of a day can have a gap in inputs between them, never an input twice (the last ack
``seq`` of a part against the next part's snapshot ``seq`` shows it).

Reading
-------
::

    day = read_day(path)  # finished files only
    handler = restore_handler(LineModel(day.config()), day.snapshot.data)
    for record in day.inputs():  # kind passage, dispense, command, or an unknown kind
        handler.handle_raw(record.kind, record.payload, record.topic)
    for sample in day.fields():  # FieldMeta + float32 values, bit for bit
        ...

Threads
-------
A ``McapDayLog`` is not thread-safe: one thread (the daemon's worker) owns it and makes
every call, ``close`` included. A write failure (``OSError``: disk full, ...) never reaches
the caller: it is logged, the file is abandoned (``recover`` it later) and messages are
dropped and counted until ``retry_after_s`` has passed; then a new part starts from a fresh
snapshot.
"""

import base64
import contextlib
import datetime as dt
import json
import logging
import os
import re
import struct
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import IO, Any, Protocol
from zoneinfo import ZoneInfo

import numpy as np
import numpy.typing as npt
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from pydantic import BaseModel

from schemas.events import (
    Ack,
    DispenseEvent,
    ErrorReport,
    FieldMeta,
    LubricatorCommand,
    PassageEvent,
)
from schemas.line import LineConfig
from services.bus.keys import line_prefix

log = logging.getLogger(__name__)

NS = 1_000_000_000
MAGIC = b"\x89MCAP0\r\n"
LIBRARY = f"lubtwin; {LIBRARY_IDENTIFIER}"
METADATA_NAME = "lubtwin"
DEFAULT_CHUNK_SIZE = 1024 * 1024
"""Uncompressed chunk size (bytes) at which the writer closes a chunk by itself."""
_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
_FOOTER_TAIL = 1 + 8 + 20 + len(MAGIC)  # footer record (opcode, length, body) + magic
_DAY_FILE = re.compile(r"^(?P<line>.+)-(?P<day>\d{4}-\d{2}-\d{2})(?:\.(?P<part>\d+))?\.mcap$")
_API_KEY = re.compile(r'"api_key"\s*:\s*"(?:[^"\\]|\\.)*(?:"|$)')
"""An ``api_key`` with a string value, also one cut short by truncation."""


class McapLogError(RuntimeError):
    """A day log that cannot be read as asked; the message says why and what to do."""


class SnapshotSource(Protocol):
    """What the log needs of the twin: ``TwinHandler`` is one."""

    @property
    def seq(self) -> int:
        """Sequence number of the state."""

    @property
    def watermark_ns(self) -> int:
        """Event time of the state (ns UTC)."""

    def snapshot(self) -> bytes | None:
        """The exact full state (``.npz`` bytes); None if no state is known.

        A file opened without a state (a recorder that no twin answered) has no snapshot
        message; ``read_day`` gives ``snapshot=None`` for it.
        """


# ----- service days ------------------------------------------------------------------------
def service_day(event_time_ns: int, zone: ZoneInfo) -> dt.date:
    """The service day of an event time (ns UTC): its local date in ``zone``."""
    return dt.datetime.fromtimestamp(event_time_ns // NS, tz=zone).date()


def day_bounds_ns(day: dt.date, zone: ZoneInfo) -> tuple[int, int]:
    """[start, end) of a service day in ns UTC: local midnight to the next local midnight."""
    return _midnight_ns(day, zone), _midnight_ns(day + dt.timedelta(days=1), zone)


def _midnight_ns(day: dt.date, zone: ZoneInfo) -> int:
    # A midnight skipped by a DST change resolves (fold=0) to the instant of the change.
    local = dt.datetime.combine(day, dt.time.min, tzinfo=zone)
    return (local - _EPOCH) // dt.timedelta(microseconds=1) * 1000


def day_file_path(directory: Path, line: str, day: dt.date, part: int = 1) -> Path:
    """``<directory>/<line>/<line>-<YYYY-MM-DD>[.<part>].mcap`` (no part number for part 1)."""
    suffix = "" if part == 1 else f".{part}"
    return Path(directory) / line / f"{line}-{day.isoformat()}{suffix}.mcap"


def day_files(directory: Path, line: str) -> list[Path]:
    """The day files of a line in ``<directory>/<line>/``, by day and part."""
    found: list[tuple[dt.date, int, Path]] = []
    for path in (Path(directory) / line).glob("*.mcap"):
        match = _DAY_FILE.match(path.name)
        if match is None or match["line"] != line:
            continue
        part = int(match["part"]) if match["part"] else 1
        found.append((dt.date.fromisoformat(match["day"]), part, path))
    return [path for _, _, path in sorted(found)]


# ----- schemas -----------------------------------------------------------------------------
_INPUT_MODELS: dict[str, type[BaseModel]] = {
    "passage": PassageEvent,
    "dispense": DispenseEvent,
    "command": LubricatorCommand,
}


def _snapshot_schema() -> dict[str, Any]:
    return {
        "title": "StateSnapshot",
        "description": "The exact twin state a file starts from (TwinHandler.snapshot()).",
        "type": "object",
        "properties": {
            "seq": {"type": "integer", "minimum": 0,
                    "description": "Sequence number of the state."},
            "watermark_ns": {"type": "integer",
                             "description": "Event time of the state (ns UTC)."},
            "format": {"const": "npz", "type": "string"},
            "data": {"type": "string", "contentEncoding": "base64",
                     "description": "The .npz bytes."},
        },
        "required": ["seq", "watermark_ns", "format", "data"],
        "additionalProperties": False,
    }


def _field_schema() -> dict[str, Any]:
    schema = FieldMeta.model_json_schema(mode="serialization")
    schema["title"] = "FieldSample"
    schema["description"] = (
        "A field sample: the FieldMeta attachment's fields plus `data`, the payload."
    )
    schema["properties"]["data"] = {
        "type": "string", "contentEncoding": "base64",
        "description": "The `count` values, float32 little-endian.",
    }
    schema["required"] = [*schema["required"], "data"]
    return schema


def _raw_input_schema() -> dict[str, Any]:
    return {
        "title": "RawInput",
        "description": "An input whose payload is not a JSON object, kept byte for byte.",
        "type": "object",
        "properties": {
            "topic": {"type": "string", "description": "Key it arrived on."},
            "kind": {"type": "string", "description": "passage, dispense, command, ..."},
            "data": {"type": "string", "contentEncoding": "base64", "description": "Payload."},
        },
        "required": ["topic", "kind", "data"],
        "additionalProperties": False,
    }


def _any_object(title: str, description: str) -> Callable[[], dict[str, Any]]:
    return lambda: {
        "title": title, "description": description, "type": "object",
        "additionalProperties": True,
    }


_SCHEMAS: dict[str, Callable[[], dict[str, Any]]] = {
    "lubtwin.LineConfig": lambda: LineConfig.model_json_schema(mode="serialization"),
    "lubtwin.StateSnapshot": _snapshot_schema,
    "lubtwin.PassageEvent": PassageEvent.model_json_schema,
    "lubtwin.DispenseEvent": DispenseEvent.model_json_schema,
    "lubtwin.LubricatorCommand": LubricatorCommand.model_json_schema,
    "lubtwin.RawInput": _raw_input_schema,
    "lubtwin.FieldSample": _field_schema,
    "lubtwin.LineSummary": _any_object(
        "LineSummary", "Per-track figures, lubricator health and counters of the line."
    ),
    "lubtwin.Ack": lambda: Ack.model_json_schema(mode="serialization"),
    "lubtwin.ErrorReport": lambda: ErrorReport.model_json_schema(mode="serialization"),
    "lubtwin.JsonObject": _any_object("JsonObject", "A JSON object of no fixed form."),
}
"""Schema name -> its JSON Schema; inputs as accepted (validation), outputs as dumped."""


@cache
def schema_bytes(name: str) -> bytes:
    """The JSON Schema registered under ``name`` (``lubtwin.PassageEvent``, ...), as bytes."""
    return json.dumps(_SCHEMAS[name](), separators=(",", ":")).encode()


def _input_schema_name(kind: str) -> str:
    model = _INPUT_MODELS.get(kind)
    return "lubtwin.JsonObject" if model is None else f"lubtwin.{model.__name__}"


def _output_kind(rest: str) -> tuple[str, str]:
    """(kind, schema name) of an output key below ``lubtwin/<line>/``."""
    head = rest.split("/", 1)[0]
    if head in ("friction", "lubricant"):
        return "field", "lubtwin.FieldSample"
    return {
        "summary": ("summary", "lubtwin.LineSummary"),
        "acks": ("ack", "lubtwin.Ack"),
        "errors": ("error", "lubtwin.ErrorReport"),
    }.get(rest, ("other", "lubtwin.JsonObject"))


def event_time_of(event: PassageEvent | DispenseEvent | LubricatorCommand) -> int:
    """The event time (ns UTC) that places an event in a service day (a passage: its exit)."""
    return event.exit_time_ns if isinstance(event, PassageEvent) else event.time_ns


# ----- the writer --------------------------------------------------------------------------
class McapDayLog:
    """Writes the day files of one line; see the module docstring. One thread owns it.

    ``state`` gives the snapshot a new file starts from (the daemon's ``TwinHandler``);
    ``line`` is the namespace of the keys (default ``config.id``); ``clock`` gives wall-clock
    ns (``log_time``, flush intervals).
    """

    def __init__(
        self,
        directory: Path,
        config: LineConfig,
        state: SnapshotSource,
        *,
        line: str | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = 2.0,
        retry_after_s: float = 30.0,
        clock: Callable[[], int] = time.time_ns,
        recover: bool = True,
    ) -> None:
        self.line = line or config.id
        self.directory = Path(directory)
        self.line_dir = self.directory / self.line
        self.zone = config.traffic.zone
        self.chunk_size = chunk_size
        self.flush_interval_ns = int(flush_interval_s * NS)
        self.retry_after_ns = int(retry_after_s * NS)
        self.dropped = 0
        """Messages not logged because of a write failure."""
        self.failure: OSError | None = None
        """The last write failure, if any."""
        self._config_json = config.model_dump_json()
        self._state = state
        self._clock = clock
        self._prefix = line_prefix(self.line)
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self.path: Path | None = None
        """The file being written (after ``close``: the last one written)."""
        self.day: dt.date | None = None
        """Service day of that file."""
        self._day_start_ns = self._day_end_ns = 0
        self._provisional = False
        self._watermark_ns = 0  # latest input event time logged: the log never goes back
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._sequence = 0
        self._unflushed_since: int | None = None
        self._retry_at: int | None = None
        self.line_dir.mkdir(parents=True, exist_ok=True)
        if recover:
            for path in recover_unfinished(self.line_dir):
                log.warning("recovered unfinished day log %s", path)

    def __enter__(self) -> "McapDayLog":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ----- files -------------------------------------------------------------------------
    def needs_rotation(self, event_time_ns: int) -> bool:
        """Whether an input at this event time starts a new file (no file, or a later day)."""
        return (
            self._writer is None
            or event_time_ns >= self._day_end_ns
            or (self._provisional and event_time_ns < self._day_start_ns)
        )

    def open_day(self, event_time_ns: int) -> Path:
        """Close the current file and start the one of this event time's service day.

        Its first messages are the config and ``state.snapshot()``. ``log_input`` does this
        by itself; call it directly to open a file ahead of any input. Raises ``OSError``
        if the file cannot be created (``log_*`` catch it); a later write failure is
        handled like any other (``failure``).
        """
        return self._open(event_time_ns, provisional=False)

    def _open(self, time_ns: int, *, provisional: bool) -> Path:
        # provisional: opened on the wall clock, before any event time was known; the first
        # input moves the log to its own day, earlier or later
        self._close_file()
        if not provisional:
            self._watermark_ns = max(self._watermark_ns, time_ns)
        self._provisional = provisional
        day = service_day(time_ns, self.zone)
        part = 1
        while True:
            path = day_file_path(self.directory, self.line, day, part)
            try:
                file = open(path, "xb")  # noqa: SIM115 - owned until _close_file
                break
            except FileExistsError:
                part += 1
        self._file, self.path, self.day = file, path, day
        self._day_start_ns, self._day_end_ns = day_bounds_ns(day, self.zone)
        self._schemas.clear()
        self._channels.clear()
        self._sequence = 0
        writer = Writer(file, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
        self._writer = writer
        writer.start(profile="", library=LIBRARY)
        writer.add_metadata(METADATA_NAME, {
            "line": self.line,
            "service_day": day.isoformat(),
            "time_zone": self.zone.key,
            "part": str(part),
        })
        now = self._clock()
        state_ns = self._state.watermark_ns
        self._add("config", "lubtwin.LineConfig", self._prefix + "config", {"role": "config"},
                  now, state_ns, self._config_json.encode())
        data = self._state.snapshot()
        if data is not None:
            snapshot = _snapshot_body(StartSnapshot(self._state.seq, state_ns, data))
            self._add("snapshot", "lubtwin.StateSnapshot", self._prefix + "state/snapshot",
                      {"role": "snapshot"}, now, state_ns, snapshot)
        self.flush(durable=True)
        _fsync_dir(self.line_dir)
        log.info("day log %s started (state seq %d)", path, self._state.seq)
        return path

    def close(self) -> None:
        """Finish the current file (summary, indexes, footer) and make it durable."""
        try:
            self._close_file()
        except OSError as exc:
            self._fail(exc)

    def _close_file(self) -> None:
        writer, file = self._writer, self._file
        self._writer = self._file = None
        self._unflushed_since = None
        if writer is None or file is None:
            return
        try:
            writer.finish()  # type: ignore[no-untyped-call]
            file.flush()
            os.fsync(file.fileno())
        finally:
            file.close()
        log.info("day log %s closed (%d messages)", self.path, self._sequence)

    # ----- logging -----------------------------------------------------------------------
    def log_input(
        self,
        kind: str,
        topic: str,
        payload: bytes,
        event_time_ns: int | None,
        receive_time_ns: int | None = None,
    ) -> None:
        """Log one input as received; call it before the handler applies it.

        ``kind`` is ``passage``, ``dispense``, ``command`` (or anything else for a message
        on an unknown key), ``event_time_ns`` the event's own time (``event_time_of``) or
        None for an input the twin refuses, ``receive_time_ns`` wall-clock ns (default now).
        """
        log_time = self._clock() if receive_time_ns is None else receive_time_ns
        if not self._ready(event_time_ns):
            return
        if event_time_ns is not None:
            self._watermark_ns = max(self._watermark_ns, event_time_ns)
        publish_time = self._watermark_ns if event_time_ns is None else event_time_ns
        data = _as_json_object(payload)
        if data is None:
            if kind == "command":
                payload = _scrub_api_key_bytes(payload)
            body = json.dumps({
                "topic": topic, "kind": kind, "data": base64.b64encode(payload).decode("ascii"),
            }, separators=(",", ":")).encode()
            self._add("input:raw", "lubtwin.RawInput", self._prefix + "inputs/raw",
                      {"role": "input", "kind": "raw"}, log_time, publish_time, body)
            return
        if kind == "command" and data.get("api_key") is not None:
            data["api_key"] = None
            payload = json.dumps(data, separators=(",", ":")).encode()
        self._add(f"input:{kind}", _input_schema_name(kind), topic,
                  {"role": "input", "kind": kind}, log_time, publish_time, payload)

    def log_output(
        self,
        topic: str,
        payload: bytes,
        attachment: bytes | None = None,
        event_time_ns: int | None = None,
    ) -> None:
        """Log one published output as it went on the bus.

        Field samples (``friction/...``, ``lubricant/...``): the float32 payload and the
        ``FieldMeta`` attachment, logged at the field's own event time. Other outputs are
        JSON objects; ``event_time_ns`` defaults to the state's watermark.
        """
        if not self._ready(None):
            return
        rest = topic.removeprefix(self._prefix)
        kind, schema = _output_kind(rest)
        if kind == "field":
            if attachment is None:
                raise ValueError(f"field sample on {topic} without its FieldMeta attachment")
            meta = FieldMeta.model_validate_json(attachment)
            if len(payload) != 4 * meta.count:
                raise ValueError(
                    f"field sample on {topic} has {len(payload)} bytes; its FieldMeta says "
                    f"{meta.count} float32 values ({4 * meta.count} bytes)"
                )
            data = base64.b64encode(payload).decode("ascii")
            body = f'{meta.model_dump_json()[:-1]},"data":"{data}"}}'.encode()
            event_time = meta.event_time_ns
        else:
            if not payload.lstrip().startswith(b"{"):
                raise ValueError(f"output on {topic} is not a JSON object: {payload[:40]!r}")
            body = _scrub_error(payload) if kind == "error" else payload
            event_time = self._state.watermark_ns if event_time_ns is None else event_time_ns
        self._add(f"output:{kind}", schema, topic, {"role": "output", "kind": kind},
                  self._clock(), event_time, body)

    def log_error(self, report: ErrorReport, event_time_ns: int | None = None) -> None:
        """Log an ``ErrorReport`` published on ``lubtwin/<line>/errors``."""
        self.log_output(self._prefix + "errors", report.model_dump_json().encode(),
                        event_time_ns=event_time_ns)

    def flush(self, durable: bool = True) -> None:
        """End the chunk in progress and write it out; ``durable``: ``os.fsync`` the file."""
        writer, file = self._writer, self._file
        if writer is None or file is None:
            return
        try:
            writer.flush()  # type: ignore[no-untyped-call]
            if durable:
                os.fsync(file.fileno())
        except OSError as exc:
            self._fail(exc)
            return
        self._unflushed_since = None

    def maybe_flush(self) -> bool:
        """A durable ``flush`` if a message has waited ``flush_interval_s``; whether it did."""
        since = self._unflushed_since
        if since is None or self._clock() - since < self.flush_interval_ns:
            return False
        self.flush(durable=True)
        return True

    # ----- internals ---------------------------------------------------------------------
    def _ready(self, event_time_ns: int | None) -> bool:
        """Make sure the right file is open; False if messages are being dropped."""
        if self._retry_at is not None:
            if self._clock() < self._retry_at:
                self.dropped += 1
                return False
            self._retry_at = None
        try:
            if event_time_ns is not None and self.needs_rotation(event_time_ns):
                time_ns = max(event_time_ns, self._watermark_ns, self._state.watermark_ns)
                self.open_day(time_ns)
            elif self._writer is None:
                known_ns = max(self._watermark_ns, self._state.watermark_ns)
                if known_ns:
                    self.open_day(known_ns)
                else:
                    self._open(self._clock(), provisional=True)
        except OSError as exc:
            self._fail(exc)
        if self._writer is None:  # the new file failed already
            self.dropped += 1
            return False
        return True

    def _add(
        self, key: str, schema_name: str, topic: str, metadata: dict[str, str],
        log_time: int, publish_time: int, data: bytes,
    ) -> None:
        writer = self._writer
        if writer is None:  # abandoned after a failure earlier in this call
            self.dropped += 1
            return
        try:
            channel = self._channels.get((key, topic))
            if channel is None:
                schema = self._schemas.get(schema_name)
                if schema is None:
                    schema = writer.register_schema(
                        schema_name, "jsonschema", schema_bytes(schema_name)
                    )
                    self._schemas[schema_name] = schema
                channel = writer.register_channel(topic, "json", schema, metadata)
                self._channels[(key, topic)] = channel
            writer.add_message(channel, log_time, data, publish_time, self._sequence & 0xFFFFFFFF)
        except OSError as exc:
            self.dropped += 1
            self._fail(exc)
            return
        self._sequence += 1
        if self._unflushed_since is None:
            self._unflushed_since = self._clock()

    def _fail(self, exc: OSError) -> None:
        log.error("day log %s: write failed (%s); messages are dropped for %.0f s, then a "
                  "new part starts", self.path, exc, self.retry_after_ns / NS)
        self.failure = exc
        self._retry_at = self._clock() + self.retry_after_ns
        file = self._file
        self._writer = self._file = None
        self._unflushed_since = None
        if file is not None:
            with contextlib.suppress(OSError):
                file.close()


def _as_json_object(payload: bytes) -> dict[str, Any] | None:
    try:
        data = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return None
    return data if isinstance(data, dict) else None


def _scrub_api_key_bytes(payload: bytes) -> bytes:
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError:
        return payload
    return _API_KEY.sub('"api_key":null', text).encode()


def _scrub_error(payload: bytes) -> bytes:
    """An ``ErrorReport`` with any ``api_key`` in its quoted payload blanked.

    An invalid command is reported with its payload, key included.
    """
    report = _as_json_object(payload)
    if report is None or not isinstance(report.get("payload"), str):
        return payload
    text = _API_KEY.sub('"api_key":null', report["payload"])
    if text == report["payload"]:
        return payload
    return json.dumps({**report, "payload": text}, separators=(",", ":")).encode()


def _fsync_dir(directory: Path) -> None:
    """Make a new file's directory entry durable (POSIX; a no-op where unsupported)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# ----- readers -----------------------------------------------------------------------------
@dataclass(frozen=True)
class StartSnapshot:
    """The state a file starts from: feed ``data`` to ``restore_handler``."""

    seq: int
    watermark_ns: int
    data: bytes


@dataclass(frozen=True)
class InputRecord:
    """One logged input: what a replay feeds to the handler (``handle_raw(kind, payload)``)."""

    kind: str
    topic: str
    payload: bytes
    event_time_ns: int
    """The event's time, or the log's watermark for an input logged without one."""
    receive_time_ns: int


@dataclass(frozen=True)
class OutputRecord:
    """One logged output in its bus form (a field sample: float32 payload + attachment)."""

    kind: str
    topic: str
    payload: bytes
    attachment: bytes | None
    event_time_ns: int
    log_time_ns: int


@dataclass(frozen=True)
class FieldRecord:
    """One logged field sample, decoded; ``values`` is read-only."""

    topic: str
    meta: FieldMeta
    values: npt.NDArray[np.float32]
    log_time_ns: int


@dataclass(frozen=True)
class DayLog:
    """A finished day file: its config, starting state, and its messages on demand."""

    path: Path
    metadata: dict[str, str]
    config_json: str
    snapshot: StartSnapshot | None

    def config(self) -> LineConfig:
        """The line config the file was written with."""
        return LineConfig.model_validate_json(self.config_json)

    def inputs(self) -> Iterator[InputRecord]:
        """The inputs in the order they were logged."""
        for channel, message in _iter_role(self.path, "input"):
            if channel.metadata.get("kind") == "raw":
                raw = json.loads(message.data)
                kind, topic, payload = raw["kind"], raw["topic"], base64.b64decode(raw["data"])
            else:
                kind, topic, payload = channel.metadata["kind"], channel.topic, message.data
            yield InputRecord(kind, topic, payload, message.publish_time, message.log_time)

    def outputs(self) -> Iterator[OutputRecord]:
        """The outputs in the order they were logged, as they were published."""
        for channel, message in _iter_role(self.path, "output"):
            kind = channel.metadata.get("kind", "other")
            if kind == "field":
                meta, values = _decode_field_sample(message.data)
                payload, attachment = values.tobytes(), meta.model_dump_json().encode()
            else:
                payload, attachment = message.data, None
            yield OutputRecord(kind, channel.topic, payload, attachment,
                               message.publish_time, message.log_time)

    def fields(self) -> Iterator[FieldRecord]:
        """The field samples in the order they were logged, decoded exactly."""
        for channel, message in _iter_role(self.path, "output", kind="field"):
            meta, values = _decode_field_sample(message.data)
            yield FieldRecord(channel.topic, meta, values, message.log_time)


def read_day(path: Path) -> DayLog:
    """Open a finished day file (``recover`` an unfinished one first)."""
    path = Path(path)
    if is_unfinished(path):
        raise McapLogError(
            f"{path} is unfinished (its writer stopped before closing it): "
            "recover it first with services.log.day_log.recover(path)"
        )
    with open(path, "rb") as f:
        reader = make_reader(f)
        metadata: dict[str, str] = {}
        for record in reader.iter_metadata():
            if record.name == METADATA_NAME:
                metadata = dict(record.metadata)
    config_json: str | None = None
    snapshot: StartSnapshot | None = None
    for channel, message in _iter_role(path, "config", "snapshot"):
        if channel.metadata["role"] == "config" and config_json is None:
            config_json = message.data.decode("utf-8")
        elif channel.metadata["role"] == "snapshot" and snapshot is None:
            body = json.loads(message.data)
            snapshot = StartSnapshot(
                body["seq"], body["watermark_ns"], base64.b64decode(body["data"])
            )
        if config_json is not None and snapshot is not None:
            break
    if config_json is None:
        raise McapLogError(f"{path} holds no line config: it is not a lubtwin day log, or "
                           "it was recovered from a file cut before its first chunk")
    return DayLog(path, metadata, config_json, snapshot)


def _iter_role(
    path: Path, *roles: str, kind: str | None = None
) -> Iterator[tuple[Channel, Message]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise McapLogError(f"{path} has no summary section: recover it first")
        wanted = {
            cid for cid, ch in summary.channels.items()
            if ch.metadata.get("role") in roles
            and (kind is None or ch.metadata.get("kind") == kind)
        }
        if not wanted:
            return
        topics = sorted({summary.channels[cid].topic for cid in wanted})
        # file order is logged order (log_time, the wall clock, may step back)
        for _, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
            if channel.id in wanted:
                yield channel, message


def _decode_field_sample(data: bytes) -> tuple[FieldMeta, npt.NDArray[np.float32]]:
    body = json.loads(data)
    raw = base64.b64decode(body.pop("data"), validate=True)
    meta = FieldMeta.model_validate(body)
    values = np.frombuffer(raw, dtype="<f4")
    if values.shape[0] != meta.count:
        raise McapLogError(
            f"field sample holds {values.shape[0]} values, its metadata says {meta.count}"
        )
    return meta, values


def _snapshot_body(snapshot: StartSnapshot) -> bytes:
    """The ``lubtwin.StateSnapshot`` message of a start state."""
    return json.dumps({
        "seq": snapshot.seq,
        "watermark_ns": snapshot.watermark_ns,
        "format": "npz",
        "data": base64.b64encode(snapshot.data).decode("ascii"),
    }, separators=(",", ":")).encode()


# ----- a whole file in one go --------------------------------------------------------------
def write_day_file(
    out: Path | IO[bytes],
    config: LineConfig,
    inputs: Sequence[InputRecord],
    *,
    snapshot: StartSnapshot | None,
    line: str | None = None,
    day: dt.date | None = None,
    metadata: dict[str, str] | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> dt.date:
    """Write a finished day file (generated traffic, a rewrite) in the day-log format.

    The same layout as ``McapDayLog``: metadata ``lubtwin`` (line, service_day, time_zone,
    part "1", plus ``metadata``), the config, the start ``snapshot`` (none if None), then the
    ``inputs`` in the order given, under their own topics (which must lie below
    ``lubtwin/<line>/``), ``publish_time`` their event time and ``log_time`` their
    ``receive_time_ns`` (when they were, or would be, sent). Inputs must be JSON objects.
    The config and snapshot are logged at the start of the service day (``day``, default:
    that of the first input's event time, else of the snapshot's watermark). The same
    arguments give the same bytes. Returns the service day.
    """
    name = line or config.id
    prefix = line_prefix(name)
    zone = config.traffic.zone
    if day is None:
        first_ns = inputs[0].event_time_ns if inputs else (
            snapshot.watermark_ns if snapshot is not None else 0
        )
        day = service_day(first_ns, zone)
    start_ns = day_bounds_ns(day, zone)[0]
    state_ns = 0 if snapshot is None else snapshot.watermark_ns
    with contextlib.ExitStack() as stack:
        file: IO[bytes] = (
            stack.enter_context(open(out, "wb")) if isinstance(out, Path) else out
        )
        writer = Writer(file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile="", library=LIBRARY)
        writer.add_metadata(METADATA_NAME, {
            "line": name, "service_day": day.isoformat(), "time_zone": zone.key, "part": "1",
            **(metadata or {}),
        })
        schemas: dict[str, int] = {}
        channels: dict[tuple[str, str], int] = {}
        sequence = 0

        def add(key: str, schema_name: str, topic: str, meta: dict[str, str],
                log_time: int, publish_time: int, data: bytes) -> None:
            nonlocal sequence
            channel = channels.get((key, topic))
            if channel is None:
                if schema_name not in schemas:
                    schemas[schema_name] = writer.register_schema(
                        schema_name, "jsonschema", schema_bytes(schema_name)
                    )
                channel = writer.register_channel(topic, "json", schemas[schema_name], meta)
                channels[(key, topic)] = channel
            writer.add_message(channel, log_time, data, publish_time, sequence & 0xFFFFFFFF)
            sequence += 1

        add("config", "lubtwin.LineConfig", prefix + "config", {"role": "config"},
            start_ns, state_ns, config.model_dump_json().encode())
        if snapshot is not None:
            add("snapshot", "lubtwin.StateSnapshot", prefix + "state/snapshot",
                {"role": "snapshot"}, start_ns, state_ns, _snapshot_body(snapshot))
        for record in inputs:
            if not record.topic.startswith(prefix):
                raise ValueError(f"input on {record.topic} is not below {prefix}")
            if _as_json_object(record.payload) is None:
                raise ValueError(f"input on {record.topic} is not a JSON object")
            add(f"input:{record.kind}", _input_schema_name(record.kind), record.topic,
                {"role": "input", "kind": record.kind}, record.receive_time_ns,
                record.event_time_ns, record.payload)
        writer.finish()  # type: ignore[no-untyped-call]
        file.flush()
    return day


# ----- crashed files -----------------------------------------------------------------------
def is_unfinished(path: Path) -> bool:
    """Whether a file lacks its footer: a writer stopped before ``close`` (or not MCAP)."""
    with open(path, "rb") as f:
        size = f.seek(0, os.SEEK_END)
        if size < len(MAGIC) + _FOOTER_TAIL:
            return True
        f.seek(size - _FOOTER_TAIL)
        tail = f.read(_FOOTER_TAIL)
        f.seek(0)
        head = f.read(len(MAGIC))
    opcode, length = struct.unpack_from("<BQ", tail)
    return not (head == MAGIC and tail.endswith(MAGIC) and opcode == 0x02 and length == 20)


def recover(path: Path, output: Path | None = None) -> Path:
    """Rewrite every complete chunk of an unfinished file into a finished one; its path.

    Without ``output`` the file is replaced in place and the original kept beside it as
    ``<name>.unfinished``. Schemas, channels, metadata, message times and sequence numbers
    are kept; what follows the last complete chunk is lost.
    """
    path = Path(path)
    target = Path(output) if output is not None else path.with_name(path.name + ".recovering")
    messages = 0
    with open(path, "rb") as source, open(target, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        reader = StreamReader(source, validate_crcs=True)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        started = False
        try:
            for record in reader.records:
                if isinstance(record, Header):
                    writer.start(profile=record.profile, library=record.library)
                    started = True
                elif not started:
                    raise McapLogError(f"{path} does not start with an MCAP header")
                elif isinstance(record, Schema) and record.id not in schemas:
                    schemas[record.id] = writer.register_schema(
                        record.name, record.encoding, record.data
                    )
                elif isinstance(record, Channel) and record.id not in channels:
                    channels[record.id] = writer.register_channel(
                        record.topic, record.message_encoding,
                        schemas.get(record.schema_id, 0), dict(record.metadata),
                    )
                elif isinstance(record, Message) and record.channel_id in channels:
                    writer.add_message(
                        channels[record.channel_id], record.log_time, record.data,
                        record.publish_time, record.sequence,
                    )
                    messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
        except (
            McapError, McapLogError, struct.error, ValueError, zstandard.ZstdError
        ) as exc:
            # the cut (or damaged) record: everything before it is complete
            log.info("%s: stopped reading at %s (%s)", path, type(exc).__name__, exc)
        if not started:
            writer.start(profile="", library=LIBRARY)
        writer.finish()  # type: ignore[no-untyped-call]
        out.flush()
        os.fsync(out.fileno())
    if output is None:
        keep = path.with_name(path.name + ".unfinished")
        n = 1
        while keep.exists():
            n += 1
            keep = path.with_name(f"{path.name}.unfinished.{n}")
        os.replace(path, keep)
        os.replace(target, path)
        target = path
        _fsync_dir(path.parent)
    log.warning("recovered %d messages of %s into %s", messages, path, target)
    return target


def recover_unfinished(directory: Path) -> list[Path]:
    """``recover`` (in place) every unfinished ``*.mcap`` file in a directory; their paths."""
    done = []
    for path in sorted(Path(directory).glob("*.mcap")):
        if is_unfinished(path):
            done.append(recover(path))
    return done
