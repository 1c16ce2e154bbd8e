"""``LocalSource``: a ``Daemon`` in this process.

Reads run under the daemon's state lock (``Daemon.read``) and copy what they need; commands
go through ``Daemon.submit_command``, stored and applied in order with the events.
"""

import threading
from typing import Any

import zenoh
from pydantic import SecretStr
from typing_extensions import override

from schemas.alarms import AlarmState
from schemas.events import LubricatorCommand
from schemas.line import LineConfig
from schemas.measurements import ResidualsState
from services.api.errors import Unavailable
from services.api.prometheus import EventMetrics, sample_lines
from services.api.sources.base import LiveView, RailField, TwinSource, copy_state, live_view, rail_field
from services.core.handler import HandlerSettings
from services.core.summaries import line_summary, residuals_state
from services.daemon.daemon import Daemon, EventTiming
from services.daemon.settings import DaemonSettings
from services.daemon.startup import handler_settings
from services.tools.whatif.runs import StateCopy
from twin.line_model import LineModel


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
        self._events = EventMetrics()
        daemon.timing_observers.append(self._observe)

    def _observe(self, timing: EventTiming) -> None:
        self._events.observe(timing.line, timing.kind, timing.outcome, timing.handling_s, timing.lag_s)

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
    def event_metrics(self) -> list[str]:
        dropped = sample_lines(
            "lubtwin_inbound_dropped_total",
            "Bus messages dropped because the daemon's inbound queue stayed full.", "counter",
            [({"line": line}, float(n)) for line, n in sorted(self.daemon.inbound_dropped.items())],
        )
        return self._events.render() + dropped

    @override
    def readiness(self, line: str | None = None) -> str | None:
        if self.daemon.ready.is_set():
            return None
        return "the daemon is loading its state and warming up the JIT"

    @override
    def fault(self) -> str | None:
        why = self.daemon.storage_fault
        return None if why is None else f"the daemon cannot store events: {why}"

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
        return handler_settings(self.daemon.settings)

    @override
    def summary(self, line: str) -> dict[str, Any]:
        runtime = self.daemon.lines[line]
        return self.daemon.read(
            line, lambda h: line_summary(h, dict(runtime.track_summaries), runtime.alarms)
        )

    @override
    def alarms(self, line: str) -> AlarmState:
        runtime = self.daemon.lines[line]
        if runtime.alarms is None:
            raise Unavailable(f"line {line} has no alarm monitor yet")
        monitor = runtime.alarms
        return self.daemon.read(line, monitor.state)

    @override
    def residuals(self, line: str, track: str | None, limit: int) -> ResidualsState:
        return self.daemon.read(line, lambda h: residuals_state(h, track, limit))

    @override
    def view(self, line: str) -> LiveView:
        return self.daemon.read(line, live_view)

    @override
    def field(self, line: str, track: str, rail: str) -> RailField:
        return self.daemon.read(line, lambda h: rail_field(h, track, rail))

    @override
    def state_copy(self, line: str) -> StateCopy:
        seq, watermark = self.daemon.read(line, lambda h: (h.seq, h.watermark_ns))
        found = self._snapshots.get(line, seq, watermark)
        if found is not None:
            return found
        state = self.daemon.read(line, copy_state)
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
