"""``McapDayLog``: the live writer of a line's day files — rotation, durability, failures.

See ``services.log`` for the format, rotation in event time and what a crash leaves.
"""

import contextlib
import datetime as dt
import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from pathlib import Path
from typing import IO, Protocol

from schemas.events import ErrorReport, FieldMeta
from schemas.line import LineConfig
from services.bus.auth import redact_api_keys
from services.bus.keys import LineKeys
from services.log.channels import (
    ChannelSpec,
    channel_problem,
    config_channel,
    field_sample_message,
    input_channel,
    output_channel,
    raw_input_channel,
    raw_input_message,
    raw_output_channel,
    snapshot_channel,
    snapshot_message,
    strict_json_object,
)
from services.log.day_file import DEFAULT_CHUNK_SIZE, DayFileWriter, private_opener
from services.log.layout import NS, day_bounds_ns, day_file_path, fsync_dir, service_day
from services.log.records import StartSnapshot
from services.log.recovery import recover_unfinished

log = logging.getLogger(__name__)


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


class McapDayLog:
    """Writes the day files of one line; see ``services.log``. One thread owns it.

    ``state`` gives the snapshot a new file starts from (the daemon's ``TwinHandler``);
    ``line`` is the namespace of the keys (default ``config.id``); ``clock`` gives wall-clock
    ns (``log_time``, flush intervals).

    ``capture`` and ``executor`` (both or neither) start a new file off the caller's thread:
    ``capture()`` takes the state at once and returns what encodes it (``state.snapshot()``'s
    bytes, later); ``executor`` encodes it, writes the start snapshot and makes the file's
    start durable, while the messages logged meanwhile are held in memory and written after
    it, in order. The file's bytes are those of a start in line (only the wall-clock times
    differ); ``flush`` and ``close`` wait for the start. Tens of MB of state with the ensemble
    on would otherwise stop the caller (the daemon's worker) at every new day.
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
        capture: Callable[[], Callable[[], bytes | None]] | None = None,
        executor: Executor | None = None,
    ) -> None:
        if (capture is None) != (executor is None):
            raise ValueError("capture and executor go together (a start off the caller's thread)")
        self._capture, self._executor = capture, executor
        self._starting: Future[None] | None = None  # the start being written (executor)
        self._held: list[tuple[ChannelSpec, int, int, bytes]] = []  # logged meanwhile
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
        self._file: IO[bytes] | None = None
        self._writer: DayFileWriter | None = None
        self.path: Path | None = None
        """The file being written (after ``close``: the last one written)."""
        self.day: dt.date | None = None
        """Service day of that file."""
        self._day_start_ns = self._day_end_ns = 0
        self._provisional = False
        self._watermark_ns = 0  # latest input event time logged: the log never goes back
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
                file = open(path, "xb", opener=private_opener)  # noqa: SIM115 - owned until _close_file
                break
            except FileExistsError:
                part += 1
        self._file, self.path, self.day = file, path, day
        self._day_start_ns, self._day_end_ns = day_bounds_ns(day, self.zone)
        day_file = DayFileWriter(file, chunk_size=self.chunk_size)
        self._writer = day_file
        day_file.start(self.line, day, self.zone, part)
        # config and start state at the file's start: the service day's first instant
        now = self._clock()
        state_ns = self._state.watermark_ns
        self._add(config_channel(self.line), self._day_start_ns, now, self._config_json.encode())
        seq, start_ns = self._state.seq, self._day_start_ns
        if self._capture is not None and self._executor is not None:
            encode = self._capture()

            def start() -> None:  # on the executor; nothing else touches the file meanwhile
                data = encode()
                if data is not None:
                    day_file.add(snapshot_channel(self.line), start_ns, now,
                                 snapshot_message(StartSnapshot(seq, state_ns, data)))
                day_file.flush()
                os.fsync(file.fileno())
                fsync_dir(self.line_dir)

            self._starting = self._executor.submit(start)
            log.info("day log %s starting (state seq %d)", path, seq)
            return path
        data = self._state.snapshot()
        if data is not None:
            snapshot = snapshot_message(StartSnapshot(seq, state_ns, data))
            self._add(snapshot_channel(self.line), start_ns, now, snapshot)
        self.flush(durable=True)
        fsync_dir(self.line_dir)
        log.info("day log %s started (state seq %d)", path, seq)
        return path

    def _started(self, *, wait: bool) -> bool:
        """Whether the file's start is written (``wait``: once it is); held messages follow it.

        A start that failed fails the file like any write (``_fail``); its held messages
        are counted as dropped.
        """
        job = self._starting
        if job is None:
            return True
        if not wait and not job.done():
            return False
        self._starting = None
        held, self._held = self._held, []
        try:
            job.result()
        except OSError as exc:
            self.dropped += len(held)
            self._fail(exc)
            return True
        for channel, time_ns, arrival_ns, data in held:
            self._add(channel, time_ns, arrival_ns, data)
        return True

    def close(self) -> None:
        """Finish the current file (summary, indexes, footer) and make it durable."""
        try:
            self._close_file()
        except OSError as exc:
            self._fail(exc)

    def _close_file(self) -> None:
        self._started(wait=True)
        writer, file = self._writer, self._file
        self._writer = self._file = None
        self._unflushed_since = None
        if writer is None or file is None:
            return
        try:
            writer.finish()
            file.flush()
            os.fsync(file.fileno())
        finally:
            file.close()
        log.info("day log %s closed (%d messages)", self.path, writer.sequence)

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
        arrival = self._clock() if receive_time_ns is None else receive_time_ns
        if not self._ready(event_time_ns):
            return
        if event_time_ns is not None:
            self._watermark_ns = max(self._watermark_ns, event_time_ns)
        time_ns = self._watermark_ns if event_time_ns is None else event_time_ns
        channel = input_channel(kind, topic)
        if kind == "command":  # at any depth, and in a prefix cut short (services.bus.auth)
            payload = redact_api_keys(payload)
        data, why = strict_json_object(payload)
        if data is not None:
            why = channel_problem(channel, payload)
        if why is not None:
            self._add(raw_input_channel(self.line), time_ns, arrival,
                      raw_input_message(topic, kind, payload, why))
            return
        self._add(channel, time_ns, arrival, payload)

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
        arrival = self._clock()
        channel = output_channel(self.line, topic)
        if channel.kind == "field":
            if attachment is None:
                raise ValueError(f"field sample on {topic} without its FieldMeta attachment")
            meta = FieldMeta.model_validate_json(attachment)
            if len(payload) != 4 * meta.count:
                raise ValueError(
                    f"field sample on {topic} has {len(payload)} bytes; its FieldMeta says "
                    f"{meta.count} float32 values ({4 * meta.count} bytes)"
                )
            self._add(channel, meta.event_time_ns, arrival, field_sample_message(meta, payload))
            return
        event_time = self._state.watermark_ns if event_time_ns is None else event_time_ns
        # an invalid command is reported with its payload: any key in it is blanked
        body = redact_api_keys(payload) if channel.kind == "error" else payload
        why = channel_problem(channel, body)
        if why is not None:  # heard from outside (a recorder): kept, on the raw channel
            self._add(raw_output_channel(self.line), event_time, arrival,
                      raw_input_message(topic, channel.kind or "other", body, why))
            return
        self._add(channel, event_time, arrival, body)

    def log_raw_output(self, topic: str, payload: bytes, reason: str) -> None:
        """Keep an output heard from outside, not valid for its channel, on ``outputs/raw``.

        A field sample without its ``FieldMeta``, say: byte for byte, with ``reason``.
        """
        if not self._ready(None):
            return
        kind = output_channel(self.line, topic).kind or "other"
        self._add(raw_output_channel(self.line), self._watermark_ns, self._clock(),
                  raw_input_message(topic, kind, payload, reason))

    def log_error(self, report: ErrorReport, event_time_ns: int | None = None) -> None:
        """Log an ``ErrorReport`` published on ``lubtwin/<line>/errors``."""
        self.log_output(LineKeys(self.line).errors, report.model_dump_json().encode(),
                        event_time_ns=event_time_ns)

    def flush(self, durable: bool = True) -> None:
        """End the chunk in progress and write it out; ``durable``: ``os.fsync`` the file."""
        self._started(wait=True)
        writer, file = self._writer, self._file
        if writer is None or file is None:
            return
        try:
            writer.flush()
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
        if not self._started(wait=False):  # a start still being written: not waited for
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

    def _add(self, channel: ChannelSpec, time_ns: int, arrival_ns: int, data: bytes) -> None:
        """One message on the service-day timeline.

        ``log_time`` is the event time (never before the file's start), ``publish_time`` the
        arrival (wall clock).
        """
        if self._starting is not None and not self._started(wait=False):
            self._held.append((channel, time_ns, arrival_ns, data))
            if self._unflushed_since is None:
                self._unflushed_since = self._clock()
            return
        writer = self._writer  # after the start: a failed one abandons the file
        if writer is None:  # abandoned after a failure earlier in this call
            self.dropped += 1
            return
        try:
            writer.add(channel, max(time_ns, self._day_start_ns), arrival_ns, data)
        except OSError as exc:
            self.dropped += 1
            self._fail(exc)
            return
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
