"""Crash tests: SIGKILL the daemon process at random points while events flow.

The test's own Zenoh session listens; each daemon process connects to it (so a restarted
daemon finds the test at once). The sender streams events in order and, after every
restart, re-sends from the first event without an ack (at-least-once delivery; the daemon
ignores the duplicates). After every kill, every acknowledged event must be in the journal;
at the end the state must be bit-identical to an uninterrupted run of the same events.

Run with the default snapshot interval (every restart replays the whole journal from empty)
and with small ones (7, 64 accepted events: restarts load a periodic snapshot and replay the
journal tail after it), so a snapshot taken one entry ahead, or a tail left unreplayed,
loses events and fails the final comparison.
"""

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.bus.settings import ZenohSettings
from services.core.handler import TwinHandler
from services.core.state_codec import restore_handler
from services.daemon.journal import SNAPSHOT_DIR, read_snapshot_data
from services.log.layout import day_files
from services.log.reader import read_day
from services.log.recovery import is_unfinished
from tests.services.demo_day import daemon_line, demo_line, event_stream
from tests.services.zenoh_util import free_port, wait_for
from twin.model import TwinModel
from twin.summary import zone_balances

ROOT = Path(__file__).resolve().parents[3]

BLOCK = zenoh.CongestionControl.BLOCK  # the default, DROP, loses events under load


class Sender:
    """Streams events in order from the first one without an ack, until told to stop."""

    def __init__(self, session: zenoh.Session, rate_per_s: float, passages: int) -> None:
        self.session = session
        self.rate = rate_per_s
        self.events = event_stream(passages)
        self.acked: set[str] = set()
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        session.declare_subscriber("lubtwin/demo/acks", self._on_ack)
        self.publishers = {
            kind: session.declare_publisher(f"lubtwin/demo/events/{kind}", congestion_control=BLOCK)
            for kind in ("passage", "dispense")
        }

    def _on_ack(self, sample: zenoh.Sample) -> None:
        ack = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.acked.add(ack["event_id"])

    def wait_for_acks(self, count: int, timeout_s: float) -> None:
        """Until ``count`` events are acked in all (or the events run out, or the timeout)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.acked) >= min(count, len(self.events)):
                    return
            time.sleep(0.01)

    def first_unacked(self) -> int:
        with self.lock:
            for index, (_, event_id, _) in enumerate(self.events):
                if event_id not in self.acked:
                    return index
        return len(self.events)

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _run(self) -> None:
        # A put before the restarted daemon's subscription has reached this session goes
        # nowhere; the event would come back only after the next kill, far beyond the reorder
        # window, and be applied late. A sender waits until someone listens.
        deadline = time.monotonic() + 30.0
        while not all(p.matching_status.matching for p in self.publishers.values()):
            if self._stop.is_set() or time.monotonic() > deadline:
                return
            time.sleep(0.005)
        start = self.first_unacked()
        for kind, _, payload in self.events[start:]:
            if self._stop.is_set():
                return
            self.publishers[kind].put(payload)
            time.sleep(1.0 / self.rate)


def start_daemon(
    port: int, state_dir: Path, env: dict[str, str] | None = None
) -> subprocess.Popen[str]:
    """Start a daemon; retry while the network still holds the killed one's liveliness token
    (Zenoh drops it when it notices the dead link, normally at once)."""
    for _ in range(20):
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli.main", "daemon", "--config", "demo",
             "--state-dir", str(state_dir), "--connect", f"tcp/127.0.0.1:{port}",
             "--no-multicast", "--no-http"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "LUBTWIN_LIVELINESS_TIMEOUT_S": "0.3", **(env or {})},
        )
        assert proc.stdout is not None and proc.stderr is not None
        line = proc.stdout.readline()
        if "ready" in line:
            proc.stderr.close()  # not read any further; a full pipe must not block the daemon
            return proc
        _, err = proc.communicate(timeout=30)
        proc.stdout.close()
        assert "already served" in err, f"daemon did not start (exit {proc.returncode}): {err}"
        time.sleep(0.3)
    raise AssertionError("the killed daemon's liveliness token never went away")


def end(proc: subprocess.Popen[str], sig: int) -> None:
    proc.send_signal(sig)
    proc.wait(timeout=30)
    assert proc.stdout is not None
    proc.stdout.close()


def journaled_ids(state_dir: Path) -> list[str]:
    db = sqlite3.connect(f"file:{state_dir / 'journal.sqlite3'}?mode=ro", uri=True)
    try:
        rows = db.execute("SELECT payload FROM events WHERE kind != 'command' ORDER BY pos")
        return [json.loads(bytes(r[0]))["event_id"] for r in rows]
    finally:
        db.close()


def durable(state_dir: Path) -> tuple[set[str], list[str]]:
    """What a restart has: (event ids the oldest kept snapshot includes, ids stored after it).

    Compaction deletes the journal up to the oldest kept snapshot, whose ``seen_ids`` still
    name those events; an id stored after it must not be among them (stored twice).
    """
    path = state_dir / "journal.sqlite3"
    if not path.exists():
        return set(), []
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        oldest = db.execute(
            "SELECT pos, data, file FROM snapshots WHERE line = 'demo' ORDER BY pos LIMIT 1"
        ).fetchone()
        after = -1 if oldest is None else int(oldest[0])
        rows = db.execute(
            "SELECT payload FROM events WHERE kind != 'command' AND pos > ? ORDER BY pos", (after,)
        ).fetchall()
    finally:
        db.close()
    base = set() if oldest is None else set(restore_handler(
        demo_line(), read_snapshot_data(state_dir / SNAPSHOT_DIR, oldest[1], oldest[2])
    ).seen_ids)
    return base, [json.loads(bytes(r[0]))["event_id"] for r in rows]


def restart_point(state_dir: Path) -> tuple[int | None, int]:
    """(position of the newest snapshot or None, newest journal position): what a restart
    loads, and where the tail it replays ends."""
    path = state_dir / "journal.sqlite3"
    if not path.exists():
        return None, 0
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        snap = db.execute("SELECT MAX(pos) FROM snapshots WHERE line = 'demo'").fetchone()[0]
        last = db.execute("SELECT MAX(pos) FROM events WHERE line = 'demo'").fetchone()[0]
        return snap, int(last or 0)
    finally:
        db.close()


@pytest.mark.parametrize(
    ("snapshot_every", "kills", "passages", "alive_s"),
    [
        (1000, 20, 250, (0.05, 0.5)),  # no snapshot before the end: whole-journal replays
        (7, 6, 100, (0.15, 0.6)),  # a snapshot every few batches: short tails
        (64, 6, 100, (0.15, 0.6)),  # snapshots across restarts: longer tails
    ],
    ids=["no-snapshot", "snapshot-every-7", "snapshot-every-64"],
)
def test_sigkill_at_random_points_loses_nothing_and_applies_nothing_twice(
    tmp_path: Path, snapshot_every: int, kills: int, passages: int, alive_s: tuple[float, float]
) -> None:
    rng = random.Random(20261213)
    port = free_port()
    config = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    state_dir = tmp_path / "state"
    env = {"LUBTWIN_SNAPSHOT_EVERY": str(snapshot_every)}
    # a snapshot every 7 events of a state with the assimilation ensemble (16 members: some 17
    # times the rail arrays) takes most of a short life on a loaded machine, so few restarts
    # would find one: that variant runs without the ensemble; the others run the default
    ensemble = snapshot_every != 7
    if not ensemble:
        env["LUBTWIN_ENSEMBLE_MEMBERS"] = "0"
    every = event_stream(passages)
    from_snapshot = 0  # restarts that load a snapshot and replay a journal tail after it
    with zenoh.open(config.zenoh_config()) as session:
        sender = Sender(session, rate_per_s=150.0, passages=passages)
        killed = 0
        unfinished = 0  # killed daemons leave MCAP files without a footer
        while killed < kills and sender.first_unacked() < len(every):
            snap, last = restart_point(state_dir)
            from_snapshot += snap is not None and last > snap
            proc = start_daemon(port, state_dir, env)
            with sender.lock:
                before = len(sender.acked)
            sender.start()
            # the random life counts from the first new ack, so a loaded machine's slow start
            # cannot turn a kill into one that lands before anything was taken
            sender.wait_for_acks(before + 1, timeout_s=30.0)
            time.sleep(rng.uniform(*alive_s))
            end(proc, signal.SIGKILL)
            sender.stop()
            killed += 1
            with sender.lock:
                acked = set(sender.acked)
            base, stored = durable(state_dir)
            assert acked <= base | set(stored), "an ack was sent for an event not in the journal"
            assert len(stored) == len(set(stored)), "an event was stored twice"
            assert not base & set(stored), "an event was stored again after a snapshot held it"
            unfinished += sum(is_unfinished(p) for p in day_files(state_dir / "mcap", "demo"))
        assert killed == kills, "the events ran out before every kill point was reached"
        snap, last = restart_point(state_dir)
        from_snapshot += snap is not None and last > snap
        if snapshot_every < 1000:
            # most restarts load a snapshot and a tail after it: not the first (empty), not one
            # whose kill landed at a snapshot, not an early one before the first snapshot of
            # 64 events (how many events a life takes depends on the machine's load)
            assert from_snapshot >= kills // 2, f"{from_snapshot} restarts from a snapshot"
        else:
            assert from_snapshot == 0
        proc = start_daemon(port, state_dir, env)
        try:
            sender.start()
            wait_for(
                lambda: sender.first_unacked() == len(every), timeout=60.0, what="every event acknowledged"
            )
            sender.stop()
            replies = [r.ok for r in session.get("lubtwin/demo/state/snapshot", timeout=10.0) if r.ok]
            assert len(replies) == 1
            snapshot = replies[0].payload.to_bytes()
        finally:
            end(proc, signal.SIGTERM)
    line = daemon_line() if ensemble else demo_line()  # the config as the daemon runs it
    crashed = restore_handler(line, snapshot)
    reference = TwinHandler(TwinModel(line))
    for kind, _, payload in every:
        assert reference.handle_raw(kind, payload).accepted  # type: ignore[arg-type]
    for key in line.rails:
        assert np.array_equal(crashed.model.rail_mg(*key), reference.model.rail_mg(*key)), key
        assert np.array_equal(crashed.model.tor_mg[key], reference.model.tor_mg[key]), key
        assert np.array_equal(crashed.model.adhesion_field(*key), reference.model.adhesion_field(*key))
    assert crashed.model.snapshot().to_bytes() == reference.model.snapshot().to_bytes()
    # the zone ledgers too (in the snapshot's bytes; said here in so many words)
    assert zone_balances(crashed.model) == zone_balances(reference.model)
    assert crashed.counters.passages_applied == passages
    assert crashed.seq == reference.seq  # every event applied exactly once
    ids = [event_id for _, event_id, _ in every]
    base, stored = durable(state_dir)
    assert not base & set(stored) and base | set(stored) == set(ids)
    assert stored == ids[len(ids) - len(stored):]  # each stored once, in order
    if snapshot_every >= 1000:
        assert journaled_ids(state_dir) == ids  # no snapshot before the end: nothing compacted
    else:  # restarts met a compacted journal (retention keeps it back to the oldest snapshot)
        assert len(journaled_ids(state_dir)) < len(ids)
    # every day file a killed daemon left unfinished was recovered by the next start
    assert unfinished > 0
    files = day_files(state_dir / "mcap", "demo")
    assert files and not any(is_unfinished(p) for p in files)
    logged = set()
    for path in files:
        log = read_day(path)
        assert log.config().id == "demo" and log.snapshot is not None
        logged |= {json.loads(r.payload).get("event_id") for r in log.inputs()}
    # inputs not flushed before a kill are lost from the log (the journal has them), so the
    # log holds at most every event
    assert logged <= {event_id for _, event_id, _ in every} | {None}
