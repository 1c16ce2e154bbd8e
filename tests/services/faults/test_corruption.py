"""A corrupted newest snapshot or journal row, damaged on disk.

The daemon runs with small snapshot intervals, stops, and a byte is changed where a
snapshot's bytes lie (its own file, ``services.daemon.journal``) or an event's (the SQLite
file itself). A bad snapshot is passed over for the one
before it plus the journal (the state is exactly that of an uninterrupted run); a bad row
stops the start with a message naming its position.
"""

import logging
import re
import sqlite3
from pathlib import Path

import pytest

from schemas.loading import load_line
from services.daemon.daemon import Daemon, DaemonError
from services.daemon.journal import SNAPSHOT_DIR, Journal, JournalCorrupt
from services.daemon.settings import DaemonSettings
from tests.services.demo_day import event_stream
from tests.services.faults.common import journaled_ids, reference
from tests.services.zenoh_util import free_port, listen_settings, wait_for

EVENTS = event_stream(40)


def settings(state_dir: Path) -> DaemonSettings:
    return DaemonSettings(
        state_dir=state_dir, zenoh=listen_settings(free_port()), snapshot_every=10,
        mcap_log=False,
    )


def run(state_dir: Path, items: list[tuple[str, str, bytes]], chunk: int = 10) -> None:
    """A daemon takes the events in chunks (a snapshot after each), then stops."""
    daemon = Daemon(settings(state_dir), [load_line("demo")])
    daemon.start()
    try:
        seq0 = daemon.read("demo", lambda h: h.seq)
        for start in range(0, len(items), chunk):
            for kind, _, payload in items[start:start + chunk]:
                daemon.submit("demo", kind, payload)  # type: ignore[arg-type]
            done = seq0 + min(start + chunk, len(items))
            wait_for(lambda d=done: daemon.read("demo", lambda h: h.seq) == d, what="chunk applied")
    finally:
        daemon.stop()


def flip_byte_in_file(path: Path, needle: bytes, offset: int) -> None:
    """Change one byte of the file where ``needle`` lies (it must occur exactly once)."""
    raw = bytearray(path.read_bytes())
    at = raw.find(needle)
    assert at >= 0 and raw.find(needle, at + 1) < 0, "needle not found once in the file"
    raw[at + offset] ^= 0x01
    path.write_bytes(bytes(raw))


def snapshot_positions(state_dir: Path) -> list[int]:
    db = sqlite3.connect(state_dir / "journal.sqlite3")
    try:
        return [r[0] for r in db.execute("SELECT pos FROM snapshots ORDER BY pos")]
    finally:
        db.close()


def snapshot_path(state_dir: Path, pos: int) -> Path:
    """The file a snapshot row points to (snapshots are files beside the journal)."""
    db = sqlite3.connect(state_dir / "journal.sqlite3")
    try:
        name = db.execute("SELECT file FROM snapshots WHERE pos = ?", (pos,)).fetchone()[0]
    finally:
        db.close()
    return state_dir / SNAPSHOT_DIR / name


def restored_state(state_dir: Path) -> tuple[bytes, int]:
    daemon = Daemon(settings(state_dir), [load_line("demo")])
    daemon.start()
    try:
        return daemon.read("demo", lambda h: (h.model.snapshot().to_bytes(), h.seq))
    finally:
        daemon.stop()


def refuses_to_start(state_dir: Path, error: type[Exception], match: str) -> None:
    daemon = Daemon(settings(state_dir), [load_line("demo")])
    try:
        daemon.start()
    except error as exc:
        assert re.search(match, str(exc)), str(exc)
        return
    daemon.stop()  # started, which it must not: leave no Zenoh threads behind
    raise AssertionError(f"the daemon started on {state_dir}; it should refuse ({match})")


def test_a_corrupt_newest_snapshot_falls_back_to_the_previous_one_and_the_journal(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    state = tmp_path / "state"
    run(state, EVENTS[:30])
    run(state, EVENTS[30:], chunk=3)  # the newest snapshots are some events apart
    positions = snapshot_positions(state)
    assert len(positions) >= 2
    newest = positions[-1]
    path = snapshot_path(state, newest)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01  # one bit in the middle of the newest snapshot's file
    path.write_bytes(bytes(raw))
    journal = Journal(state / "journal.sqlite3")
    try:  # the damage is where it was meant to be: the newest snapshot, only
        assert [ok for _, _, ok in journal.snapshots_newest_first("demo")] == [
            False, *[True] * (len(positions) - 1)
        ]
    finally:
        journal.close()
    with caplog.at_level(logging.WARNING, logger="services.daemon.daemon"):
        got, seq = restored_state(state)
    want = reference(EVENTS)
    assert got == want.model.snapshot().to_bytes() and seq == want.seq
    assert f"fell back to the snapshot at journal position {positions[-2]}" in caplog.text
    stored = journaled_ids(state)  # retention keeps the journal back to the oldest snapshot
    assert stored and stored == [event_id for _, event_id, _ in EVENTS][-len(stored):]


def test_no_usable_snapshot_refuses_to_start_naming_each(tmp_path: Path) -> None:
    state = tmp_path / "state"
    run(state, EVENTS[:20])
    db = sqlite3.connect(state / "journal.sqlite3")
    db.execute("UPDATE snapshots SET sha256 = 'f' || substr(sha256, 2)")  # every one wrong
    db.commit()
    db.close()
    refuses_to_start(state, DaemonError, r"no snapshot is usable \(at position \d+: SHA-256")


def test_a_corrupt_journal_row_refuses_to_start_naming_its_position(tmp_path: Path) -> None:
    state = tmp_path / "state"
    run(state, EVENTS[:20], chunk=20)
    db = sqlite3.connect(state / "journal.sqlite3")
    last = db.execute("SELECT MAX(pos) FROM snapshots").fetchone()[0]
    db.close()
    # rows after the newest snapshot: the stop snapshot holds all, so remove it and the rows
    # after the one before are replayed
    run_tail = EVENTS[20:26]
    run(state, run_tail, chunk=len(run_tail))
    db = sqlite3.connect(state / "journal.sqlite3")
    db.execute("DELETE FROM snapshots WHERE pos > ?", (last,))
    db.commit()
    target = last + 3
    payload = bytes(db.execute("SELECT payload FROM events WHERE pos = ?", (target,)).fetchone()[0])
    db.close()
    # one digit of the stored JSON changed: still valid JSON, a different event
    digit = next(i for i in range(len(payload) - 1, 0, -1) if payload[i:i + 1].isdigit())
    flip_byte_in_file(state / "journal.sqlite3", payload, digit)
    refuses_to_start(state, JournalCorrupt, f"journal row at position {target} .* is corrupt")


def test_a_journal_made_before_checksums_is_read_unchecked(tmp_path: Path) -> None:
    path = tmp_path / "journal.sqlite3"
    old = sqlite3.connect(path)
    old.executescript(
        "CREATE TABLE events (pos INTEGER PRIMARY KEY AUTOINCREMENT, line TEXT NOT NULL, "
        "kind TEXT NOT NULL, topic TEXT NOT NULL, payload BLOB NOT NULL, received_ns INTEGER NOT NULL);"
        "CREATE TABLE snapshots (line TEXT NOT NULL, pos INTEGER NOT NULL, taken_ns INTEGER NOT NULL, "
        "data BLOB NOT NULL, PRIMARY KEY (line, pos));"
        "INSERT INTO events (line, kind, topic, payload, received_ns) VALUES ('a', 'passage', 't', x'01', 0);"
        "INSERT INTO snapshots VALUES ('a', 1, 0, x'02');"
    )
    old.close()
    journal = Journal(path)
    try:
        assert [e.payload for e in journal.entries_after("a", 0)] == [b"\x01"]
        assert list(journal.snapshots_newest_first("a")) == [(1, b"\x02", True)]
        journal.append([("a", "passage", "t", b"\x03")])
        journal.save_snapshot("a", 2, b"\x04")
        assert [e.payload for e in journal.entries_after("a", 0)] == [b"\x01", b"\x03"]
        assert list(journal.snapshots_newest_first("a"))[0] == (2, b"\x04", True)
        journal._db.execute("UPDATE events SET payload = x'05' WHERE pos = 2")
        with pytest.raises(JournalCorrupt, match="position 2"):
            list(journal.entries_after("a", 0))
    finally:
        journal.close()
