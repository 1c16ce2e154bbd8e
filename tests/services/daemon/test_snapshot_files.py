"""Snapshots as files beside the journal (``services.daemon.journal``): layout, locking,
crashes between a file and its row, and state directories from before (snapshots in the
database) that must still start.
"""

import hashlib
import sqlite3
import subprocess
import sys
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import pytest

from schemas.loading import load_line
from services.core.handler import HandlerSettings, TwinHandler
from services.daemon.daemon import Daemon
from services.daemon.journal import SNAPSHOT_DIR, Journal, row_crc32
from services.daemon.state_dir import export_state, import_state, verify_state
from tests.services.daemon.test_retention import events, settings, uninterrupted
from tests.services.demo_day import daemon_line
from tests.services.zenoh_util import wait_for
from twin.model import TwinModel, geometry_hash

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture
def journal(tmp_path: Path) -> Iterator[Journal]:
    opened = Journal(tmp_path / "journal.sqlite3")
    yield opened
    opened.close()


def snapshot_rows(path: Path) -> list[tuple[int, int, str | None, str | None]]:
    """(pos, bytes in the row's blob, file, sha256) of every snapshot row, by position."""
    with sqlite3.connect(path) as db:
        return [(int(p), int(n), f, s) for p, n, f, s in db.execute(
            "SELECT pos, length(data), file, sha256 FROM snapshots ORDER BY pos"
        )]


def files_on_disk(journal_path: Path) -> list[str]:
    root = journal_path.parent / SNAPSHOT_DIR
    return sorted(str(p.relative_to(root)) for p in root.glob("*/*"))


def test_a_snapshot_is_a_file_its_row_points_to_and_dropped_ones_go_with_their_rows(
    journal: Journal,
) -> None:
    for pos in (3, 6, 9):
        data = b"state at %d " % pos * 1000
        assert journal.save_snapshot("a", pos, data, keep=2) == len(data)
    rows = snapshot_rows(journal.path)
    assert [(p, n) for p, n, _, _ in rows] == [(6, 0), (9, 0)]  # the blobs stay empty
    for pos, _, file, sha in rows:
        assert file is not None and file.startswith("a/")
        stored = (journal.snapshot_dir / file).read_bytes()
        assert stored == b"state at %d " % pos * 1000
        assert sha == hashlib.sha256(stored).hexdigest()  # computed independently here
    assert files_on_disk(journal.path) == sorted(f for _, _, f, _ in rows if f is not None)
    assert journal.latest_snapshot("a") == (9, b"state at 9 " * 1000)
    # a snapshot written at a position that has one replaces it, and its file
    journal.save_snapshot("a", 9, b"again", keep=2)
    assert journal.latest_snapshot("a") == (9, b"again")
    assert len(files_on_disk(journal.path)) == 2
    # compaction drops the files of the snapshots it drops
    journal.append([("a", "passage", "t", b"x")] * 12)
    journal.save_snapshot("a", 12, b"twelve", keep=3)
    journal.compact("a", 2)
    assert [p for p, _, _ in journal.snapshots("a")] == [12, 9]
    assert len(files_on_disk(journal.path)) == 2


def test_a_writer_streams_the_snapshot_into_its_file(journal: Journal) -> None:
    def write(file: object) -> None:
        for k in range(100):
            file.write(b"%06d" % k)  # type: ignore[attr-defined]

    size = journal.save_snapshot("a", 1, write)
    want = b"".join(b"%06d" % k for k in range(100))
    assert size == len(want) and journal.latest_snapshot("a") == (1, want)
    assert list(journal.snapshots_newest_first("a")) == [(1, want, True)]


def test_an_append_does_not_wait_for_a_snapshot_being_written(journal: Journal) -> None:
    """The journal's lock and SQLite's one writer are free while a snapshot's file is written.

    The worker's next commit goes on (it waited 93-150 ms behind the blob in the database).
    The snapshot's writer (the daemon's: the encoding itself) is held halfway.
    """
    release = threading.Event()
    writing = threading.Event()

    def slow_writer(file: IO[bytes]) -> None:
        file.write(b"big" * 50_000)
        writing.set()
        release.wait(10.0)
        file.write(b"big" * 50_000)

    saver = threading.Thread(target=journal.save_snapshot, args=("a", 0, slow_writer))
    saver.start()
    try:
        assert writing.wait(5.0)
        done = threading.Event()
        appender = threading.Thread(target=lambda: (journal.append(
            [("a", "passage", "t", b"next")]), done.set()))
        appender.start()
        # the append commits while the snapshot is still being written
        assert done.wait(5.0), "append waited for the snapshot being written"
        assert saver.is_alive()
    finally:
        release.set()
        saver.join(10.0)
    assert journal.latest_snapshot("a") == (0, b"big" * 100_000)
    assert [e.payload for e in journal.entries_after("a", 0)] == [b"next"]


CRASH = textwrap.dedent("""
    import os, sys
    from pathlib import Path
    from services.daemon.journal import Journal
    journal = Journal(Path(sys.argv[1]))
    journal.append([("a", "passage", "t", b"%d" % k) for k in range(10)])
    journal.save_snapshot("a", 5, b"good at 5")
    if sys.argv[2] == "before-row":  # the file is durable; the process dies before its row
        journal.file_hook = lambda name: os._exit(9)
        journal.save_snapshot("a", 10, b"never pointed to")
    else:  # the process dies halfway through writing the file
        def half(file):
            file.write(b"half")
            file.flush()
            os._exit(9)
        journal.save_snapshot("a", 10, half)
""")


@pytest.mark.parametrize("where", ["before-row", "mid-file"])
def test_a_crash_while_a_snapshot_is_saved_keeps_the_last_good_one(tmp_path: Path, where: str) -> None:
    path = tmp_path / "journal.sqlite3"
    crashed = subprocess.run([sys.executable, "-c", CRASH, str(path), where], cwd=ROOT, check=False)
    assert crashed.returncode == 9
    left = files_on_disk(path)
    assert len(left) == 2  # the good one, and the one of the crash (whole or a .tmp)
    journal = Journal(path)
    try:
        # the last good snapshot stands, with the journal after it; the crash's file is gone
        assert journal.latest_snapshot("a") == (5, b"good at 5")
        assert [e.pos for e in journal.entries_after("a", 5)] == [6, 7, 8, 9, 10]
        assert files_on_disk(path) == [f for _, _, f, _ in snapshot_rows(path) if f is not None]
    finally:
        journal.close()


OLD_SCHEMA = """
CREATE TABLE events (pos INTEGER PRIMARY KEY AUTOINCREMENT, line TEXT NOT NULL,
    kind TEXT NOT NULL, topic TEXT NOT NULL, payload BLOB NOT NULL, received_ns INTEGER NOT NULL,
    crc32 INTEGER);
CREATE INDEX events_line_pos ON events (line, pos);
CREATE TABLE snapshots (line TEXT NOT NULL, pos INTEGER NOT NULL, taken_ns INTEGER NOT NULL,
    data BLOB NOT NULL, sha256 TEXT, PRIMARY KEY (line, pos));
CREATE TABLE lines (line TEXT PRIMARY KEY, geometry_hash TEXT NOT NULL, config_json TEXT NOT NULL);
"""


def old_state_dir(state_dir: Path, stream: list[tuple[str, bytes]], at: int) -> None:
    """A state directory as the daemon wrote it before snapshot files.

    The snapshot of the first ``at`` events is in the database's ``data`` column; every
    event is in the journal.
    """
    state_dir.mkdir(parents=True)
    line = daemon_line()
    handler = TwinHandler(TwinModel(line), HandlerSettings())
    for kind, payload in stream[:at]:
        handler.handle_raw(kind, payload)  # type: ignore[arg-type]
    data = handler.snapshot()
    with sqlite3.connect(state_dir / "journal.sqlite3") as db:
        db.executescript(OLD_SCHEMA)
        db.execute("INSERT INTO lines VALUES (?, ?, ?)",
                   ("demo", geometry_hash(line), line.config.model_dump_json()))
        for kind, payload in stream:
            topic = f"lubtwin/demo/events/{kind}"
            db.execute("INSERT INTO events (line, kind, topic, payload, received_ns, crc32) "
                       "VALUES ('demo', ?, ?, ?, 0, ?)",
                       (kind, topic, payload, row_crc32("demo", kind, topic, payload)))
        db.execute("INSERT INTO snapshots VALUES ('demo', ?, 0, ?, ?)",
                   (at, data, hashlib.sha256(data).hexdigest()))


def test_a_state_directory_with_snapshots_in_the_database_starts_and_moves_to_files(
    tmp_path: Path,
) -> None:
    stream = events(12)
    state_dir = tmp_path / "state"
    old_state_dir(state_dir, stream[:-6], at=len(stream) // 2)
    assert verify_state(state_dir) == []  # the old layout, read as it is
    daemon = Daemon(settings(state_dir, mcap_log=False, snapshots_keep=3), [load_line("demo")])
    daemon.start()
    try:
        # the old snapshot plus the journal after it: exactly the uninterrupted state
        assert daemon.read("demo", lambda h: h.snapshot()) == uninterrupted(stream[:-6])
        for kind, payload in stream[-6:]:
            daemon.submit("demo", kind, payload)  # type: ignore[arg-type]
        wait_for(lambda: daemon.read("demo", lambda h: h.seq) == len(stream), what="tail applied")
    finally:
        daemon.stop()
    rows = snapshot_rows(state_dir / "journal.sqlite3")
    assert rows[0][2] is None and rows[0][1] > 0  # the old one: still in its blob
    assert all(f is not None and n == 0 for _, n, f, _ in rows[1:])  # the new ones: files
    assert verify_state(state_dir) == []
    # an export carries both kinds; the import restores the same state
    export_state(state_dir, tmp_path / "backup.tar.gz")
    import_state(tmp_path / "backup.tar.gz", tmp_path / "restored")
    assert files_on_disk(tmp_path / "restored" / "journal.sqlite3") == files_on_disk(
        state_dir / "journal.sqlite3")
    restarted = Daemon(settings(tmp_path / "restored", mcap_log=False), [load_line("demo")])
    restarted.start()
    try:
        assert restarted.read("demo", lambda h: h.snapshot()) == uninterrupted(stream)
    finally:
        restarted.stop()
