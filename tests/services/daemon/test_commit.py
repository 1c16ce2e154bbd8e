"""Commit before ack, deterministically; a duplicate inside one batch stored once.

A daemon process started with ``LUBTWIN_FAULT`` SIGKILLs itself at the named point of the
first batch it stores: just before the journal commit, or just after it and before anything
is published. The test's Zenoh session listens and the daemon connects to it, as in the
crash test (``test_crash``), whose sender and process helpers these tests share.
"""

import json
import signal
import time
from pathlib import Path

import pytest
import zenoh

from schemas.events import Ack
from schemas.loading import load_line
from services.bus.settings import ZenohSettings
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from services.log.layout import day_files
from services.log.reader import read_day
from tests.services.daemon.test_crash import BLOCK, end, journaled_ids, start_daemon
from tests.services.demo_day import event_stream
from tests.services.zenoh_util import Collector, free_port, listen_settings, wait_for

N_EVENTS = 30


def burst(session: zenoh.Session, sent: list[tuple[str, str, bytes]]) -> None:
    """Publish events as fast as possible, once the daemon's subscription is matched."""
    publishers = {
        kind: session.declare_publisher(f"lubtwin/demo/events/{kind}", congestion_control=BLOCK)
        for kind in ("passage", "dispense")
    }
    wait_for(lambda: all(p.matching_status.matching for p in publishers.values()),
             what="the daemon's subscription")
    for kind, _, payload in sent:
        publishers[kind].put(payload)


def acks_of(collector: Collector) -> list[Ack]:
    return [Ack.model_validate(a) for a in collector.json()]


@pytest.mark.parametrize("point", ["kill-before-commit", "kill-after-commit"])
def test_a_kill_at_the_commit_acks_nothing_and_the_resent_batch_is_stored_once(
    tmp_path: Path, point: str
) -> None:
    sent = event_stream(250)[:N_EVENTS]
    ids = [event_id for _, event_id, _ in sent]
    port = free_port()
    config = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    state_dir = tmp_path / "state"
    with zenoh.open(config.zenoh_config()) as session:
        acks = Collector()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        proc = start_daemon(port, state_dir, {"LUBTWIN_FAULT": point})
        burst(session, sent)
        assert proc.wait(timeout=30) == -signal.SIGKILL
        assert proc.stdout is not None
        proc.stdout.close()
        time.sleep(0.5)  # an ack published before the kill has arrived by now
        assert acks.count() == 0, f"{point}: an ack left a daemon killed at its commit"
        stored = journaled_ids(state_dir)
        if point == "kill-before-commit":
            assert stored == []
        else:  # the first batch, whole: a prefix of what was sent
            assert 1 <= len(stored) <= N_EVENTS and stored == ids[: len(stored)]
        # the sender re-sends everything without an ack to a daemon without the fault
        proc = start_daemon(port, state_dir)
        try:
            burst(session, sent)
            wait_for(lambda: acks.count() >= N_EVENTS, timeout=30.0, what="an ack per event")
        finally:
            end(proc, signal.SIGTERM)
    got = acks_of(acks)
    assert [a.event_id for a in got] == ids
    assert [a.event_id for a in got if a.duplicate] == stored  # stored before: a duplicate
    assert journaled_ids(state_dir) == ids  # each event stored once


def test_a_duplicate_inside_one_batch_is_stored_once_and_answered_as_a_duplicate(
    tmp_path: Path,
) -> None:
    sent = event_stream(250)[:6]
    twice = sent[2]
    settings = DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(free_port()))
    daemon = Daemon(settings, [load_line("demo")])
    # queued before the worker starts: it takes all of them as one batch
    for kind, _, payload in [*sent[:3], twice, *sent[3:]]:
        daemon.submit("demo", kind, payload)  # type: ignore[arg-type]
    daemon.start()
    try:
        wait_for(lambda: daemon.read("demo", lambda h: h.counters.duplicates) == 1,
                 what="the copy answered")
        counters = daemon.read("demo", lambda h: h.counters)
        assert counters.accepted == len(sent) and daemon.read("demo", lambda h: h.seq) == len(sent)
    finally:
        daemon.stop()
    assert journaled_ids(settings.state_dir) == [event_id for _, event_id, _ in sent]
    (path,) = day_files(settings.mcap_dir, "demo")
    logged = [Ack.model_validate(json.loads(r.payload))
              for r in read_day(path).outputs() if r.topic == "lubtwin/demo/acks"]
    assert [(a.event_id, a.duplicate) for a in logged] == [
        *((event_id, False) for _, event_id, _ in sent[:3]),
        (twice[1], True),
        *((event_id, False) for _, event_id, _ in sent[3:]),
    ]
    first = next(a for a in logged if a.event_id == twice[1] and not a.duplicate)
    again = next(a for a in logged if a.duplicate)
    assert again.seq == first.seq  # answered after the first copy, as one at a time would
