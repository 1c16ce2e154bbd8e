"""``MemorySource``: handlers held in memory, no bus (tests, notebooks)."""

import threading
from collections.abc import Callable
from typing import Any, TypeVar

from pydantic import SecretStr
from typing_extensions import override

from schemas.alarms import AlarmState
from schemas.events import LubricatorCommand
from schemas.measurements import ResidualsState
from services.api.sources.base import LiveView, RailField, TwinSource, copy_state, live_view, rail_field
from services.core.alarms import AlarmMonitor
from services.core.handler import HandlerSettings, TwinHandler
from services.core.summaries import line_summary, residuals_state, track_summary
from services.tools.whatif.runs import StateCopy
from twin.line_model import LineModel

T = TypeVar("T")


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
    def readiness(self, line: str | None = None) -> str | None:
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
    def alarms(self, line: str) -> AlarmState:
        # no monitor runs beside a memory source: what the state holds now, evaluated afresh
        # (a flange alarm needs flange_passages evaluations, so only adhesion ones show)
        def read(handler: TwinHandler) -> AlarmState:
            monitor = AlarmMonitor(line, handler.model.line.config.alarms)
            monitor.start(handler)
            return monitor.state(handler)

        return self._read(line, read)

    @override
    def residuals(self, line: str, track: str | None, limit: int) -> ResidualsState:
        return self._read(line, lambda h: residuals_state(h, track, limit))

    @override
    def view(self, line: str) -> LiveView:
        return self._read(line, live_view)

    @override
    def field(self, line: str, track: str, rail: str) -> RailField:
        return self._read(line, lambda h: rail_field(h, track, rail))

    @override
    def state_copy(self, line: str) -> StateCopy:
        return self._read(line, copy_state)

    @override
    def command(self, line: str, command: LubricatorCommand) -> dict[str, Any]:
        if self._key is None:
            return {"accepted": False, "reason": "commands are disabled: no command key is configured"}
        with self.lock:
            handler = self.handlers[line]
            out = handler.handle(command)
            if out.accepted:
                return {"accepted": True, "seq": handler.seq}
            reason = out.errors[0].reason if out.errors else "duplicate"
            return {"accepted": False, "reason": reason}
