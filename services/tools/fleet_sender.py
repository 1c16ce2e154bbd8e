"""Replay a network's day files onto the bus at once, a line per thread, timing every ack.

Each line's day goes out through ``services.tools.replay.bus.replay_to_bus`` (as fast as its
twin acks, at most ``max_in_flight`` unanswered, re-sent after an outage), all on one Zenoh
session. Beside it one subscriber sees the sender's own publications on
``lubtwin/*/events/*`` (Zenoh delivers a session's puts to its own subscribers) and another
the twins' ``lubtwin/*/acks``: an event's latency is its ack's arrival minus its first
publication, both on this process's monotonic clock (so no clock of another host enters).
"""

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from services.bus.codec import decode_ack
from services.tools.replay.bus import BusReport, replay_to_bus
from services.tools.replay.day import open_day

MAX_LINES = 1000
"""Most day files one network replay sends (a thread each)."""
SETTLE_S = 10.0
"""Longest wait after the replays for their last acks to reach the latency clock (s)."""


@dataclass
class AckClock:
    """First publication and first ack of every event, by (line, event id) (thread-safe)."""

    sent: dict[tuple[str, str], float] = field(default_factory=dict)
    acked: dict[tuple[str, str], float] = field(default_factory=dict)
    ack_samples: dict[str, int] = field(default_factory=dict)
    """Per line, the event acks seen (re-sent duplicates included): what a line's replay
    counts as its ``BusReport.acks``, from the same samples on another subscriber."""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_event(self, sample: zenoh.Sample) -> None:
        """A publication of ours: remember when an event id first went out."""
        now = time.perf_counter()
        line = str(sample.key_expr).split("/")[1]
        try:
            body = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        event_id = body.get("event_id") if isinstance(body, dict) else None
        if isinstance(event_id, str):
            with self.lock:
                self.sent.setdefault((line, event_id), now)

    def on_ack(self, sample: zenoh.Sample) -> None:
        """A twin's ack: remember when an event id was first acknowledged."""
        now = time.perf_counter()
        line = str(sample.key_expr).split("/")[1]
        try:
            ack = decode_ack(sample.payload.to_bytes())
        except ValueError:  # pydantic's ValidationError is one
            return
        with self.lock:
            self.acked.setdefault((line, ack.event_id), now)
            if ack.kind != "command":  # as the line's replay counts them
                self.ack_samples[line] = self.ack_samples.get(line, 0) + 1

    def caught_up(self, reports: dict[str, BusReport]) -> bool:
        """Whether every ack each line's replay counted has reached this clock too."""
        with self.lock:
            return all(self.ack_samples.get(n, 0) >= r.acks for n, r in reports.items())

    def latencies(self) -> dict[str, list[float]]:
        """Per line, ack minus first publication of every event acked (s)."""
        out: dict[str, list[float]] = {}
        with self.lock:
            for key, at in self.acked.items():
                sent = self.sent.get(key)
                if sent is not None:
                    out.setdefault(key[0], []).append(at - sent)
        return out


@dataclass
class NetworkReplay:
    """What a network replay did: each line's report and latencies, the wall time."""

    reports: dict[str, BusReport]
    latencies_s: dict[str, list[float]]
    wall_s: float
    failures: dict[str, str]
    """Lines whose replay raised, with why."""

    @property
    def events(self) -> int:
        """Events sent over every line."""
        return sum(r.events_sent for r in self.reports.values())

    @property
    def unanswered(self) -> int:
        """Events sent and never answered, over every line."""
        return sum(r.unanswered for r in self.reports.values())


def replay_network(
    days: list[Path], session: zenoh.Session, *, max_in_flight: int = 64,
    answer_timeout_s: float = 60.0,
) -> NetworkReplay:
    """Replay every day file (one line each) to its line at once; ``NetworkReplay``."""
    if not 1 <= len(days) <= MAX_LINES:
        raise ValueError(f"{len(days)} day files: expected 1 to {MAX_LINES}")
    clock = AckClock()
    declared = [session.declare_subscriber("lubtwin/*/events/*", clock.on_event),
                session.declare_subscriber("lubtwin/*/acks", clock.on_ack)]
    reports: dict[str, BusReport] = {}
    failures: dict[str, str] = {}
    lock = threading.Lock()

    def run(path: Path) -> None:
        try:
            report = replay_to_bus(open_day(path), session, speed=None,
                                   max_in_flight=max_in_flight, answer_timeout_s=answer_timeout_s)
        except Exception as exc:  # noqa: BLE001 - reported per line, the others go on
            with lock:
                failures[path.stem] = f"{type(exc).__name__}: {exc}"
            return
        with lock:
            reports[report.line] = report

    started = time.perf_counter()
    threads = [threading.Thread(target=run, args=(p,), name=f"replay-{p.stem}") for p in days]
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    finally:
        finished = time.perf_counter()
        # the replays' own ack subscribers and this clock's get the same samples on
        # different callbacks: the last acks of a line may reach the clock a moment later
        settle_by = time.monotonic() + SETTLE_S
        while not clock.caught_up(reports) and time.monotonic() < settle_by:
            time.sleep(0.01)
        for entity in declared:
            entity.undeclare()  # type: ignore[no-untyped-call]
    return NetworkReplay(reports, clock.latencies(), finished - started, failures)
