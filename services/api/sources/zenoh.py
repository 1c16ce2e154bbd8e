"""``ZenohSource``: a daemon elsewhere, read over Zenoh (``lubtwin api --connect ENDPOINT``).

Reads go to the daemon's ``state/summary``, ``state/friction|lubricant/<track>/<rail>`` and
``state/snapshot`` queryables, commands to ``command/lubricator``, all through
``services.bus.client.TwinClient``; several API processes can serve one twin.

Only answers from the session holding the line's liveliness token count (the client's
check); the source is ready only when that one holder answers a state query, so a token
alone (a rogue's, or a hung process's) does not make it ready, and two holders are "two
daemons claim line X" (503, not ready). Answers dropped from other sessions are counted in
``lubtwin_foreign_answers_total``.
"""

import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np
import zenoh
from pydantic import SecretStr, ValidationError
from typing_extensions import override

from schemas.alarms import AlarmState
from schemas.events import LubricatorCommand
from schemas.line import LineConfig
from schemas.measurements import ResidualsState
from schemas.summary import SummaryMessage
from services.api.errors import NotReady, Unavailable
from services.api.prometheus import sample_lines
from services.api.settings import ApiSettings
from services.api.sources.base import LiveView, RailField, TwinSource, live_view
from services.bus.auth import sign_command
from services.bus.client import BusClientError, NoAnswer, NotServed, TwinClient, TwoDaemons
from services.bus.settings import ZenohSettings
from services.core.handler import HandlerSettings, TwinHandler
from services.core.state_codec import StateError, restore_handler
from services.daemon.daemon import warm_up
from services.tools.whatif.runs import StateCopy
from twin.line_model import LineModel

READY_FOR_S = 2.0
"""How long a successful liveliness check counts before asking again (s)."""


class ZenohSource(TwinSource):
    """A daemon elsewhere, read over Zenoh (module docs)."""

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
        self._reachable_until: dict[str, float] = {}  # per line: reachable until (monotonic s)
        # per line: answers dropped because another session than the token holder sent them
        self.foreign_answers: dict[str, int] = {c.id: 0 for c in configs}
        self._foreign_lock = threading.Lock()

    @override
    def open(self) -> None:
        with self._open_lock:
            if self.session is not None:
                return
            lines = {c.id: LineModel(c) for c in self.configs}
            # the JIT is compiled once per process: one line warms it. The other lines'
            # contact caches (about 0.8 MB per km of track) are built when first used, so an
            # API of a whole network does not hold every line's before it is asked
            for line in list(lines.values())[:1]:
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

    def _client(self, line: str) -> TwinClient:
        session = self.session
        if session is None:
            raise NotReady("the API is not connected to Zenoh yet")
        return TwinClient(session, line, self.settings.zenoh_timeout_s, on_foreign=self._foreign)

    def _foreign(self, line: str, key: str, zid: str) -> None:
        with self._foreign_lock:  # answers arrive on the threads of the calls that asked
            self.foreign_answers[line] = self.foreign_answers.get(line, 0) + 1

    @override
    def event_metrics(self) -> list[str]:
        with self._foreign_lock:
            counts = sorted(self.foreign_answers.items())
        return sample_lines(
            "lubtwin_foreign_answers_total",
            "Bus answers dropped because a session other than the line's token holder sent "
            "them (each logged with its Zenoh id).", "counter",
            [({"line": line}, float(n)) for line, n in counts],
        )

    @override
    def readiness(self, line: str | None = None) -> str | None:
        if self.session is None or not self._lines:
            return "connecting to Zenoh and warming up the JIT"
        for each in self.line_ids if line is None else [line]:
            reason = self._line_readiness(each)
            if reason is not None:
                return reason
        return None

    def _line_readiness(self, line: str) -> str | None:
        """None when ``line``'s daemon holds its token and answers as itself, else why not."""
        if time.monotonic() < self._reachable_until.get(line, 0.0):
            return None
        wait_s = min(1.0, self.settings.zenoh_timeout_s)
        # the daemon declares its token once it has loaded the state and warmed up; the
        # holder must also answer a state query as itself: a token alone proves nothing
        client = self._client(line)
        try:
            zid = client.holder(wait_s)
            client.summary()
        except (NotServed, TwoDaemons) as exc:
            return str(exc)
        except NoAnswer:
            return (
                f"the liveliness token of line {line!r} is held by Zenoh session {zid}, "
                "which does not answer the line's state queries (a token with no daemon "
                "behind it)"
            )
        except BusClientError as exc:
            return f"the daemon of line {line!r} does not answer as expected: {exc}"
        self._reachable_until[line] = time.monotonic() + READY_FOR_S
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
    @override
    def summary(self, line: str) -> dict[str, Any]:
        try:
            summary = self._client(line).summary()
        except BusClientError as exc:
            raise Unavailable(str(exc)) from None
        try:  # the token holder's answer, still read as untrusted bytes: never a 500
            SummaryMessage.model_validate(summary)
        except ValidationError as exc:
            raise Unavailable(
                f"the daemon's summary of line {line} is not a summary message: "
                f"{exc.error_count()} problems, first {exc.errors()[0]['msg']}"
            ) from None
        return summary

    @override
    def alarms(self, line: str) -> AlarmState:
        try:
            return self._client(line).alarms()
        except BusClientError as exc:
            raise Unavailable(str(exc)) from None

    @override
    def residuals(self, line: str, track: str | None, limit: int) -> ResidualsState:
        try:
            return self._client(line).residuals(track, limit)
        except BusClientError as exc:
            raise Unavailable(str(exc)) from None

    def _handler(self, line: str) -> tuple[TwinHandler, bytes]:
        try:
            snapshot = self._client(line).require_snapshot()
        except BusClientError as exc:
            raise Unavailable(str(exc)) from None
        with self._handlers_lock:
            found = self._handlers.get(line)
        if found is not None and found[0] == snapshot.seq and snapshot.seq >= 0:
            return found[1], snapshot.data
        try:
            handler = restore_handler(self._lines[line], snapshot.data, self.handler_settings)
        except StateError as exc:
            raise Unavailable(
                f"the daemon's state of line {line} does not fit this API's config of it: {exc}"
            ) from None
        with self._handlers_lock:
            self._handlers[line] = (handler.seq, handler)
        return handler, snapshot.data

    @override
    def view(self, line: str) -> LiveView:
        handler, _ = self._handler(line)
        view = live_view(handler)
        # the unconfirmed flag follows the daemon's confirm timeout: its summary says it
        device = self.summary(line).get("settings")
        return view if device is None else replace(view, device=device)

    @override
    def field(self, line: str, track: str, rail: str) -> RailField:
        try:
            values = self._client(line).fields(track, rail)
        except BusClientError as exc:
            raise Unavailable(str(exc)) from None
        meta = values["mu"][0]
        spread = values.get("mu_spread")
        adhesion = values.get("adhesion_spread")
        return RailField(
            meta.seq, meta.event_time_ns, values["mu"][1], values["lubricant_mg"][1],
            values["adhesion_mu"][1],
            None if spread is None else spread[1].astype(np.float64).reshape(3, -1),
            None if adhesion is None else adhesion[1].astype(np.float64).reshape(3, -1),
        )

    @override
    def state_copy(self, line: str) -> StateCopy:
        handler, data = self._handler(line)
        return StateCopy(handler.seq, handler.watermark_ns, data)

    @override
    def command(self, line: str, command: LubricatorCommand) -> dict[str, Any]:
        client = self._client(line)
        try:
            key = self.command_key
            if key is None:
                return {"accepted": False, "reason": "commands are disabled: no command key is configured"}
            payload = sign_command(command, line=line, kid=self.settings.command_key_id, key=key)
            return client.command(payload, self.settings.command_timeout_s)
        except BusClientError as exc:
            raise Unavailable(str(exc)) from None
