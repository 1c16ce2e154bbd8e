"""Retention: the journal compacted back to the oldest kept snapshot, day logs by age and size,
and a daemon that restarts after compaction, or from an export taken while it writes, holds
the uninterrupted state bit for bit."""

import hashlib
import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from schemas.loading import load_line
from services.cli.main import main
from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.daemon.daemon import Daemon
from services.daemon.journal import SNAPSHOT_DIR, Journal
from services.daemon.settings import DaemonSettings
from services.daemon.state_dir import StateDirError, export_state, import_state, verify_state
from services.log.retention import prune_day_logs
from tests.services.demo_day import controlled_day, daemon_line
from tests.services.zenoh_util import free_port, listen_settings, wait_for
from twin.model import TwinModel


# ----- the journal on its own --------------------------------------------------------------------
@pytest.fixture
def journal(tmp_path: Path) -> Iterator[Journal]:
    opened = Journal(tmp_path / "journal.sqlite3")
    yield opened
    opened.close()


def rows(line: str, n: int) -> list[tuple[str, str, str, bytes]]:
    return [(line, "passage", f"lubtwin/{line}/events/passage", os.urandom(2000)) for _ in range(n)]


def test_compaction_keeps_the_journal_after_the_oldest_kept_snapshot_and_other_lines(
    journal: Journal,
) -> None:
    assert journal.compact("a", 2).events_deleted == 0  # no snapshot: the journal is the state
    journal.append(rows("a", 10) + rows("b", 5))  # a: 1..10, b: 11..15
    journal.save_snapshot("a", 3, b"s3", keep=5)
    assert journal.compact("a", 2).events_deleted == 0  # one snapshot: it needs a fallback
    for pos in (6, 9):
        journal.save_snapshot("a", pos, b"s%d" % pos, keep=5)
    done = journal.compact("a", 2)
    # kept: the snapshots at 6 and 9; events after 6 stay, 1..6 go; line b untouched
    assert (done.upto_pos, done.events_deleted, done.snapshots_deleted) == (6, 6, 1)
    assert [e.pos for e in journal.entries_after("a", 0)] == [7, 8, 9, 10]
    assert [p for p, _, _ in journal.snapshots("a")] == [9, 6]
    assert [e.pos for e in journal.entries_after("b", 0)] == list(range(11, 16))
    assert journal.first_pos("a") == 7 and journal.last_pos("a") == 10
    with pytest.raises(ValueError, match="at least 1"):
        journal.compact("a", 0)


def test_compaction_is_bounded_per_call_and_the_file_stops_growing(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "journal.sqlite3")
    try:
        journal.append(rows("a", 50))
        journal.save_snapshot("a", 50, b"s", keep=1)
        assert journal.compact("a", 1, max_rows=20).events_deleted == 20
        assert journal.first_pos("a") == 21
        assert journal.compact("a", 1, max_rows=20).events_deleted == 20
        assert journal.compact("a", 1, max_rows=20).events_deleted == 10
        sizes = []
        for round_ in range(12):  # a steady state: 50 events, a snapshot, compaction
            positions = journal.append(rows("a", 50))
            journal.save_snapshot("a", positions[-1], b"s", keep=1)
            assert journal.compact("a", 1).pages_freed >= 0
            sizes.append(pages(tmp_path / "journal.sqlite3"))
            assert journal.first_pos("a") == 0, round_  # everything before the snapshot went
    finally:
        journal.close()
    # 50 events of 2 kB fill some 60 pages of 4 kB: the database stays that size, where
    # without compaction it would grow by as much every round
    assert max(sizes) <= 80 and sizes[-1] <= sizes[1], sizes  # not 12 x 60
    with sqlite3.connect(tmp_path / "journal.sqlite3") as db:
        assert db.execute("PRAGMA auto_vacuum").fetchone()[0] == 2


def pages(path: Path) -> int:
    """Pages in the database as committed (WAL included), read by another connection."""
    with sqlite3.connect(path) as db:
        return int(db.execute("PRAGMA page_count").fetchone()[0])


# ----- day logs -------------------------------------------------------------------------------
def day_log(directory: Path, line: str, day: str, size: int, suffix: str = "") -> Path:
    path = directory / line / f"{line}-{day}{suffix}.mcap"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * size)
    return path


def names(directory: Path, line: str) -> list[str]:
    return sorted(p.name for p in (directory / line).iterdir())


def test_day_logs_are_kept_by_service_days_counted_back_from_the_newest(tmp_path: Path) -> None:
    for k in range(1, 6):
        day_log(tmp_path, "demo", f"2026-12-0{k}", 10)
    day_log(tmp_path, "demo", "2026-12-02", 10, ".2")
    (tmp_path / "demo" / "demo-2026-12-01.mcap.unfinished").write_bytes(b"y")
    day_log(tmp_path, "other", "2026-11-01", 10)
    assert prune_day_logs(tmp_path, "demo").removed == []  # nothing set: keep all
    gone = prune_day_logs(tmp_path, "demo", keep_days=3)
    assert names(tmp_path, "demo") == ["demo-2026-12-03.mcap", "demo-2026-12-04.mcap",
                                       "demo-2026-12-05.mcap"]
    assert len(gone.removed) == 4 and gone.kept_bytes == 30
    assert names(tmp_path, "other") == ["other-2026-11-01.mcap"]


def test_day_logs_are_kept_under_a_total_size_oldest_first_never_the_file_being_written(
    tmp_path: Path,
) -> None:
    for k, size in enumerate((400, 300, 200, 100), start=1):
        day_log(tmp_path, "demo", f"2026-12-0{k}", size)
    prune_day_logs(tmp_path, "demo", max_bytes=300)  # 1000 -> 300: the oldest two go
    assert names(tmp_path, "demo") == ["demo-2026-12-03.mcap", "demo-2026-12-04.mcap"]
    prune_day_logs(tmp_path, "demo", max_bytes=300)  # exactly at the bound: nothing goes
    assert len(names(tmp_path, "demo")) == 2
    writing = tmp_path / "demo" / "demo-2026-12-03.mcap"  # say the older one is written
    prune_day_logs(tmp_path, "demo", max_bytes=50, writing=writing)
    assert names(tmp_path, "demo") == ["demo-2026-12-03.mcap"]
    assert prune_day_logs(tmp_path, "demo", max_bytes=0, writing=writing).removed == []


# ----- a daemon ------------------------------------------------------------------------------------
SNAPSHOT_EVERY = 7


def events(n: int) -> list[tuple[str, bytes]]:
    out = []
    for passage, dispenses in controlled_day(n)[0]:
        out += [("dispense", dispense_event(d).model_dump_json().encode()) for d in dispenses]
        out.append(("passage", passage_event(passage).model_dump_json().encode()))
    return out


def settings(state_dir: Path, **changes: object) -> DaemonSettings:
    values: dict[str, object] = {
        "state_dir": state_dir, "zenoh": listen_settings(free_port()),
        "snapshot_every": SNAPSHOT_EVERY, "snapshots_keep": 2, "batch_max": 3, **changes,
    }
    return DaemonSettings.model_validate(values)


def uninterrupted(stream: list[tuple[str, bytes]]) -> bytes:
    handler = TwinHandler(TwinModel(daemon_line()), HandlerSettings())  # as the daemon runs it
    for kind, payload in stream:
        handler.handle_raw(kind, payload)  # type: ignore[arg-type]
    return handler.snapshot()


def feed(daemon: Daemon, stream: list[tuple[str, bytes]]) -> None:
    for kind, payload in stream:
        daemon.submit("demo", kind, payload)  # type: ignore[arg-type]
    wait_for(lambda: daemon.journal.last_pos("demo") >= len(stream), what="every event journaled")
    wait_for(lambda: daemon.read("demo", lambda h: h.seq) == len(stream), what="every event applied")


def state_of(state_dir: Path) -> bytes:
    """Start a daemon on a state directory and take its state (then stop it)."""
    daemon = Daemon(settings(state_dir, mcap_log=False), [load_line("demo")])
    daemon.start()
    try:
        return daemon.read("demo", lambda h: h.snapshot())
    finally:
        daemon.stop()


def test_a_restart_after_compaction_and_an_export_taken_while_writing_give_the_uninterrupted_state(
    tmp_path: Path,
) -> None:
    stream = events(24)  # 129 events: several snapshots, compactions and a tail
    assert len(stream) % SNAPSHOT_EVERY != 0
    state_dir = tmp_path / "state"
    daemon = Daemon(settings(state_dir), [load_line("demo")])
    daemon.start()
    try:
        feed(daemon, stream[:20])
        backup = tmp_path / "backup.tar.gz"
        for kind, payload in stream[20:]:  # the export races these
            daemon.submit("demo", kind, payload)  # type: ignore[arg-type]
        manifest = export_state(state_dir, backup)
        held = manifest["lines"]["demo"]  # events in the backup
        feed(daemon, stream)
        journal = daemon.journal

        def compacted() -> bool:  # the worker compacts once it collects the stored snapshot
            kept = journal.snapshots("demo")
            return len(kept) == 2 and journal.first_pos("demo") == kept[-1][0] + 1

        # compaction ran: two snapshots kept, the journal starts right after the older one
        wait_for(compacted, what="the journal compacted back to the older kept snapshot")
        # (no bound on the tail after the newer one: while a snapshot is being written the next
        # waits for a later batch, so on a loaded machine the last one can lag the feed)
        assert 1 < journal.first_pos("demo") <= journal.last_pos("demo")
        # a crash now: a consistent copy of the running daemon's directory
        crashed = tmp_path / "crashed"
        export_state(state_dir, tmp_path / "crash.tar.gz")
        import_state(tmp_path / "crash.tar.gz", crashed)
    finally:
        daemon.stop()
    expected = uninterrupted(stream)
    assert verify_state(crashed) == []
    assert state_of(crashed) == expected  # newest snapshot + tail, after compaction
    # the backup taken mid-stream, restored and started, then fed everything (re-sends
    # of what it already holds are duplicates) ends in the same state
    restored = tmp_path / "restored"
    import_state(backup, restored)
    assert (restored / "mcap" / "demo").is_dir()
    daemon = Daemon(settings(restored, mcap_log=False), [load_line("demo")])
    daemon.start()
    try:
        for kind, payload in stream:
            daemon.submit("demo", kind, payload)  # type: ignore[arg-type]
        wait_for(lambda: daemon.read("demo", lambda h: h.counters.accepted) == len(stream),
                 what="the restored twin to hold every event")
        # the reference: the backup's events, then the whole stream (the first ones duplicates)
        assert daemon.read("demo", lambda h: h.counters.duplicates) == held, held
        assert daemon.read("demo", lambda h: h.snapshot()) == uninterrupted(stream[:held] + stream)
    finally:
        daemon.stop()


def snapshot_file(db: sqlite3.Connection, state_dir: Path, pos: int) -> Path:
    """The file a snapshot row points to (``services.daemon.journal``: snapshots as files)."""
    name, = db.execute("SELECT file FROM snapshots WHERE pos = ?", (pos,)).fetchone()
    return state_dir / SNAPSHOT_DIR / name


def test_verify_names_a_journal_gap_and_a_snapshot_that_does_not_restore(tmp_path: Path) -> None:
    state_dir = tmp_path / "state"
    # three snapshots kept: the oldest lies a whole snapshot_every before the last event (with
    # two, a periodic one next to the stop's left no position to take out below the last)
    daemon = Daemon(settings(state_dir, mcap_log=False, snapshots_keep=3), [load_line("demo")])
    daemon.start()
    try:
        feed(daemon, events(10))
    finally:
        daemon.stop()
    assert verify_state(state_dir) == []
    assert main(["state", "verify", str(state_dir)]) == 0
    with sqlite3.connect(state_dir / "journal.sqlite3") as db:
        kept = [p for (p,) in db.execute(
            "SELECT pos FROM snapshots WHERE line = 'demo' ORDER BY pos DESC")]
        newest, oldest = kept[0], kept[-1]
        last = db.execute("SELECT MAX(pos) FROM events").fetchone()[0]
        assert oldest + 2 < last, (kept, last)
        db.execute("DELETE FROM events WHERE pos = ?", (oldest + 2,))
        # garbage under a matching checksum: stored so, it must still fail to restore
        snapshot_file(db, state_dir, newest).write_bytes(b"garbage")
        db.execute("UPDATE snapshots SET sha256 = ? WHERE pos = ?",
                   (hashlib.sha256(b"garbage").hexdigest(), newest))
    problems = verify_state(state_dir)
    assert any(f"missing after the oldest snapshot (pos {oldest}): {oldest + 2}" in p
               for p in problems), problems
    assert any(f"snapshot at pos {newest} does not restore" in p for p in problems), problems
    assert main(["state", "verify", str(state_dir)]) == 1


def test_verify_checks_the_stored_checksums_of_snapshots_and_journal_entries(tmp_path: Path) -> None:
    state_dir = tmp_path / "state"
    daemon = Daemon(settings(state_dir, mcap_log=False), [load_line("demo")])
    daemon.start()
    try:
        feed(daemon, events(10))
    finally:
        daemon.stop()
    assert verify_state(state_dir) == []
    with sqlite3.connect(state_dir / "journal.sqlite3") as db:
        oldest = min(p for (p,) in db.execute("SELECT pos FROM snapshots WHERE line = 'demo'"))
        path = snapshot_file(db, state_dir, oldest)
        flipped = bytearray(path.read_bytes())
        flipped[len(flipped) // 2] ^= 0x01  # one bit, the checksum left as it was
        path.write_bytes(bytes(flipped))
        payload, = db.execute("SELECT payload FROM events WHERE pos = ?", (oldest + 1,)).fetchone()
        db.execute("UPDATE events SET payload = ? WHERE pos = ?",
                   (bytes(payload).replace(b"0", b"1", 1), oldest + 1))
    problems = verify_state(state_dir)
    assert any(f"snapshot at pos {oldest} fails its checksum" in p for p in problems), problems
    assert any(f"journal entries failing their checksum: {oldest + 1}" in p for p in problems), problems


def test_import_refuses_a_non_empty_directory_and_a_damaged_export(tmp_path: Path) -> None:
    state_dir = tmp_path / "state"
    Journal(state_dir / "journal.sqlite3").close()
    export_state(state_dir, tmp_path / "b.tar.gz")
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "x").write_text("x")
    with pytest.raises(StateDirError, match="not empty"):
        import_state(tmp_path / "b.tar.gz", taken)
    (tmp_path / "bad.tar.gz").write_bytes(b"not a tar")
    with pytest.raises(StateDirError, match="not a lubtwin state export"):
        import_state(tmp_path / "bad.tar.gz", tmp_path / "new")
    assert main(["state", "import", str(tmp_path / "b.tar.gz"), "--state-dir", str(taken)]) == 2
    assert main(["state", "inspect", str(tmp_path / "nothing")]) == 2

