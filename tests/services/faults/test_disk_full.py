"""The state directory's disk full, injected at the storage boundary.

The journal's write raises SQLite's own ``database or disk is full`` inside its transaction
(``Journal.fault_hook``), as a full disk does. Events that arrive then get no ack, an error on
``errors`` each, and ``/ready`` answers 503 saying why; reads still answer. Once space returns
the sender's re-sent events are taken, and the end state is that of an uninterrupted run.
"""

import json
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from fastapi.testclient import TestClient

from schemas.loading import load_line
from services.api.app import create_app
from services.api.sources.local import LocalSource
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.demo_day import event_stream
from tests.services.faults.common import journaled_ids, reference
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for

BLOCK = zenoh.CongestionControl.BLOCK
EVENTS = event_stream(30)


class Disk:
    """Which writes fail as on a full disk."""

    def __init__(self) -> None:
        self.full: set[str] = set()

    def __call__(self, operation: str) -> None:
        if operation in self.full:
            raise sqlite3.OperationalError("database or disk is full")


@pytest.fixture
def twin(tmp_path: Path) -> Iterator[tuple[Daemon, zenoh.Session, TestClient, Disk]]:
    port = free_port()
    settings = DaemonSettings(
        state_dir=tmp_path / "state", zenoh=listen_settings(port), snapshot_every=5
    )
    daemon = Daemon(settings, [load_line("demo")])
    disk = Disk()
    daemon.journal.fault_hook = disk
    daemon.start()
    session = zenoh.open(client_config(port))
    try:
        with TestClient(create_app(LocalSource(daemon), open_source=False)) as client:
            yield daemon, session, client, disk
    finally:
        session.close()
        if daemon.session is not None:
            daemon.stop()


def subscribe(session: zenoh.Session, key: str) -> Collector:
    collector = Collector()
    session.declare_subscriber(key, collector)
    return collector


def test_disk_full_no_ack_an_error_and_503_then_resent_events_are_taken(
    twin: tuple[Daemon, zenoh.Session, TestClient, Disk],
) -> None:
    daemon, session, client, disk = twin
    acks, errors = subscribe(session, "lubtwin/demo/acks"), subscribe(session, "lubtwin/demo/errors")
    time.sleep(0.3)

    def put(items: list[tuple[str, str, bytes]]) -> None:
        for kind, _, payload in items:
            session.put(f"lubtwin/demo/events/{kind}", payload, congestion_control=BLOCK)

    def acked() -> set[str]:
        return {a["event_id"] for a in acks.json()}

    first, during, after = EVENTS[:10], EVENTS[10:20], EVENTS[20:]
    put(first)
    wait_for(lambda: acked() == {i for _, i, _ in first}, what="the first events acked")
    assert client.get("/ready").status_code == 200

    disk.full = {"append"}
    put(during)
    wait_for(lambda: errors.count() >= len(during), what="an error for every event not stored")
    time.sleep(0.3)  # an ack, if one were wrongly sent, has time to arrive
    reports = errors.json()
    assert {r["event_id"] for r in reports} == {i for _, i, _ in during}
    assert all("database or disk is full" in r["reason"] and "not stored" in r["reason"]
               for r in reports)
    assert acked() == {i for _, i, _ in first}, "an event that was not stored was acked"
    assert not set(journaled_ids(daemon.settings.state_dir)) & {i for _, i, _ in during}
    ready = client.get("/ready")
    assert ready.status_code == 503
    assert "disk is full" in ready.json()["reason"]
    assert client.get("/v1/lines/demo/state").status_code == 200  # reads still answer

    disk.full = set()
    put(during + after)  # the sender re-sends what has no ack
    wait_for(lambda: acked() == {i for _, i, _ in EVENTS}, what="every event acked")
    assert client.get("/ready").status_code == 200
    assert not any(a["duplicate"] for a in acks.json())
    daemon.stop()
    # nothing acked lost, nothing stored twice, the state of an uninterrupted run
    # (retention keeps the journal back to the oldest kept snapshot: a suffix, each once)
    stored = journaled_ids(daemon.settings.state_dir)
    assert stored and stored == [i for _, i, _ in EVENTS][-len(stored):]
    restarted = Daemon(daemon.settings.model_copy(update={"zenoh": listen_settings(free_port())}),
                       [load_line("demo")])
    restarted.start()
    try:
        got = restarted.read("demo", lambda h: (h.model.snapshot().to_bytes(), h.seq))
    finally:
        restarted.stop()
    want = reference(EVENTS)
    assert got == (want.model.snapshot().to_bytes(), want.seq)


def test_a_snapshot_that_cannot_be_saved_is_reported_and_retried(
    twin: tuple[Daemon, zenoh.Session, TestClient, Disk],
) -> None:
    daemon, session, client, disk = twin
    acks, errors = subscribe(session, "lubtwin/demo/acks"), subscribe(session, "lubtwin/demo/errors")
    time.sleep(0.3)
    disk.full = {"save_snapshot"}
    for kind, _, payload in EVENTS[:12]:
        session.put(f"lubtwin/demo/events/{kind}", payload, congestion_control=BLOCK)
    # events are still stored and acked: the journal holds them, only the snapshot failed
    wait_for(lambda: acks.count() == 12, what="events acked while snapshots fail")
    wait_for(lambda: errors.count() >= 1, what="the snapshot failure reported")
    assert "snapshot not saved" in json.loads(errors.samples[0][1])["reason"]
    ready = client.get("/ready")
    assert ready.status_code == 503 and "snapshots cannot be saved" in ready.json()["reason"]
    disk.full = set()
    for kind, _, payload in EVENTS[12:20]:
        session.put(f"lubtwin/demo/events/{kind}", payload, congestion_control=BLOCK)
    wait_for(lambda: acks.count() == 20, what="events acked after space returned")
    wait_for(lambda: client.get("/ready").status_code == 200, what="/ready 200 again")
    db = sqlite3.connect(daemon.settings.state_dir / "journal.sqlite3")
    try:
        assert db.execute("SELECT MAX(pos) FROM snapshots").fetchone()[0] >= 12
    finally:
        db.close()
