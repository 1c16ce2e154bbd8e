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
from pydantic import ValidationError

from services.bus.client import BusClientError, TwinClient
from services.bus.codec import ENCODING_JSON, decode_ack, decode_error_report, json_bytes
from services.bus.keys import LineKeys, rename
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


@dataclass
class _Answers:
    """Acks and error reports of the replayed line, counted as they come (thread-safe)."""

    sent_ids: set[str] = field(default_factory=set)
    acks: int = 0
    duplicates: int = 0
    errors: int = 0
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
            self.last_seq = max(self.last_seq, ack.seq)
            self.cond.notify_all()

    def on_error(self, sample: zenoh.Sample) -> None:
        try:
            report = decode_error_report(sample.payload.to_bytes())
        except ValidationError:
            reason = "?"
        else:
            if report.topic.endswith("/command/lubricator"):
                return  # commands are answered by their query
            reason = report.reason
        with self.cond:
            self.errors += 1
            self.reasons[reason.split(":")[0][:80]] += 1
            self.cond.notify_all()

    def wait(self, count: int, timeout_s: float) -> bool:
        """Wait until ``count`` inputs are answered; False on timeout."""
        with self.cond:
            return self.cond.wait_for(lambda: self.answered >= count, timeout=timeout_s)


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
    held_before: int | None = None
    """Events of the selection the twin held before the replay (None: not asked)."""
    events_in_selection: int = 0
    not_sent: bool = False
    warnings: list[str] = field(default_factory=list)
    last_seq: int = 0
    wall_s: float = 0.0
    span_s: float = 0.0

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
        if self.duplicates and self.duplicates == self.events_sent:
            out.append(f"the twin already held {self.duplicates} of {self.events_sent} events "
                       "(same ids): nothing applied")
        elif self.duplicates:
            out.append(f"the twin already held {self.duplicates} of {self.events_sent} events "
                       "(same ids): those were ignored")
        for reason, n in self.error_reasons.most_common(5):
            out.append(f"  rejected {n}: {reason}")
        if self.commands_sent or self.commands_skipped:
            out.append(f"commands: {self.commands_sent} sent, {self.commands_skipped} skipped "
                       "(recorded commands carry no key: give LUBTWIN_COMMAND_KEY to send them)")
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
    command_key: str | None = None,
    progress: Callable[[], None] | None = None,
) -> BusReport:
    """Publish the file's selected inputs to a line on the bus (module docs); the report.

    ``speed``: recorded spacing divided by it; None: as fast as the twin keeps up (at most
    ``max_in_flight`` inputs unanswered). ``wait_for_acks=False`` publishes on timing alone
    (no twin needed, e.g. to a recorder).
    """
    if speed is not None and not speed > 0:
        raise ReplayError(f"--speed must be positive, got {speed}")
    if max_in_flight < 1:
        raise ReplayError(f"at most {max_in_flight} inputs in flight: give 1 or more")
    config = replay_config(day, None, as_line)
    name = config.id
    source = file_line(day)
    records = list((selection or Selection()).select(day.inputs(), source))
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
            start = start_handler(day, model_line)
            if not start.seen_ids <= twin.seen_ids:
                report.warnings.append(
                    f"the twin on {client.keys.root} does not hold the state this file starts from "
                    f"(seq {start.seq}, {len(start.seen_ids - twin.seen_ids)} of its events "
                    "missing): the end state will differ from the recorded day's; start the "
                    f"daemon with --from-mcap {day.path} to reproduce it"
                )
    declared: list[Any] = []
    try:
        if wait_for_acks:
            keys = LineKeys(name)
            declared.append(session.declare_subscriber(keys.acks, answers.on_ack))
            declared.append(session.declare_subscriber(keys.errors, answers.on_error))
        # let our subscriptions reach the daemon, and a new session learn the routes of others
        time.sleep(SETTLE_S)
        publishers: dict[str, zenoh.Publisher] = {}
        started = time.monotonic()
        first_log = records[0].receive_time_ns if records else 0
        last_log = first_log
        sent = 0
        for record in records:
            last_log = max(last_log, record.receive_time_ns)  # a logged wall clock may step back
            if speed is not None:
                due = started + (last_log - first_log) / NS / speed
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            key = rename(record.topic, source, name)
            if record.kind == "command":
                if wait_for_acks:
                    answers.wait(sent, answer_timeout_s)  # commands apply in order
                if _send_command(client, record.payload, command_key):
                    report.commands_sent += 1
                else:
                    report.commands_skipped += 1
                continue
            if (
                wait_for_acks and sent - answers.answered >= max_in_flight
                and not answers.wait(sent - max_in_flight + 1, answer_timeout_s)
            ):
                raise ReplayError(
                    f"the twin on {client.keys.root} stopped answering: {sent - answers.answered} "
                    f"events without an ack or error for {answer_timeout_s:g} s"
                )
            publisher = publishers.get(key)
            if publisher is None:
                publisher = session.declare_publisher(
                    key, encoding=ENCODING_JSON, congestion_control=zenoh.CongestionControl.BLOCK
                )
                publishers[key] = publisher
                declared.append(publisher)
            publisher.put(record.payload)
            sent += 1
            report.sent[record.kind] += 1
            if progress is not None:
                progress()
        if wait_for_acks:
            answers.wait(sent, answer_timeout_s)
        report.wall_s = time.monotonic() - started
        if records:
            report.span_s = (max(r.event_time_ns for r in records)
                             - min(r.event_time_ns for r in records)) / NS
    finally:
        for entity in reversed(declared):
            entity.undeclare()
    with answers.cond:
        report.acks, report.duplicates, report.errors = answers.acks, answers.duplicates, answers.errors
        report.error_reasons = Counter(answers.reasons)
        report.last_seq = answers.last_seq
        report.unanswered = max(0, sent - answers.answered) if wait_for_acks else 0
    return report


def _send_command(client: TwinClient, payload: bytes, command_key: str | None) -> bool:
    """Send a recorded command with the key; False if there is no key or it was refused."""
    if command_key is None:
        return False
    try:
        body = json.loads(payload)
    except ValueError:
        return False
    if not isinstance(body, dict):
        return False
    body["api_key"] = command_key
    try:
        answer = client.command(json_bytes(body), timeout_s=COMMAND_TIMEOUT_S)
    except BusClientError:
        return False
    return bool(answer.get("accepted"))

