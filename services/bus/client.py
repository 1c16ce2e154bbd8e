"""The one client of a daemon's queryables and presence, for a line on an open Zenoh session.

Used by the API's ``ZenohSource``, replay onto the bus and the recorder; each turns the
``BusClientError`` it catches into its own wording. Reading the answers (restoring a
handler from the snapshot bytes) is left to the caller, who knows its line model.

Only the line's daemon speaks for the line (issue 17): the daemon declares the liveliness
token ``daemon/<zid>`` naming its own Zenoh session, and every state, snapshot and command
answer is taken only if Zenoh says that session sent it (``Reply.replier_id``). Queries ask
for every answer (no consolidation: Zenoh would otherwise keep one per key, whoever sent
it); answers from any other session are dropped, logged with that session's id and counted
(``on_foreign``). No token: ``NotServed``; two: ``TwoDaemons``. The limit: under the default
loopback profile anyone who reaches the bus can declare a token naming their own session
and answer as it when no daemon serves the line; the secure profile's access control lets
only the line's daemon declare it.
"""

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import zenoh
from pydantic import ValidationError

from schemas.alarms import AlarmState
from schemas.events import FieldMeta
from schemas.measurements import ResidualsState
from services.bus.codec import ENCODING_JSON, decode_field, decode_json, snapshot_seq
from services.bus.keys import QUANTITIES, LineKeys, Quantity

log = logging.getLogger(__name__)

ForeignAnswer = Callable[[str, str, str], None]
"""Told of each dropped answer: ``(line, key asked, the answering session's zid)``."""


SpreadOrQuantity = Quantity | Literal["mu_spread", "adhesion_spread"]
"""A field a daemon answers for a rail: a quantity, or an ensemble spread."""

class BusClientError(RuntimeError):
    """A query to the daemon failed or went unanswered; the message says which and where."""


class NotServed(BusClientError):
    """No daemon holds the line's liveliness token."""


class TwoDaemons(BusClientError):
    """Two sessions hold a liveliness token of the line: neither is trusted."""

    def __init__(self, line: str, zids: list[str]) -> None:
        super().__init__(f"two daemons claim line {line} (zids {', '.join(zids)})")
        self.zids = zids


class QueryFailed(BusClientError):
    """Zenoh refused or broke off the query."""


class NoAnswer(BusClientError):
    """No daemon answered within the timeout."""


@dataclass(frozen=True)
class StateSnapshot:
    """A ``state/snapshot`` answer: ``TwinHandler.snapshot()`` bytes and their ``seq``."""

    seq: int
    """Sequence number the daemon attached (-1 if it attached none)."""
    data: bytes


class TwinClient:
    """Asks the daemon serving ``line`` (module docs); every call blocks up to ``timeout_s``.

    ``on_foreign`` is told of every answer dropped because another session than the token
    holder sent it (each is also logged with that session's id).
    """

    def __init__(
        self, session: zenoh.Session, line: str, timeout_s: float = 5.0,
        on_foreign: ForeignAnswer | None = None,
    ) -> None:
        self.session = session
        self.keys = LineKeys(line)
        self.timeout_s = timeout_s
        self.on_foreign = on_foreign

    # ----- presence ----------------------------------------------------------------------
    def holders(self, timeout_s: float | None = None) -> list[str]:
        """The Zenoh session ids holding a liveliness token of the line, sorted."""
        replies = self.session.liveliness().get(self.keys.daemons, timeout=self._t(timeout_s))
        found = {self.keys.token_zid(str(r.ok.key_expr)) for r in replies if r.ok is not None}
        return sorted(z for z in found if z is not None)

    def holder(self, timeout_s: float | None = None) -> str:
        """The zid of the one token holder; ``NotServed`` or ``TwoDaemons`` otherwise."""
        zids = self.holders(timeout_s)
        if not zids:
            raise NotServed(
                f"no daemon serves line {self.keys.line} (no liveliness token {self.keys.daemons})"
            )
        if len(zids) > 1:
            raise TwoDaemons(self.keys.line, zids)
        return zids[0]

    def daemon_token(self, timeout_s: float | None = None) -> str | None:
        """The token key of a session claiming the line (the first by zid), None if none."""
        zids = self.holders(timeout_s)
        return self.keys.daemon_token(zids[0]) if zids else None

    def is_served(self, timeout_s: float | None = None) -> bool:
        """Whether a daemon serves the line (holds its liveliness token)."""
        return bool(self.holders(timeout_s))

    def answers_state(self, zid: str, timeout_s: float | None = None) -> bool:
        """Whether session ``zid`` answers the line's ``state/summary`` query."""
        return bool(self._from(zid, self.keys.state_summary, None, timeout_s))

    # ----- state -------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """The line summary (``state/summary``)."""
        key = self.keys.state_summary
        summary = _json_answer(key, self._answers(key)[0].payload.to_bytes())
        if not isinstance(summary, dict):
            raise QueryFailed(f"the daemon's answer on {key} is not a JSON object")
        return summary

    def alarms(self) -> AlarmState:
        """The active alarms (``state/alarms``); ``QueryFailed`` if the answer is not one."""
        key = self.keys.state_alarms
        body = self._answers(key)[0].payload.to_bytes()
        try:
            return AlarmState.model_validate_json(body)
        except ValidationError as exc:
            raise QueryFailed(
                f"the daemon's answer on {key} is not an alarm state: {exc.error_count()} "
                f"problems, first {exc.errors()[0]['msg']}"
            ) from None

    def residuals(self, track: str | None = None, limit: int | None = None) -> ResidualsState:
        """The newest residuals and the aggregates (``state/residuals``, ``track``/``limit``).

        ``QueryFailed`` if the answer is not a ``ResidualsState``. ``track`` must be one chunk
        of the line's tracks (the caller checks it): it goes into the query's parameters.
        """
        key = self.keys.state_residuals
        parameters = [f"track={track}"] if track is not None else []
        if limit is not None:
            parameters.append(f"limit={limit}")
        selector = f"{key}?{';'.join(parameters)}" if parameters else key
        body = self._answers(selector)[0].payload.to_bytes()
        try:
            return ResidualsState.model_validate_json(body)
        except ValidationError as exc:
            raise QueryFailed(
                f"the daemon's answer on {key} is not a residuals state: {exc.error_count()} "
                f"problems, first {exc.errors()[0]['msg']}"
            ) from None

    def snapshot(self, timeout_s: float | None = None) -> StateSnapshot | None:
        """The exact state (``state/snapshot``), None if no daemon holds the token or answered."""
        key = self.keys.state_snapshot
        try:
            samples = self._query(key, timeout_s=timeout_s)
        except NotServed:
            return None
        for sample in samples:
            attachment = None if sample.attachment is None else sample.attachment.to_bytes()
            try:
                seq = snapshot_seq(attachment)
            except (ValueError, TypeError, AttributeError):
                raise QueryFailed(f"the daemon's answer on {key} has an unreadable seq") from None
            return StateSnapshot(seq, sample.payload.to_bytes())
        return None

    def require_snapshot(self) -> StateSnapshot:
        """``snapshot``, raising ``NoAnswer`` where it would be None."""
        found = self.snapshot()
        if found is None:
            raise self._no_answer(self.keys.state_snapshot)
        return found

    def fields(
        self, track: str, rail: str
    ) -> dict[SpreadOrQuantity, tuple[FieldMeta, npt.NDArray[np.float32]]]:
        """Every field of a rail (``state/*/<track>/<rail>``), by quantity.

        With the daemon's ensemble on also ``mu_spread`` (p10, p50, p90 one after the other),
        and with its members' top of rail ``adhesion_spread`` (the same of adhesion mu).
        """
        values: dict[SpreadOrQuantity, tuple[FieldMeta, npt.NDArray[np.float32]]] = {}
        for sample in self._answers(self.keys.state_fields(track, rail)):
            if sample.attachment is None:
                continue
            try:
                meta, array = decode_field(sample.payload.to_bytes(), sample.attachment.to_bytes())
            except ValueError as exc:
                raise QueryFailed(
                    f"the daemon's field answer for {self.keys.line}/{track}/{rail}: {exc}"
                ) from None
            if meta.quantity in QUANTITIES or meta.quantity in ("mu_spread", "adhesion_spread"):
                values[meta.quantity] = (meta, array)
        if not set(QUANTITIES) <= set(values):
            raise BusClientError(
                f"the daemon gave incomplete fields for {self.keys.line}/{track}/{rail}"
            )
        return values

    # ----- commands ----------------------------------------------------------------------
    def command(self, payload: bytes, timeout_s: float | None = None) -> dict[str, Any]:
        """Send a ``LubricatorCommand`` (JSON bytes, with its key); the daemon's answer.

        ``{"accepted": True, "seq": n}`` or ``{"accepted": False, "reason": ...}`` (a
        refusal comes back as an error reply with the same body).
        """
        key = self.keys.command_lubricator
        for reply in self._replies(key, payload, timeout_s):
            body = reply.ok.payload if reply.ok is not None else (
                reply.err.payload if reply.err is not None else None
            )
            if body is None:
                continue
            answer = _json_answer(key, body.to_bytes())
            if not isinstance(answer, dict):
                raise QueryFailed(f"the daemon's answer on {key} is not a JSON object")
            return answer
        raise NoAnswer(f"no daemon answered the command on {key}")

    # ----- queries -----------------------------------------------------------------------
    def _t(self, timeout_s: float | None) -> float:
        return self.timeout_s if timeout_s is None else timeout_s

    def _replies(
        self, key: str, payload: bytes | None = None, timeout_s: float | None = None
    ) -> list[zenoh.Reply]:
        """The answers the token holder sent (module docs); the others dropped and told."""
        return self._from(self.holder(timeout_s), key, payload, timeout_s)

    def _from(
        self, zid: str, key: str, payload: bytes | None, timeout_s: float | None
    ) -> list[zenoh.Reply]:
        every = zenoh.ConsolidationMode.NONE  # else Zenoh keeps one answer per key: anyone's
        try:
            if payload is None:
                replies = list(self.session.get(
                    key, timeout=self._t(timeout_s), consolidation=every
                ))
            else:
                replies = list(self.session.get(
                    key, payload=payload, encoding=ENCODING_JSON, timeout=self._t(timeout_s),
                    consolidation=every,
                ))
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own error types
            raise QueryFailed(f"the Zenoh query on {key} failed: {exc}") from None
        kept = []
        for reply in replies:
            replier = None if reply.replier_id is None else str(reply.replier_id.zid)
            if replier == zid:
                kept.append(reply)
                continue
            who = replier or "an unknown session"
            log.warning(
                "dropped an answer on %s from Zenoh session %s: line %s is served by the "
                "token holder %s", key, who, self.keys.line, zid,
            )
            if self.on_foreign is not None:
                self.on_foreign(self.keys.line, key, who)
        return kept

    def _query(self, key: str, timeout_s: float | None = None) -> list[zenoh.Sample]:
        return [r.ok for r in self._replies(key, timeout_s=timeout_s) if r.ok is not None]

    def _answers(self, key: str) -> list[zenoh.Sample]:
        """The answering samples; ``NoAnswer`` if there are none."""
        samples = self._query(key)
        if not samples:
            raise self._no_answer(key)
        return samples

    def _no_answer(self, key: str) -> NoAnswer:
        return NoAnswer(f"no daemon answered on {key} within {self.timeout_s:g} s")


def _json_answer(key: str, body: bytes) -> Any:
    try:
        return decode_json(body)
    except (ValueError, RecursionError):
        raise QueryFailed(f"the daemon's answer on {key} is not JSON") from None


class DaemonPresence:
    """Whether a daemon serves a line now, followed through its liveliness tokens.

    A liveliness subscriber with history on ``daemon/*``: ``present`` is set while some
    session holds a token of the line (soon after this is declared, if one does), cleared
    when the last goes (the daemon stopped, was killed, or the link to it broke);
    ``holders`` names them. Whose answers count is ``TwinClient``'s check, at each query.
    ``losses`` counts the times the last token went: a router's loss takes the tokens away for
    a few milliseconds only (its clients reconnect to another router at once), too short for
    a look at ``present`` to see, yet what was in flight through it is lost.
    ``undeclare`` before closing the session.
    """

    def __init__(self, session: zenoh.Session, line: str) -> None:
        self.keys = LineKeys(line)
        self.present = threading.Event()
        self.losses = 0
        self._holders: set[str] = set()
        self._lock = threading.Lock()
        self._subscriber = session.liveliness().declare_subscriber(
            self.keys.daemons, self._on_token, history=True
        )

    @property
    def holders(self) -> list[str]:
        """The zids holding a token of the line now, sorted."""
        with self._lock:
            return sorted(self._holders)

    def _on_token(self, sample: zenoh.Sample) -> None:
        zid = self.keys.token_zid(str(sample.key_expr))
        if zid is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._holders.add(zid)
            else:
                self._holders.discard(zid)
            if self._holders:
                self.present.set()
            elif self.present.is_set():
                self.losses += 1
                self.present.clear()

    def undeclare(self) -> None:
        """Stop following the token."""
        self._subscriber.undeclare()  # type: ignore[no-untyped-call]
