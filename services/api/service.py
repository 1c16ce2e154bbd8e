"""The API's service layer: where the twin is read, and what the endpoints do with it.

A *source* is where the twin lives:

- ``LocalSource``: a ``Daemon`` in this process. Reads run under the daemon's state lock
  (``Daemon.read``) and copy what they need; commands go through ``Daemon.submit_command``,
  stored and applied in order with the events.
- ``ZenohSource``: a daemon elsewhere, read over Zenoh: the ``state/summary``,
  ``state/friction|lubricant/<track>/<rail>`` and ``state/snapshot`` queryables, commands
  through the ``command/lubricator`` queryable. Several API processes can serve one twin.
- ``MemorySource``: handlers held in memory, no bus (tests, notebooks).

``TwinService`` is what the routers call: it checks names and readiness, shapes the answers
(``schemas.api``) and runs what-ifs (``services.tools.whatif``) off the event loop, bounded in
number and time. Every failure is an ``ApiError`` that says what was wrong.
"""

import importlib.metadata
import json
import logging
import os
import platform
import secrets
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Literal, TypeVar

import anyio
import anyio.to_thread
import numpy as np
import numpy.typing as npt
import zenoh
from pydantic import SecretStr
from typing_extensions import override

from schemas.api import (
    API_VERSION,
    CurveInfo,
    CurveSummaryPublic,
    FieldPublic,
    LastEventPublic,
    LinePublic,
    LubricatorPublic,
    LubricatorUpdate,
    LubricatorUpdated,
    ReadyPublic,
    TrackPublic,
    VersionPublic,
    WhatIfRequest,
    WhatIfResponse,
    ZoneSummaryPublic,
)
from schemas.events import FieldMeta, LubricatorCommand
from schemas.line import LineConfig
from schemas.lubricator import Lubricator
from schemas.summary import LubricatorHealthReport
from services.api.errors import (
    ApiError,
    Conflict,
    Forbidden,
    InvalidRequest,
    NotFound,
    NotReady,
    TooBusy,
    Unauthorized,
    Unavailable,
)
from services.api.prometheus import ApiMetrics, sample_lines
from services.api.settings import ApiSettings
from services.bus.codec import decode_field, topic
from services.bus.settings import ZenohSettings
from services.core.handler import HandlerSettings, TwinHandler
from services.core.summaries import line_summary, track_summary
from services.daemon.daemon import Daemon, warm_up
from services.daemon.settings import DaemonSettings
from services.tools.whatif.engine import WhatIfEngine, WhatIfLimits
from services.tools.whatif.errors import WhatIfError, WhatIfTimeout, WhatIfTooLarge
from services.tools.whatif.runs import StateCopy
from twin.line_model import LineModel
from twin.lubricator_change import SettingsChangeError, apply_change, dose_g
from twin.model import TwinError

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.floating[Any]]
Mode = Literal["in-process", "zenoh", "memory"]
T = TypeVar("T")
JSON_DECIMALS = 6
"""Decimals of field values in JSON (the binary format is exact float32)."""


@dataclass(frozen=True)
class LiveView:
    """What the API reads of a line's state besides fields; copied, never shared."""

    seq: int
    watermark_ns: int
    last_event_id: str | None
    counters: dict[str, int]
    settings: dict[str, Lubricator]
    health: dict[str, dict[str, object]]


@dataclass(frozen=True)
class RailField:
    """A rail's fields as the twin holds them, full length, track chainage order."""

    seq: int
    event_time_ns: int
    mu: FloatArray
    lubricant_mg: FloatArray


def _view(handler: TwinHandler) -> LiveView:
    return LiveView(
        seq=handler.seq,
        watermark_ns=handler.watermark_ns,
        last_event_id=handler.last_event_id,
        counters=asdict(handler.counters),
        settings=dict(handler.model.settings),
        health=handler.lubricator_health(),
    )


def _rail_field(handler: TwinHandler, track: str, rail: str) -> RailField:
    return RailField(
        seq=handler.seq,
        event_time_ns=handler.watermark_ns,
        mu=handler.model.mu_field(track, rail),
        lubricant_mg=np.array(handler.model.rail_mg(track, rail)),
    )


def _authorise(key: SecretStr | None, command: LubricatorCommand) -> str | None:
    """None if ``command`` carries the configured key, else why it is refused."""
    if key is None:
        return "commands are disabled: no command key is configured"
    if command.api_key is None or not secrets.compare_digest(
        command.api_key.encode(), key.get_secret_value().encode()
    ):
        return "command refused: wrong or missing api_key"
    return None


class TwinSource(ABC):
    """Where the twin lives; every method may block and is called off the event loop."""

    mode: ClassVar[Mode]

    def __init__(self, line_ids: list[str]) -> None:
        self.line_ids = line_ids

    def open(self) -> None:  # noqa: B027 - most sources have nothing to open
        """Connect, start or warm up (blocking); called once before serving, idempotent."""

    def close(self) -> None:  # noqa: B027
        """Release what ``open`` took."""

    def bus(self) -> zenoh.Session | None:
        """The open Zenoh session the twin's outputs can be subscribed on (None: no bus)."""
        return None

    @abstractmethod
    def readiness(self) -> str | None:
        """None when ready (JIT warmed up, state loaded or reachable), else why not."""

    @abstractmethod
    def line_model(self, line: str) -> LineModel:
        """The line's model (geometry, lubricators, traffic); only once ready."""

    @property
    @abstractmethod
    def command_key(self) -> SecretStr | None:
        """The configured key that authorises mutations (None: mutations disabled)."""

    @property
    @abstractmethod
    def handler_settings(self) -> HandlerSettings:
        """The event-time windows of the twin's handler, for what-if copies."""

    @abstractmethod
    def summary(self, line: str) -> dict[str, Any]:
        """The line summary (``schemas.summary.SummaryMessage``)."""

    @abstractmethod
    def view(self, line: str) -> LiveView:
        """Sequence number, watermark, counters, settings and health."""

    @abstractmethod
    def field(self, line: str, track: str, rail: str) -> RailField:
        """A rail's current fields."""

    @abstractmethod
    def state_copy(self, line: str) -> StateCopy:
        """An exact snapshot of the current state, for a what-if."""

    @abstractmethod
    def command(self, line: str, command: LubricatorCommand) -> dict[str, Any]:
        """Store and apply a command; ``{"accepted": True, "seq": n}`` or a reason."""


class _SnapshotCache:
    """The newest snapshot of a line by sequence number (one entry per line)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: dict[str, StateCopy] = {}

    def get(self, line: str, seq: int, watermark_ns: int) -> StateCopy | None:
        with self._lock:
            found = self._items.get(line)
        if found is not None and (found.seq, found.watermark_ns) == (seq, watermark_ns):
            return found
        return None

    def put(self, line: str, state: StateCopy) -> None:
        with self._lock:
            self._items[line] = state


class MemorySource(TwinSource):
    """Handlers held in memory: reads and commands under one lock (tests, notebooks)."""

    mode = "memory"

    def __init__(
        self,
        handlers: dict[str, TwinHandler],
        command_key: str | None = None,
        handler_settings: HandlerSettings | None = None,
    ) -> None:
        super().__init__(sorted(handlers))
        self.handlers = handlers
        self.lock = threading.Lock()
        self._key = SecretStr(command_key) if command_key is not None else None
        self._handler_settings = handler_settings or HandlerSettings()

    @override
    def readiness(self) -> str | None:
        return None

    @override
    def line_model(self, line: str) -> LineModel:
        return self.handlers[line].model.line

    @property
    @override
    def command_key(self) -> SecretStr | None:
        return self._key

    @property
    @override
    def handler_settings(self) -> HandlerSettings:
        return self._handler_settings

    def _read(self, line: str, reader: Callable[[TwinHandler], T]) -> T:
        with self.lock:
            return reader(self.handlers[line])

    @override
    def summary(self, line: str) -> dict[str, Any]:
        def read(handler: TwinHandler) -> dict[str, Any]:
            tracks = {t: track_summary(handler, t) for t in handler.model.line.geometry}
            return line_summary(handler, tracks)

        return self._read(line, read)

    @override
    def view(self, line: str) -> LiveView:
        return self._read(line, _view)

    @override
    def field(self, line: str, track: str, rail: str) -> RailField:
        return self._read(line, lambda h: _rail_field(h, track, rail))

    @override
    def state_copy(self, line: str) -> StateCopy:
        return self._read(line, lambda h: StateCopy(h.seq, h.watermark_ns, h.snapshot()))

    @override
    def command(self, line: str, command: LubricatorCommand) -> dict[str, Any]:
        refused = _authorise(self._key, command)
        if refused is not None:
            return {"accepted": False, "reason": refused}
        stored = command.model_copy(update={"api_key": None})
        with self.lock:
            handler = self.handlers[line]
            out = handler.handle(stored)
            if out.accepted:
                return {"accepted": True, "seq": handler.seq}
            reason = out.errors[0].reason if out.errors else "duplicate"
            return {"accepted": False, "reason": reason}


class LocalSource(TwinSource):
    """A ``Daemon`` in this process.

    With ``owns=True`` (``LocalSource.create``) ``open`` starts the daemon and ``close``
    stops it; otherwise whoever made the daemon runs it (``lubtwin daemon --http``).
    """

    mode = "in-process"

    def __init__(self, daemon: Daemon, *, owns: bool = False) -> None:
        super().__init__([c.id for c in daemon.configs])
        self.daemon = daemon
        self.owns = owns
        self._snapshots = _SnapshotCache()
        self._open_lock = threading.Lock()
        self._started = False

    @classmethod
    def create(cls, settings: DaemonSettings, configs: list[LineConfig]) -> "LocalSource":
        """A source that starts and stops its own daemon."""
        return cls(Daemon(settings, configs), owns=True)

    @override
    def open(self) -> None:
        with self._open_lock:
            if self.owns and not self._started:
                self.daemon.start()
                self._started = True

    @override
    def close(self) -> None:
        with self._open_lock:
            if self.owns and self._started:
                self.daemon.stop()
                self._started = False

    @override
    def bus(self) -> zenoh.Session | None:
        return self.daemon.session

    @override
    def readiness(self) -> str | None:
        if self.daemon.ready.is_set():
            return None
        return "the daemon is loading its state and warming up the JIT"

    @override
    def line_model(self, line: str) -> LineModel:
        return self.daemon.lines[line].line

    @property
    @override
    def command_key(self) -> SecretStr | None:
        return self.daemon.settings.command_key

    @property
    @override
    def handler_settings(self) -> HandlerSettings:
        settings = self.daemon.settings
        return HandlerSettings(
            reorder_window_s=settings.reorder_window_s, dispense_wait_s=settings.dispense_wait_s
        )

    @override
    def summary(self, line: str) -> dict[str, Any]:
        runtime = self.daemon.lines[line]
        return self.daemon.read(line, lambda h: line_summary(h, dict(runtime.track_summaries)))

    @override
    def view(self, line: str) -> LiveView:
        return self.daemon.read(line, _view)

    @override
    def field(self, line: str, track: str, rail: str) -> RailField:
        return self.daemon.read(line, lambda h: _rail_field(h, track, rail))

    @override
    def state_copy(self, line: str) -> StateCopy:
        seq, watermark = self.daemon.read(line, lambda h: (h.seq, h.watermark_ns))
        found = self._snapshots.get(line, seq, watermark)
        if found is not None:
            return found
        state = self.daemon.read(line, lambda h: StateCopy(h.seq, h.watermark_ns, h.snapshot()))
        self._snapshots.put(line, state)
        return state

    @override
    def command(self, line: str, command: LubricatorCommand) -> dict[str, Any]:
        try:
            return self.daemon.submit_command(line, command)
        except TimeoutError:
            raise Unavailable(
                f"the daemon did not apply command {command.command_id} in time; it may be "
                "stopping or overloaded"
            ) from None


class ZenohSource(TwinSource):
    """A daemon elsewhere, read over Zenoh (``lubtwin api --connect ENDPOINT``)."""

    mode = "zenoh"

    def __init__(
        self,
        zenoh_settings: ZenohSettings,
        configs: list[LineConfig],
        settings: ApiSettings | None = None,
    ) -> None:
        super().__init__([c.id for c in configs])
        self.zenoh_settings = zenoh_settings
        self.configs = configs
        self.settings = settings or ApiSettings()
        self.session: zenoh.Session | None = None
        self._lines: dict[str, LineModel] = {}
        self._open_lock = threading.Lock()
        self._handlers: dict[str, tuple[int, TwinHandler]] = {}  # line -> (seq, restored)
        self._handlers_lock = threading.Lock()
        self._reachable_until = 0.0

    @override
    def open(self) -> None:
        with self._open_lock:
            if self.session is not None:
                return
            lines = {c.id: LineModel(c) for c in self.configs}
            for line in lines.values():
                warm_up(line)
            self.session = zenoh.open(self.zenoh_settings.zenoh_config())
            self._lines = lines

    @override
    def close(self) -> None:
        with self._open_lock:
            if self.session is not None:
                self.session.close()  # type: ignore[no-untyped-call]
                self.session = None

    @override
    def bus(self) -> zenoh.Session | None:
        return self.session

    @override
    def readiness(self) -> str | None:
        if self.session is None or not self._lines:
            return "connecting to Zenoh and warming up the JIT"
        if time.monotonic() < self._reachable_until:
            return None
        session = self.session
        for line in self.line_ids:
            # the daemon declares its token once it has loaded the state and warmed up
            key = topic(line, "daemon")
            timeout = min(1.0, self.settings.zenoh_timeout_s)
            tokens = [r for r in session.liveliness().get(key, timeout=timeout) if r.ok]
            if not tokens:
                return f"no daemon serves line {line!r} (no liveliness token {key})"
        self._reachable_until = time.monotonic() + 2.0
        return None

    @override
    def line_model(self, line: str) -> LineModel:
        return self._lines[line]

    @property
    @override
    def command_key(self) -> SecretStr | None:
        return self.settings.command_key

    @property
    @override
    def handler_settings(self) -> HandlerSettings:
        return HandlerSettings(
            reorder_window_s=self.settings.reorder_window_s,
            dispense_wait_s=self.settings.dispense_wait_s,
        )

    # ----- queries -----------------------------------------------------------------------
    def _replies(
        self, key: str, payload: bytes | None = None, timeout_s: float | None = None
    ) -> list[zenoh.Reply]:
        session = self.session
        if session is None:
            raise NotReady("the API is not connected to Zenoh yet")
        timeout = self.settings.zenoh_timeout_s if timeout_s is None else timeout_s
        try:
            if payload is None:
                return list(session.get(key, timeout=timeout))
            return list(session.get(key, payload=payload, timeout=timeout))
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own error types
            raise Unavailable(f"the Zenoh query on {key} failed: {exc}") from None

    def _ok(self, key: str) -> list[zenoh.Sample]:
        samples = [r.ok for r in self._replies(key) if r.ok is not None]
        if not samples:
            raise Unavailable(
                f"no daemon answered on {key} within {self.settings.zenoh_timeout_s:g} s"
            )
        return samples

    @override
    def summary(self, line: str) -> dict[str, Any]:
        sample = self._ok(topic(line, "state", "summary"))[0]
        summary: dict[str, Any] = json.loads(sample.payload.to_bytes())
        return summary

    def _snapshot(self, line: str) -> tuple[int, bytes]:
        sample = self._ok(topic(line, "state", "snapshot"))[0]
        meta = {} if sample.attachment is None else json.loads(sample.attachment.to_bytes())
        return int(meta.get("seq", -1)), sample.payload.to_bytes()

    def _handler(self, line: str) -> tuple[TwinHandler, bytes]:
        seq, data = self._snapshot(line)
        with self._handlers_lock:
            found = self._handlers.get(line)
        if found is not None and found[0] == seq and seq >= 0:
            return found[1], data
        try:
            handler = TwinHandler.restore(self._lines[line], data, self.handler_settings)
        except TwinError as exc:
            raise Unavailable(
                f"the daemon's state of line {line} does not fit this API's config of it: {exc}"
            ) from None
        with self._handlers_lock:
            self._handlers[line] = (handler.seq, handler)
        return handler, data

    @override
    def view(self, line: str) -> LiveView:
        handler, _ = self._handler(line)
        return _view(handler)

    @override
    def field(self, line: str, track: str, rail: str) -> RailField:
        samples = self._ok(topic(line, "state", "*", track, rail))
        values: dict[str, tuple[FieldMeta, FloatArray]] = {}
        for sample in samples:
            if sample.attachment is None:
                continue
            meta, array = decode_field(sample.payload.to_bytes(), sample.attachment.to_bytes())
            values[meta.quantity] = (meta, array)
        if set(values) != {"mu", "lubricant_mg"}:
            raise Unavailable(f"the daemon gave incomplete fields for {line}/{track}/{rail}")
        meta = values["mu"][0]
        return RailField(meta.seq, meta.event_time_ns, values["mu"][1], values["lubricant_mg"][1])

    @override
    def state_copy(self, line: str) -> StateCopy:
        handler, data = self._handler(line)
        return StateCopy(handler.seq, handler.watermark_ns, data)

    @override
    def command(self, line: str, command: LubricatorCommand) -> dict[str, Any]:
        key = topic(line, "command", "lubricator")
        replies = self._replies(
            key, command.model_dump_json().encode(), self.settings.command_timeout_s
        )
        for reply in replies:
            if reply.ok is not None:
                body = reply.ok.payload
            elif reply.err is not None:
                body = reply.err.payload
            else:
                continue
            answer: dict[str, Any] = json.loads(body.to_bytes())
            return answer
        raise Unavailable(f"no daemon answered the command on {key}")


# ----- the service ----------------------------------------------------------------------


def package_version(name: str) -> str:
    """Installed version of a distribution, or 'unknown'."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


class TwinService:
    """What the endpoints do; thread-safe, blocking methods run off the event loop."""

    def __init__(self, source: TwinSource, settings: ApiSettings | None = None) -> None:
        self.source = source
        self.settings = settings or ApiSettings()
        self.metrics = ApiMetrics()
        self._engines: dict[str, WhatIfEngine] = {}
        self._engines_lock = threading.Lock()
        self._copies: dict[str, tuple[StateCopy, float]] = {}  # line -> (copy, taken at)
        self._copies_lock = threading.Lock()
        self._whatif_limiter: anyio.CapacityLimiter | None = None
        self._whatif_inflight = 0
        self.open_error: str | None = None

    # ----- life cycle ------------------------------------------------------------------
    def open(self) -> None:
        """Open the source (blocking); a failure is kept and reported by readiness."""
        try:
            self.source.open()
        except Exception as exc:  # noqa: BLE001 - reported by /ready and logged
            self.open_error = f"the twin could not be opened: {exc}"
            log.exception("opening the twin source failed")

    # ----- service ---------------------------------------------------------------------
    def readiness(self) -> ReadyPublic:
        """Ready only after the JIT warm-up and the state load."""
        reason = self.open_error or self.source.readiness()
        return ReadyPublic(
            ready=reason is None, reason=reason, mode=self.source.mode,
            lines=list(self.source.line_ids),
        )

    def version(self) -> VersionPublic:
        """Build and version information."""
        return VersionPublic(
            name="lubtwin",
            version=package_version("lubtwin"),
            api_version=API_VERSION,
            mode=self.source.mode,
            build_commit=os.environ.get("LUBTWIN_BUILD_COMMIT") or None,
            python=platform.python_version(),
            numba=package_version("numba"),
            numpy=np.__version__,
            fastapi=package_version("fastapi"),
            zenoh=package_version("eclipse-zenoh"),
            lines=list(self.source.line_ids),
        )

    def require_ready(self) -> None:
        """``NotReady`` (503) unless the twin is ready."""
        reason = self.open_error or self.source.readiness()
        if reason is not None:
            raise NotReady(f"the twin is not ready: {reason}", headers={"Retry-After": "1"})

    def _line(self, line: str) -> LineModel:
        if line not in self.source.line_ids:
            raise NotFound(f"unknown line {line!r}, expected one of {self.source.line_ids}")
        self.require_ready()
        return self.source.line_model(line)

    def _track(self, model: LineModel, track: str) -> None:
        if track not in model.geometry:
            raise NotFound(
                f"line {model.id} has no track {track!r}, expected one of {sorted(model.geometry)}"
            )

    # ----- lines and state ---------------------------------------------------------------
    def lines(self) -> list[LinePublic]:
        """Every served line."""
        return [self.line(line) for line in self.source.line_ids]

    def line(self, line: str) -> LinePublic:
        """A line's tracks, curves and lubricators, and where its state stands."""
        model = self._line(line)
        view = self.source.view(line)
        config = model.config
        tracks = []
        for track_id, geometry in model.geometry.items():
            tracks.append(TrackPublic(
                id=track_id,
                length_m=geometry.length_m,
                segment_length_m=geometry.dx_m,
                n_segments=geometry.n_segments,
                curves=[
                    CurveInfo(
                        id=c.id, start_m=c.start_m, end_m=c.end_m, radius_m=c.radius_m,
                        outer_rail=c.outer_rail,
                    )
                    for c in geometry.curves
                ],
                lubricators=sorted(
                    lub.id for lub in model.lubricators.values() if lub.track == track_id
                ),
            ))
        return LinePublic(
            id=line, name=config.name, time_zone=config.traffic.time_zone,
            consists=[c.id for c in config.consists], tracks=tracks, seq=view.seq,
            event_time_ns=view.watermark_ns,
        )

    def state(self, line: str) -> dict[str, Any]:
        """The line summary: per track curves and zones, lubricator health, counters."""
        self._line(line)
        return self.source.summary(line)

    def curves(self, line: str, track: str | None) -> list[CurveSummaryPublic]:
        """Per-curve summaries over the outer rails, optionally of one track."""
        model = self._line(line)
        if track is not None:
            self._track(model, track)
        summary = self.source.summary(line)
        return [
            CurveSummaryPublic.model_validate(curve)
            for track_id, figures in summary["tracks"].items()
            if track is None or track_id == track
            for curve in figures["curves"]
        ]

    def zones(
        self, line: str, track: str | None, lubricator: str | None
    ) -> list[ZoneSummaryPublic]:
        """Per-lubricator zone summaries, optionally of one track or one lubricator."""
        model = self._line(line)
        if track is not None:
            self._track(model, track)
        if lubricator is not None and lubricator not in model.lubricators:
            raise NotFound(self._unknown_lubricator(model, lubricator))
        summary = self.source.summary(line)
        return [
            ZoneSummaryPublic.model_validate(zone)
            for track_id, figures in summary["tracks"].items()
            if track is None or track_id == track
            for zone in figures["zones"]
            if lubricator is None or zone["lubricator"] == lubricator
        ]

    def last_event(self, line: str) -> LastEventPublic:
        """The newest applied event and the sequence number."""
        self._line(line)
        view = self.source.view(line)
        return LastEventPublic(
            line=line, seq=view.seq, event_time_ns=view.watermark_ns,
            last_event_id=view.last_event_id,
        )

    def field(
        self, line: str, track: str, rail: str, start_m: float | None, end_m: float | None
    ) -> tuple[FieldMeta, RailField, slice]:
        """A rail's fields over ``[start_m, end_m)`` (default the whole track)."""
        model = self._line(line)
        self._track(model, track)
        geometry = model.geometry[track]
        dx, n = geometry.dx_m, geometry.n_segments
        length = n * dx
        lo_m = 0.0 if start_m is None else start_m
        hi_m = length if end_m is None else min(end_m, length)
        if lo_m >= length:
            raise InvalidRequest(
                f"start_m {lo_m} lies at or beyond the end of track {track} ({length:g} m)",
                loc=["query", "start_m"],
            )
        if hi_m <= lo_m:
            raise InvalidRequest(
                f"end_m ({end_m}) must be greater than start_m ({lo_m})", loc=["query", "end_m"],
            )
        lo = int(lo_m // dx)
        hi = min(n, max(lo + 1, int(-(-hi_m // dx))))
        values = self.source.field(line, track, rail)
        meta = FieldMeta(
            line=line, track=track, rail=rail,
            quantity="mu", first_chainage_m=lo * dx, segment_length_m=dx, count=hi - lo,
            seq=values.seq, event_time_ns=values.event_time_ns,
        )
        return meta, values, slice(lo, hi)

    def field_json(
        self, meta: FieldMeta, values: RailField, span: slice, quantity: str | None
    ) -> FieldPublic:
        """The JSON form of ``field``'s answer (values rounded to 1e-6)."""

        def listed(array: FloatArray) -> list[float]:
            rounded: list[float] = np.round(array[span].astype(np.float64), JSON_DECIMALS).tolist()
            return rounded

        return FieldPublic(
            line=meta.line, track=meta.track, rail=meta.rail, seq=meta.seq,
            event_time_ns=meta.event_time_ns, first_chainage_m=meta.first_chainage_m,
            segment_length_m=meta.segment_length_m, count=meta.count,
            mu=listed(values.mu) if quantity in (None, "mu") else None,
            lubricant_mg=(
                listed(values.lubricant_mg) if quantity in (None, "lubricant_mg") else None
            ),
        )

    # ----- lubricators -----------------------------------------------------------------
    @staticmethod
    def _unknown_lubricator(model: LineModel, lubricator: str) -> str:
        known = sorted(model.lubricators)
        more = f" ({len(known)} in all)" if len(known) > 30 else ""
        return f"line {model.id} has no lubricator {lubricator!r}, expected one of {known[:30]}{more}"

    def lubricators(self, line: str) -> list[LubricatorPublic]:
        """Every lubricator with its settings and health."""
        self._line(line)
        view = self.source.view(line)
        return [self._lubricator_public(view, lub_id) for lub_id in sorted(view.settings)]

    def lubricator(self, line: str, lubricator: str) -> LubricatorPublic:
        """One lubricator."""
        model = self._line(line)
        if lubricator not in model.lubricators:
            raise NotFound(self._unknown_lubricator(model, lubricator))
        return self._lubricator_public(self.source.view(line), lubricator)

    @staticmethod
    def _lubricator_public(view: LiveView, lub_id: str) -> LubricatorPublic:
        lub = view.settings[lub_id]
        return LubricatorPublic(
            id=lub.id, track=lub.track, chainage_m=lub.chainage_m, rails=list(lub.rails),
            applicator_length_m=lub.applicator_length_m, controller=lub.controller,
            enabled=lub.enabled, dose_g=dose_g(lub),
            health=LubricatorHealthReport.model_validate(view.health[lub_id]),
        )

    def check_api_key(self, given: str | None) -> None:
        """Authorise a mutation: 401 without a key, 403 with a wrong one or none configured."""
        configured = self.source.command_key
        if configured is None:
            raise Forbidden(
                "mutations are disabled: the twin has no API key configured "
                "(set LUBTWIN_COMMAND_KEY for the daemon and the API)"
            )
        if not given:
            raise Unauthorized(
                "this request changes the twin: send the API key in the X-API-Key header",
                headers={"WWW-Authenticate": "ApiKey"},
            )
        if not secrets.compare_digest(given.encode(), configured.get_secret_value().encode()):
            raise Forbidden("wrong API key in the X-API-Key header")

    def update_lubricator(
        self, line: str, lubricator: str, update: LubricatorUpdate, api_key: str | None
    ) -> LubricatorUpdated:
        """Change a lubricator's settings through the daemon's command path, in order."""
        model = self._line(line)
        if lubricator not in model.lubricators:
            raise NotFound(self._unknown_lubricator(model, lubricator))
        self.check_api_key(api_key)
        view = self.source.view(line)
        try:
            changed = apply_change(view.settings[lubricator], update, ("body",))
        except SettingsChangeError as exc:
            raise InvalidRequest(exc.message, loc=list(exc.loc)) from None
        key = self.source.command_key
        assert key is not None
        command = LubricatorCommand(
            command_id=update.command_id or f"api-{uuid.uuid4().hex}",
            time_ns=view.watermark_ns,  # "now" in event time: never moves the watermark
            lubricator=lubricator,
            controller=changed.controller,
            enabled=update.enabled,
            api_key=key.get_secret_value(),
        )
        answer = self.source.command(line, command)
        self._forget_copy(line)  # the next what-if sees the new settings
        if not answer.get("accepted"):
            reason = str(answer.get("reason", "refused"))
            if reason == "duplicate":
                raise Conflict(
                    f"command {command.command_id} was already applied; use a new command_id"
                )
            raise Conflict(f"the twin refused the command: {reason}")
        return LubricatorUpdated(
            command_id=command.command_id,
            seq=int(answer["seq"]),
            lubricator=self._lubricator_public(self.source.view(line), lubricator),
        )

    # ----- what-if ---------------------------------------------------------------------
    def engine(self, line: str) -> WhatIfEngine:
        """The what-if engine of a line (one per line, created on first use)."""
        with self._engines_lock:
            engine = self._engines.get(line)
            if engine is None:
                limits = WhatIfLimits(
                    max_passages=self.settings.whatif_max_passages,
                    time_budget_s=self.settings.whatif_time_budget_s,
                    cache_entries=self.settings.whatif_cache_entries,
                )
                engine = WhatIfEngine(
                    self.source.line_model(line), self.source.handler_settings, limits
                )
                self._engines[line] = engine
            return engine

    def state_copy(self, line: str) -> StateCopy:
        """A copy of the live state for a what-if, reused for ``whatif_state_max_age_s``.

        Under a stream of events every event makes a new state; reusing a copy for a few
        seconds keeps the baseline cache useful (the answer names the ``seq`` it ran on).
        """
        now = time.monotonic()
        with self._copies_lock:
            found = self._copies.get(line)
        if found is not None and now - found[1] <= self.settings.whatif_state_max_age_s:
            return found[0]
        state = self.source.state_copy(line)
        with self._copies_lock:
            self._copies[line] = (state, now)
        return state

    def _forget_copy(self, line: str) -> None:
        with self._copies_lock:
            self._copies.pop(line, None)

    def _run_whatif(self, line: str, request: WhatIfRequest, deadline: float) -> WhatIfResponse:
        engine = self.engine(line)
        state = self.state_copy(line)
        try:
            return engine.run(state, request, deadline=deadline)
        except WhatIfTimeout as exc:
            raise Unavailable(exc.message, code=exc.code, headers={"Retry-After": "5"}) from None
        except WhatIfTooLarge as exc:
            raise InvalidRequest(exc.message, loc=["body", *exc.loc], code=exc.code) from None
        except WhatIfError as exc:
            loc = ["body", *exc.loc] if exc.loc else None
            raise InvalidRequest(exc.message, loc=loc, code=exc.code) from None

    async def whatif(self, line: str, request: WhatIfRequest) -> WhatIfResponse:
        """Run a what-if in a worker thread; at most ``whatif_concurrency`` at once."""
        started = time.perf_counter()
        deadline = time.monotonic() + self.settings.whatif_time_budget_s
        outcome = "error"
        try:
            await anyio.to_thread.run_sync(self._line, line)
            limit = self.settings.whatif_concurrency + self.settings.whatif_queue
            if self._whatif_inflight >= limit:
                raise TooBusy(
                    f"{self._whatif_inflight} what-ifs are running or waiting, the most this "
                    "server takes; retry shortly", headers={"Retry-After": "2"},
                )
            if self._whatif_limiter is None:
                self._whatif_limiter = anyio.CapacityLimiter(self.settings.whatif_concurrency)
            self._whatif_inflight += 1
            try:
                response = await anyio.to_thread.run_sync(
                    self._run_whatif, line, request, deadline, limiter=self._whatif_limiter
                )
            finally:
                self._whatif_inflight -= 1
            outcome = "cached" if response.baseline_cached else "ok"
            response.elapsed_ms = (time.perf_counter() - started) * 1000.0
            return response
        except ApiError as exc:
            outcome = exc.code
            raise
        finally:
            self.metrics.whatif.observe(time.perf_counter() - started, line, outcome)
            self.metrics.whatif_requests.inc(line, outcome)

    # ----- metrics ---------------------------------------------------------------------
    def metrics_text(self) -> str:
        """Prometheus text exposition: twin counters per line and latency histograms."""
        ready = self.open_error is None and self.source.readiness() is None
        lines = sample_lines(
            "lubtwin_ready", "1 when the twin is ready (JIT warmed up, state loaded).",
            "gauge", [({}, 1.0 if ready else 0.0)],
        )
        views: dict[str, LiveView] = {}
        if ready:
            for line in self.source.line_ids:
                try:
                    views[line] = self.source.view(line)
                except ApiError:
                    log.warning("metrics: line %s could not be read", line)
        counters = (
            ("lubtwin_events_accepted_total", "accepted", "Events and commands accepted."),
            ("lubtwin_events_rejected_total", "rejected", "Messages rejected as invalid."),
            ("lubtwin_events_duplicate_total", "duplicates", "Duplicate events ignored."),
            ("lubtwin_passages_applied_total", "passages_applied", "Passages applied."),
            ("lubtwin_passages_reapplied_total", "reapplied", "Passages re-applied (roll-back)."),
            ("lubtwin_dispenses_late_total", "late_dispenses", "Dispenses applied late."),
            ("lubtwin_dispenses_orphan_total", "orphan_dispenses", "Dispenses whose train never came."),
            ("lubtwin_passages_late_total", "late_passages", "Passages applied late."),
        )
        for name, key, text in counters:
            lines += sample_lines(
                name, text, "counter",
                [({"line": line}, float(v.counters[key])) for line, v in views.items()],
            )
        lines += sample_lines(
            "lubtwin_state_seq", "Sequence number of the current state.", "gauge",
            [({"line": line}, float(v.seq)) for line, v in views.items()],
        )
        lines += sample_lines(
            "lubtwin_event_time_seconds", "Watermark: latest event time seen (s since epoch).",
            "gauge", [({"line": line}, v.watermark_ns / 1e9) for line, v in views.items()],
        )
        lines += self.metrics.http.render()
        lines += self.metrics.whatif.render()
        lines += self.metrics.whatif_requests.render()
        return "\n".join(lines) + "\n"

