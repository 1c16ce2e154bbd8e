"""A campaign's readings onto the bus, each answered by the twin (``lubtwin measurements import``).

Every reading goes to ``lubtwin/<line>/events/measurement`` as JSON, at most
``max_in_flight`` waiting for their answer: the daemon's ack (applied, or a duplicate of a
reading it holds: same id) or its error report (rejected, with the reason), matched by
event id. Readings without an answer are sent again (same ids: the daemon ignores the
copies it stored), after a twin that went away is back (its liveliness token, as replay
onto the bus does it: ``services.tools.replay.bus``) or after ``answer_timeout_s`` without
progress, at most ``RESENDS`` times. Then the residuals the twin publishes on
``lubtwin/<line>/residuals`` for the applied readings are awaited, up to
``residual_wait_s``: a reading is placed in event time, so its residual may come after its
ack.
"""

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import zenoh
from pydantic import ValidationError

from schemas.measurements import Residual
from services.bus.client import BusClientError, DaemonPresence, TwinClient
from services.bus.codec import ENCODING_JSON, decode_ack, decode_error_report
from services.bus.keys import LineKeys
from services.core.handler import HandlerSettings
from services.tools.measurements_file import FileReading

PRESENCE_TIMEOUT_S = 2.0
"""How long to look for the daemon serving the line (s)."""
SETTLE_S = 0.3
"""Pause between declaring the subscribers and the first reading sent (s): they reach the
daemon first, so no answer is missed."""
RESENDS = 2
"""Times unanswered readings are sent again while the twin is there but silent."""

Status = Literal["applied", "duplicate", "rejected", "unanswered"]


class PublishError(RuntimeError):
    """The readings could not be sent; the message says why and what to do."""


@dataclass(frozen=True)
class Outcome:
    """What became of one row's reading."""

    row: int
    event_id: str
    status: Status
    reason: str | None = None
    seq: int | None = None


@dataclass
class _Answers:
    """Acks, error reports and residuals of the readings sent, by event id (thread-safe)."""

    ids: frozenset[str]
    acks: dict[str, tuple[bool, int]] = field(default_factory=dict)  # id -> (duplicate, seq)
    errors: dict[str, str] = field(default_factory=dict)  # id -> reason
    residuals: dict[str, Residual] = field(default_factory=dict)  # id -> newest by seq
    cond: threading.Condition = field(default_factory=threading.Condition)

    def answered(self, event_id: str) -> bool:
        return event_id in self.acks or event_id in self.errors

    def on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = decode_ack(sample.payload.to_bytes())
        except ValidationError:
            return
        if ack.event_id not in self.ids:
            return
        with self.cond:
            self.acks.setdefault(ack.event_id, (ack.duplicate, ack.seq))
            self.cond.notify_all()

    def on_error(self, sample: zenoh.Sample) -> None:
        try:
            report = decode_error_report(sample.payload.to_bytes())
        except ValidationError:
            return
        if report.event_id not in self.ids:
            return
        with self.cond:
            self.errors.setdefault(report.event_id, report.reason)
            self.cond.notify_all()

    def on_residual(self, sample: zenoh.Sample) -> None:
        try:
            residual = Residual.model_validate_json(sample.payload.to_bytes())
        except ValidationError:
            return
        if residual.event_id not in self.ids:
            return
        with self.cond:
            old = self.residuals.get(residual.event_id)
            if old is None or residual.seq >= old.seq:  # a re-computed one replaces it
                self.residuals[residual.event_id] = residual
            self.cond.notify_all()


@dataclass(frozen=True)
class CurveFigures:
    """Residuals received of one track, curve, interface and quantity."""

    track: str
    curve: str
    interface: str
    quantity: str
    count: int
    bias: float
    rms: float


@dataclass
class PublishReport:
    """What an import onto the bus did."""

    line: str
    outcomes: list[Outcome]
    residuals: list[Residual]
    resent: int = 0
    outages: int = 0
    resent_rows: set[int] = field(default_factory=set)
    """Indices (in file order) of the readings sent more than once."""
    warnings: list[str] = field(default_factory=list)
    verb: str = "sent"
    destination: str | None = None
    """Where the readings went (default the line's measurement topic)."""

    def count(self, status: Status) -> int:
        """Readings that ended so."""
        return sum(1 for o in self.outcomes if o.status == status)

    @property
    def complete(self) -> bool:
        """Every reading applied or held already."""
        return all(o.status in ("applied", "duplicate") for o in self.outcomes)

    def curves(self) -> list[CurveFigures]:
        """Count, bias and RMS of the residuals received, per curve (``math.fsum``)."""
        groups: dict[tuple[str, str, str, str], list[float]] = {}
        for r in self.residuals:
            groups.setdefault((r.track, r.curve, r.interface, r.quantity), []).append(r.residual)
        return [
            CurveFigures(*key, count=len(values), bias=math.fsum(values) / len(values),
                         rms=math.sqrt(math.fsum(v * v for v in values) / len(values)))
            for key, values in sorted(groups.items())
        ]

    def lines(self) -> list[str]:
        """The report printed at the end."""
        root = LineKeys(self.line).root
        where = self.destination or f"{root}/events/measurement"
        out = [f"warning: {text}" for text in self.warnings]
        out += [f"{self.verb} {len(self.outcomes)} readings to {where}: "
               f"{self.count('applied')} applied, {self.count('duplicate')} duplicates (held "
               f"already), {self.count('rejected')} rejected, {self.count('unanswered')} unanswered"]
        if self.outages or self.resent:
            out.append(f"the twin went away {self.outages} time(s); {self.resent} readings re-sent")
            again = [self.outcomes[i] for i in sorted(self.resent_rows) if i < len(self.outcomes)]
            held = [o.row for o in again if o.status == "duplicate"]
            if held:
                out.append(f"  {len(held)} re-sent readings (rows {', '.join(map(str, held[:10]))}"
                           f"{' ...' if len(held) > 10 else ''}) were answered as duplicates: "
                           "most likely their first copy was applied and its ack lost")
        for o in self.outcomes:
            if o.status == "rejected":
                out.append(f"  row {o.row} ({o.event_id}): rejected: {o.reason}")
            elif o.status == "unanswered":
                out.append(f"  row {o.row} ({o.event_id}): no answer from the twin")
        applied = self.count("applied")
        if self.residuals:
            out.append(f"residuals for {len(self.residuals)} of {applied} applied "
                       f"readings (measured - predicted), per curve:")
            for c in self.curves():
                out.append(f"  {c.track} {c.curve} {c.interface} {c.quantity}: {c.count} readings, "
                           f"bias {c.bias:+.4f}, rms {c.rms:.4f}")
        elif applied:
            out.append(f"no residuals received yet for the {applied} applied readings")
        out.append(f"the twin's aggregates: {root}/residuals, GET /v1/lines/{self.line}/residuals "
                   "and the live page")
        return out


def publish_readings(
    session: zenoh.Session,
    line: str,
    readings: Sequence[FileReading],
    *,
    max_in_flight: int = 32,
    answer_timeout_s: float = 30.0,
    daemon_wait_s: float = 60.0,
    residual_wait_s: float = 2.0,
    reorder_window_s: float = HandlerSettings().reorder_window_s,
    notify: Callable[[str], None] | None = None,
) -> PublishReport:
    """Send every reading to ``line``'s twin and wait for its answers (module docs)."""
    if max_in_flight < 1:
        raise PublishError(f"--max-in-flight must be at least 1, got {max_in_flight}")
    tell = notify or (lambda text: None)
    keys = LineKeys(line)
    client = TwinClient(session, line)
    if not client.is_served(timeout_s=PRESENCE_TIMEOUT_S):
        raise PublishError(
            f"no twin serves {keys.root} (no daemon token {keys.daemons}): start the daemon of "
            "the line, check --connect, or validate the file alone with --check"
        )
    answers = _Answers(frozenset(r.event.event_id for r in readings))
    warnings = late_warnings(client, readings, reorder_window_s)
    payloads = [r.event.model_dump_json(exclude_none=True).encode() for r in readings]
    declared: list[Any] = []
    presence = DaemonPresence(session, line)
    report = PublishReport(line, [], [], warnings=warnings)
    try:
        declared.append(session.declare_subscriber(keys.acks, answers.on_ack))
        declared.append(session.declare_subscriber(keys.errors, answers.on_error))
        declared.append(session.declare_subscriber(keys.residuals, answers.on_residual))
        publisher = session.declare_publisher(
            keys.event("measurement"), encoding=ENCODING_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        declared.append(publisher)
        time.sleep(SETTLE_S)
        presence.present.wait(PRESENCE_TIMEOUT_S)

        pending: list[int] = []  # sent and not answered yet: at most max_in_flight while sending

        def open_ids() -> list[int]:
            pending[:] = [i for i in pending if not answers.answered(readings[i].event.event_id)]
            return list(pending)

        def wait_until(at_most: int, *, final: bool = False) -> None:
            resends = 0
            last_change, last_count = time.monotonic(), -1
            with answers.cond:
                while True:
                    waiting = open_ids()
                    if len(waiting) <= at_most:
                        return
                    if not presence.present.is_set():
                        answers.cond.release()
                        try:
                            back = _await_return(presence, daemon_wait_s, keys, len(waiting), tell)
                        finally:
                            answers.cond.acquire()
                        report.outages += 1
                        if not back:
                            raise PublishError(
                                f"the twin on {keys.root} went away and did not come back within "
                                f"{daemon_wait_s:g} s; {len(answers.acks)} readings were "
                                "acknowledged. Run the same import again once it is back: the "
                                "readings it holds are answered as duplicates (same ids)"
                            )
                        resends, last_change = 0, time.monotonic()
                        _resend(publisher, payloads, open_ids(), report)
                        continue
                    if len(waiting) != last_count:
                        last_change, last_count = time.monotonic(), len(waiting)
                    elif time.monotonic() - last_change >= answer_timeout_s:
                        if resends >= RESENDS:
                            if final:
                                return  # the rest is reported unanswered
                            raise PublishError(
                                f"the twin on {keys.root} stopped answering: {len(waiting)} readings "
                                f"without an ack or error after {RESENDS + 1} sends, "
                                f"{answer_timeout_s:g} s apart; {len(answers.acks)} were "
                                "acknowledged. Run the same import again: the readings it holds "
                                "are answered as duplicates (same ids)"
                            )
                        resends += 1
                        tell(f"{len(waiting)} readings without an answer for "
                             f"{answer_timeout_s:g} s: sending them again")
                        _resend(publisher, payloads, waiting, report)
                        last_change = time.monotonic()
                    answers.cond.wait(timeout=0.2)

        for index, payload in enumerate(payloads):
            wait_until(max_in_flight - 1)
            publisher.put(payload)
            with answers.cond:
                pending.append(index)
        wait_until(0, final=True)
        applied = _outcomes(readings, answers, report)
        deadline = time.monotonic() + residual_wait_s
        with answers.cond:
            while not applied <= set(answers.residuals) and time.monotonic() < deadline:
                answers.cond.wait(timeout=max(0.0, min(0.2, deadline - time.monotonic())))
            report.residuals = [answers.residuals[i] for i in sorted(applied & set(answers.residuals))]
    finally:
        presence.undeclare()
        for entity in reversed(declared):
            entity.undeclare()
    return report


def late_warnings(
    client: TwinClient, readings: Sequence[FileReading], reorder_window_s: float,
) -> list[str]:
    """A warning if readings are older than the twin's roll-back window (else none).

    The twin places a reading in event time only within its reorder window behind its
    newest event time (``services.core.ordering``); an older one is predicted from the
    twin's newest state, so its residual compares it with the rail as it is now.
    """
    try:
        watermark = int(client.summary().get("event_time_ns", 0))
    except (BusClientError, TypeError, ValueError):
        return []
    oldest = watermark - int(reorder_window_s * 1e9)
    late = [r for r in readings if r.event.time_ns < oldest]
    if not late:
        return []
    rows = ", ".join(str(r.row) for r in late[:10]) + (" ..." if len(late) > 10 else "")
    return [
        f"{len(late)} readings (rows {rows}) are older than the twin's roll-back window "
        f"({reorder_window_s:g} s behind its newest event, the daemon's --reorder-window): it "
        "predicts them from its newest state, not from the state at their own time, so their "
        "residuals compare them with the rail as it is now"
    ]


def _await_return(
    presence: DaemonPresence, wait_s: float, keys: LineKeys, waiting: int,
    tell: Callable[[str], None],
) -> bool:
    tell(f"the twin on {keys.root} went away with {waiting} readings unanswered; waiting up to "
         f"{wait_s:g} s for it to come back")
    back = wait_s > 0 and presence.present.wait(timeout=wait_s)
    if back:
        time.sleep(SETTLE_S)  # our subscriptions reach the new daemon before we publish
        tell(f"the twin on {keys.root} is back: sending the unanswered readings again")
    return back


def _resend(publisher: zenoh.Publisher, payloads: list[bytes], indices: list[int],
            report: PublishReport) -> None:
    for i in indices:
        publisher.put(payloads[i])
    report.resent += len(indices)
    report.resent_rows.update(indices)


def _outcomes(readings: Sequence[FileReading], answers: _Answers, report: PublishReport) -> set[str]:
    """Fill ``report.outcomes`` in row order; the ids applied (residuals to wait for)."""
    applied: set[str] = set()
    with answers.cond:
        for r in readings:
            event_id = r.event.event_id
            if event_id in answers.acks:
                duplicate, seq = answers.acks[event_id]
                status: Status = "duplicate" if duplicate else "applied"
                report.outcomes.append(Outcome(r.row, event_id, status, seq=seq))
                if not duplicate and r.event.kind != "energy":
                    applied.add(event_id)
            elif event_id in answers.errors:
                status = "rejected"
                report.outcomes.append(Outcome(r.row, event_id, status, answers.errors[event_id]))
            else:
                status = "unanswered"
                report.outcomes.append(Outcome(r.row, event_id, status))
    return applied
