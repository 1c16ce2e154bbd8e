"""Replay a day file onto the bus (``services.tools.replay`` describes it).

Its events go out with their recorded spacing, or as fast as the twin acks, with a bounded
number waiting for acks.
"""

import json
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh
from pydantic import SecretStr, ValidationError

from schemas.events import LubricatorCommand
from services.bus.auth import sign_command
from services.bus.client import BusClientError, DaemonPresence, TwinClient
from services.bus.codec import ENCODING_JSON, decode_ack, decode_error_report
from services.bus.keys import KeyChunkError, LineKeys, check_concrete_key, rename
from services.core.handler import TwinHandler
from services.core.state_codec import StateError, restore_handler
from services.log.reader import DayLog
from services.log.records import InputRecord
from services.tools.replay.day import (
    EVENT_KINDS,
    NS,
    SETTLE_S,
    ReplayError,
    Selection,
    file_line,
    replay_config,
    start_handler,
)
from twin.line_model import LineModel

PRESENCE_TIMEOUT_S = 2.0
"""How long to look for the daemon serving the target line (s)."""
QUERY_TIMEOUT_S = 5.0
"""How long to wait for the twin's state (s)."""
COMMAND_TIMEOUT_S = 30.0
"""How long to wait for a command's answer (s): it is applied in order with the events."""
DAEMON_WAIT_S = 300.0
"""How long, in all, a replay waits for a twin that went away to come back (s); the default
of ``BusReplaySettings.daemon_wait_s``."""


@dataclass
class _Answers:
    """Acks and error reports of the replayed line, counted as they come (thread-safe).

    An input is answered when an ack or an error report names its event id; inputs without
    an id (not JSON, no ``event_id``) are answered by error reports without one, counted.
    """

    sent_ids: set[str] = field(default_factory=set)
    answered_ids: set[str] = field(default_factory=set)
    acks: int = 0
    duplicates: int = 0
    errors: int = 0
    anonymous_errors: int = 0
    reasons: Counter[str] = field(default_factory=Counter)
    last_seq: int = 0
    cond: threading.Condition = field(default_factory=threading.Condition)

    @property
    def answered(self) -> int:
        return self.acks + self.errors

    def on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = decode_ack(sample.payload.to_bytes())
        except ValidationError:
            return
        if ack.kind == "command":
            return  # commands are answered by their query
        with self.cond:
            self.acks += 1
            self.duplicates += ack.duplicate and ack.event_id in self.sent_ids
            self.answered_ids.add(ack.event_id)
            self.last_seq = max(self.last_seq, ack.seq)
            self.cond.notify_all()

    def on_error(self, sample: zenoh.Sample) -> None:
        event_id = None
        try:
            report = decode_error_report(sample.payload.to_bytes())
        except ValidationError:
            reason = "?"
        else:
            if report.topic.endswith("/command/lubricator"):
                return  # commands are answered by their query
            reason, event_id = report.reason, report.event_id
        with self.cond:
            self.errors += 1
            if event_id is None:
                self.anonymous_errors += 1
            else:
                self.answered_ids.add(event_id)
            self.reasons[reason.split(":")[0][:80]] += 1
            self.cond.notify_all()


@dataclass
class BusReport:
    """What a replay onto the bus did."""

    line: str
    selected: int = 0
    sent: Counter[str] = field(default_factory=Counter)
    acks: int = 0
    duplicates: int = 0
    errors: int = 0
    error_reasons: Counter[str] = field(default_factory=Counter)
    unanswered: int = 0
    commands_sent: int = 0
    commands_skipped: int = 0
    """Recorded commands not sent: not asked (no ``--send-commands``)."""
    commands_refused: Counter[str] = field(default_factory=Counter)
    """Recorded commands not sent or not accepted, by reason."""
    held_before: int | None = None
    """Events of the selection the twin held before the replay (None: not asked)."""
    events_in_selection: int = 0
    not_sent: bool = False
    warnings: list[str] = field(default_factory=list)
    last_seq: int = 0
    wall_s: float = 0.0
    span_s: float = 0.0
    outages: int = 0
    """Times the twin went away and came back during the replay."""
    resent: int = 0
    """Events sent again after the twin came back (those it had stored are duplicates)."""

    @property
    def events_sent(self) -> int:
        """Inputs published on events/*."""
        return sum(self.sent.values())

    def lines(self) -> list[str]:
        """The summary printed at the end."""
        out = [f"warning: {text}" for text in self.warnings]
        if self.not_sent:
            out.append(
                f"the twin on {LineKeys(self.line).root} already holds {self.held_before} of "
                f"{self.events_in_selection} events of this file (same ids): nothing sent, "
                "nothing applied"
            )
            return out
        kinds = ", ".join(f"{n} {k}" for k, n in sorted(self.sent.items()))
        speed = f", {self.span_s / self.wall_s:,.0f}x real time" if self.wall_s > 0 else ""
        out.append(f"sent {self.events_sent} events ({kinds}) to {LineKeys(self.line).root} in "
                   f"{self.wall_s:.2f} s (event time {self.span_s:,.0f} s{speed})")
        applied = self.acks - self.duplicates
        out.append(f"acknowledged {self.acks} ({applied} applied, {self.duplicates} duplicates), "
                   f"{self.errors} rejected, {self.unanswered} unanswered; twin at seq {self.last_seq}")
        if self.outages:
            out.append(f"the twin went away {self.outages} time(s) and came back; {self.resent} "
                       "unanswered events re-sent")
        if self.duplicates and self.duplicates == self.events_sent:
            out.append(f"the twin already held {self.duplicates} of {self.events_sent} events "
                       "(same ids): nothing applied")
        elif self.duplicates:
            out.append(f"the twin already held {self.duplicates} of {self.events_sent} events "
                       "(same ids): those were ignored")
        for reason, n in self.error_reasons.most_common(5):
            out.append(f"  rejected {n}: {reason}")
        if self.commands_skipped:
            out.append(f"commands: {self.commands_skipped} recorded commands not sent (give "
                       "--send-commands, with LUBTWIN_COMMAND_KEY, to send them signed)")
        if self.commands_sent or self.commands_refused:
            out.append(f"commands: {self.commands_sent} sent and accepted, "
                       f"{sum(self.commands_refused.values())} refused")
        for reason, n in self.commands_refused.most_common(5):
            out.append(f"  command refused {n}: {reason}")
        return out


def query_twin(client: TwinClient, line: LineModel) -> TwinHandler | None:
    """The state of the twin serving ``line`` (its ``state/snapshot``), or None if none answers."""
    try:
        answer = client.snapshot()
    except BusClientError as exc:
        raise ReplayError(f"asking the twin's state failed: {exc}") from None
    if answer is None:
        return None
    try:
        return restore_handler(line, answer.data)
    except StateError as exc:
        raise ReplayError(
            f"the twin serving {client.keys.root} holds a state this file's line cannot take: {exc}"
        ) from None


def _event_id(record: InputRecord) -> str | None:
    if record.kind not in EVENT_KINDS:
        return None
    try:
        body = json.loads(record.payload)
    except ValueError:
        return None
    value = body.get("event_id") if isinstance(body, dict) else None
    return value if isinstance(value, str) else None


def replay_to_bus(
    day: DayLog,
    session: zenoh.Session,
    *,
    as_line: str | None = None,
    speed: float | None = 1.0,
    selection: Selection | None = None,
    max_in_flight: int = 64,
    wait_for_acks: bool = True,
    answer_timeout_s: float = 30.0,
    force: bool = False,
    send_commands: bool = False,
    command_key: SecretStr | None = None,
    command_key_id: str = "default",
    progress: Callable[[], None] | None = None,
    daemon_wait_s: float = DAEMON_WAIT_S,
    notify: Callable[[str], None] | None = None,
) -> BusReport:
    """Publish the file's selected inputs to a line on the bus (module docs); the report.

    ``speed``: recorded spacing divided by it; None: as fast as the twin keeps up (at most
    ``max_in_flight`` inputs unanswered). ``wait_for_acks=False`` publishes on timing alone
    (no twin needed, e.g. to a recorder).

    If the twin goes away (its liveliness token ``daemon`` disappears), the replay waits for
    it to come back, at most ``daemon_wait_s`` in all, re-sends every event it sent that has
    no ack or error yet (the daemon ignores the ones it had stored: same ids) and goes on;
    ``notify`` is told what it waits for. Given up, ``ReplayError`` says how to resume.

    Recorded commands are sent only with ``send_commands`` (signed with ``command_key``
    under ``command_key_id``, to the target line's own command key); one the file logged
    on another key than its line's ``command/lubricator`` is refused, with the reason.
    """
    if send_commands and command_key is None:
        raise ReplayError(
            "--send-commands signs the recorded commands with the command key: set "
            "LUBTWIN_COMMAND_KEY (and LUBTWIN_COMMAND_KEY_ID if the daemon knows it by another id)"
        )
    if speed is not None and not speed > 0:
        raise ReplayError(f"--speed must be positive, got {speed}")
    if max_in_flight < 1:
        raise ReplayError(f"at most {max_in_flight} inputs in flight: give 1 or more")
    config = replay_config(day, None, as_line)
    name = config.id
    source = file_line(day)
    records = list((selection or Selection()).select(day.inputs(), source))
    for record in records:  # a wildcard topic would reach every key it matches: none is sent
        try:
            check_concrete_key(rename(record.topic, source, name), "topic")
        except KeyChunkError as exc:
            raise ReplayError(f"{day.path}: an input at {record.event_time_ns} ns: {exc}") from None
    report = BusReport(name, selected=len(records))
    ids = [i for i in (_event_id(r) for r in records) if i is not None]
    report.events_in_selection = len(ids)
    answers = _Answers(sent_ids=set(ids))
    client = TwinClient(session, name, timeout_s=QUERY_TIMEOUT_S)
    if wait_for_acks:
        if not client.is_served(timeout_s=PRESENCE_TIMEOUT_S):
            raise ReplayError(
                f"no twin serves {client.keys.root} (no daemon token): start one beside the live "
                f"twin, e.g. lubtwin daemon --config {day.config().id} --as-line {name} "
                f"--from-mcap {day.path} --state-dir <empty dir> --no-http, or publish "
                "without acks (--no-acks)"
            )
        model_line = LineModel(config)
        twin = query_twin(client, model_line)
        if twin is not None:
            report.held_before = len(set(ids) & twin.seen_ids)
            if ids and report.held_before == len(ids) and not force:
                report.not_sent = True
                return report
            # only its event ids are read: any model's state will do
            start = start_handler(day, model_line, accept_old_model=True)
            if not start.seen_ids <= twin.seen_ids:
                report.warnings.append(
                    f"the twin on {client.keys.root} does not hold the state this file starts from "
                    f"(seq {start.seq}, {len(start.seen_ids - twin.seen_ids)} of its events "
                    "missing): the end state will differ from the recorded day's; start the "
                    f"daemon with --from-mcap {day.path} to reproduce it"
                )
    sender = _Sender(session, name, answers, report, answer_timeout_s=answer_timeout_s,
                     daemon_wait_s=daemon_wait_s if wait_for_acks else None, notify=notify)
    try:
        if wait_for_acks:
            keys = LineKeys(name)
            sender.declared.append(session.declare_subscriber(keys.acks, answers.on_ack))
            sender.declared.append(session.declare_subscriber(keys.errors, answers.on_error))
            sender.presence = DaemonPresence(session, name)
        # let our subscriptions reach the daemon, and a new session learn the routes of others
        time.sleep(SETTLE_S)
        if sender.presence is not None:  # the token's history, before the first wait checks it
            sender.presence.present.wait(PRESENCE_TIMEOUT_S)
        started = time.monotonic()
        first_log = records[0].receive_time_ns if records else 0
        last_log = first_log
        for record in records:
            last_log = max(last_log, record.receive_time_ns)  # a logged wall clock may step back
            if speed is not None:
                due = started + (last_log - first_log) / NS / speed + sender.waited_s
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if record.kind == "command":
                if wait_for_acks:
                    sender.await_answers(0)  # commands apply in order
                if not send_commands or command_key is None:
                    report.commands_skipped += 1
                    continue
                refused = _send_command(client, record, LineKeys(source), command_key,
                                        command_key_id)
                if refused is None:
                    report.commands_sent += 1
                else:
                    report.commands_refused[refused[:160]] += 1
                continue
            if wait_for_acks:
                sender.await_answers(max_in_flight - 1)
            sender.send(rename(record.topic, source, name), record)
            if progress is not None:
                progress()
        if wait_for_acks:
            sender.await_answers(0, final=True)
        report.wall_s = time.monotonic() - started
        if records:
            report.span_s = (max(r.event_time_ns for r in records)
                             - min(r.event_time_ns for r in records)) / NS
    finally:
        sender.undeclare()
    with answers.cond:
        report.acks, report.duplicates, report.errors = answers.acks, answers.duplicates, answers.errors
        report.error_reasons = Counter(answers.reasons)
        report.last_seq = answers.last_seq
        report.unanswered = sender.unanswered() if wait_for_acks else 0
    return report


class _Sender:
    """Publishes the replay's events, bounds those unanswered and resumes after an outage."""

    def __init__(
        self, session: zenoh.Session, line: str, answers: _Answers, report: BusReport, *,
        answer_timeout_s: float, daemon_wait_s: float | None,
        notify: Callable[[str], None] | None,
    ) -> None:
        self.session = session
        self.keys = LineKeys(line)
        self.answers = answers
        self.report = report
        self.answer_timeout_s = answer_timeout_s
        self.daemon_wait_s = daemon_wait_s
        self.notify = notify or (lambda text: None)
        self.declared: list[Any] = []
        self.presence: DaemonPresence | None = None
        self.losses_seen = 0  # the presence's token losses already resumed from
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.sent: list[tuple[str, InputRecord, str | None]] = []  # (key, record, event id)
        self.anonymous_sent = 0  # inputs without an event id, answered by errors without one
        self.anonymous_base = 0  # anonymous errors that count against them
        self.waited_s = 0.0  # time spent waiting for the twin to come back
        self._first_open = 0  # self.sent[:_first_open] are all answered

    def send(self, key: str, record: InputRecord) -> None:
        """Publish one input (kept for a re-send until answered)."""
        publisher = self.publishers.get(key)
        if publisher is None:
            publisher = self.session.declare_publisher(
                key, encoding=ENCODING_JSON, congestion_control=zenoh.CongestionControl.BLOCK
            )
            self.publishers[key] = publisher
            self.declared.append(publisher)
        publisher.put(record.payload)
        event_id = _event_id(record)
        self.sent.append((key, record, event_id))
        if event_id is None:
            self.anonymous_sent += 1
        self.report.sent[record.kind] += 1

    def _open(self) -> list[tuple[str, InputRecord, str | None]]:
        """Sent events with an id and no answer yet, in the order sent (caller holds cond)."""
        answered = self.answers.answered_ids
        while self._first_open < len(self.sent) and (
            self.sent[self._first_open][2] is None or self.sent[self._first_open][2] in answered
        ):
            self._first_open += 1
        return [s for s in self.sent[self._first_open:] if s[2] is not None and s[2] not in answered]

    def _in_flight(self) -> int:
        anonymous = self.anonymous_sent - (self.answers.anonymous_errors - self.anonymous_base)
        return len(self._open()) + max(0, anonymous)

    def unanswered(self) -> int:
        """Inputs sent and not answered (now)."""
        with self.answers.cond:
            return self._in_flight()

    def await_answers(self, at_most: int, *, final: bool = False) -> None:
        """Wait until at most ``at_most`` inputs are unanswered; resume if the twin went away.

        Without progress for ``answer_timeout_s`` while the twin is there: ``ReplayError``
        (mid-replay), or return (at the end: the report counts what is unanswered).
        """
        answers = self.answers
        last_change = time.monotonic()
        with answers.cond:
            last_count = answers.answered
            while True:
                if final and self._in_flight() <= at_most:
                    return  # all answered: whether the twin is still there does not matter
                # a twin that went away is waited for before anything more is sent to it; one
                # that went and came back at once (a router lost) still lost what was in flight
                if self.presence is not None and (not self.presence.present.is_set()
                                                  or self.presence.losses != self.losses_seen):
                    answers.cond.release()
                    try:
                        self._resume()
                    finally:
                        answers.cond.acquire()
                    last_change, last_count = time.monotonic(), answers.answered
                    continue
                if self._in_flight() <= at_most:
                    return
                if answers.answered != last_count:
                    last_change, last_count = time.monotonic(), answers.answered
                elif time.monotonic() - last_change >= self.answer_timeout_s:
                    if final:
                        return
                    raise ReplayError(
                        f"the twin on {self.keys.root} stopped answering: {self._in_flight()} "
                        f"events without an ack or error for {self.answer_timeout_s:g} s"
                    )
                answers.cond.wait(timeout=0.2)

    def _resume(self) -> None:
        """Wait for the twin's token to come back, then re-send what it has not answered."""
        assert self.presence is not None
        self.losses_seen = self.presence.losses
        budget = (self.daemon_wait_s or 0.0) - self.waited_s
        with self.answers.cond:
            waiting = len(self._open())
        self.notify(
            f"the twin on {self.keys.root} went away (its liveliness token {self.keys.daemons} "
            f"is gone) with {waiting} events unanswered; waiting up to {max(0.0, budget):.0f} s "
            "for it to come back"
        )
        began = time.monotonic()
        back = budget > 0 and self.presence.present.wait(timeout=budget)
        self.waited_s += time.monotonic() - began
        if not back:
            acked = len(self.answers.answered_ids)
            raise ReplayError(
                f"the twin on {self.keys.root} did not come back within "
                f"{self.daemon_wait_s or 0.0:g} s (--daemon-wait-s); {acked} events were "
                "acknowledged. To resume, start the twin again and re-run the same command: "
                "the events it holds are sent again and ignored as duplicates (same ids)"
            )
        time.sleep(SETTLE_S)  # our subscriptions reach the new daemon before we publish
        began = time.monotonic()
        with self.answers.cond:
            again = self._open()
            # errors of inputs without an id, sent before the outage, may never come
            self.anonymous_base = self.answers.anonymous_errors
            self.anonymous_sent = 0
        for key, record, _ in again:
            self.publishers[key].put(record.payload)
        self.report.resent += len(again)
        self.report.outages += 1
        self.waited_s += time.monotonic() - began
        self.notify(f"the twin on {self.keys.root} is back: re-sent {len(again)} unanswered events")

    def undeclare(self) -> None:
        """Leave the bus (publishers, subscribers, the presence watch)."""
        if self.presence is not None:
            self.presence.undeclare()
        for entity in reversed(self.declared):
            entity.undeclare()


def _send_command(
    client: TwinClient, record: InputRecord, source: LineKeys, key: SecretStr, kid: str
) -> str | None:
    """Send a recorded command, signed, to the line's own command key; None, or why not."""
    own = source.command_lubricator
    if record.topic != own:
        return (f"logged on {record.topic!r}, not the file line's command key {own!r}: "
                "not sent (replay sends commands only to the line's own command key)")
    try:
        command = LubricatorCommand.model_validate_json(record.payload)
    except ValidationError as exc:
        return f"not a valid command in the file: {exc.errors()[0]['msg']}"
    payload = sign_command(command, line=client.keys.line, kid=kid, key=key)
    try:
        answer = client.command(payload, timeout_s=COMMAND_TIMEOUT_S)
    except BusClientError as exc:
        return str(exc)
    if answer.get("accepted"):
        return None
    return f"the twin refused it: {answer.get('reason', 'refused')}"

