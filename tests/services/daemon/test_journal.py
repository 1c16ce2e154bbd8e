"""The journal on its own: order and positions, snapshots, line binding, reopening."""

from collections.abc import Iterator
from pathlib import Path

import pytest

from services.daemon.journal import Journal, JournalEntry, JournalError


@pytest.fixture
def journal(tmp_path: Path) -> Iterator[Journal]:
    opened = Journal(tmp_path / "state" / "journal.sqlite3")
    yield opened
    opened.close()


def rows(line: str, n: int, first: int = 0) -> list[tuple[str, str, str, bytes]]:
    return [(line, "passage", f"lubtwin/{line}/events/passage", b"p%d" % i)
            for i in range(first, first + n)]


def test_append_gives_increasing_positions_and_entries_after_returns_them_in_order(
    journal: Journal,
) -> None:
    first = journal.append(rows("a", 3))
    second = journal.append(rows("a", 2, first=3))
    assert first == [1, 2, 3] and second == [4, 5]
    assert [e.payload for e in journal.entries_after("a", 0)] == [b"p0", b"p1", b"p2", b"p3", b"p4"]
    assert [e.pos for e in journal.entries_after("a", 2)] == [3, 4, 5]
    assert list(journal.entries_after("a", 5)) == []
    assert journal.append([]) == []
    assert journal.last_pos("a") == 5


def test_lines_are_kept_apart(journal: Journal) -> None:
    journal.append([rows("a", 1)[0], rows("b", 1)[0], rows("a", 1, first=1)[0]])
    assert [e.pos for e in journal.entries_after("a", 0)] == [1, 3]
    assert [e.pos for e in journal.entries_after("b", 0)] == [2]
    assert journal.last_pos("b") == 2 and journal.last_pos("none") == 0
    entry = next(journal.entries_after("b", 0))
    assert entry == JournalEntry(2, "b", "passage", "lubtwin/b/events/passage", b"p0")


def test_duplicates_are_stored_as_given(journal: Journal) -> None:
    # the handler refuses duplicates before they reach the journal; the journal keeps
    # whatever it is handed, in order, each under its own position
    same = ("a", "dispense", "lubtwin/a/events/dispense", b"same")
    assert journal.append([same, same]) == [1, 2]
    assert [(e.pos, e.payload) for e in journal.entries_after("a", 0)] == [(1, b"same"), (2, b"same")]


def test_snapshots_keep_the_newest_few_by_position(journal: Journal) -> None:
    assert journal.latest_snapshot("a") is None
    for pos in (10, 30, 20, 40):
        journal.save_snapshot("a", pos, b"s%d" % pos, keep=2)
    journal.save_snapshot("b", 5, b"other", keep=2)
    assert journal.latest_snapshot("a") == (40, b"s40")
    kept = journal._db.execute(
        "SELECT pos FROM snapshots WHERE line = 'a' ORDER BY pos"
    ).fetchall()
    assert [pos for (pos,) in kept] == [30, 40]  # the newest positions, not the latest saved
    assert journal.latest_snapshot("b") == (5, b"other")


def test_a_snapshot_at_the_same_position_replaces_the_older_one(journal: Journal) -> None:
    journal.save_snapshot("a", 7, b"first")
    journal.save_snapshot("a", 7, b"second")
    assert journal.latest_snapshot("a") == (7, b"second")


def test_bind_line_refuses_another_geometry_with_a_clear_message(journal: Journal) -> None:
    journal.bind_line("a", "geom-1", "{}")
    journal.bind_line("a", "geom-1", '{"changed": "name only"}')  # same geometry: fine
    journal.bind_line("b", "geom-2", "{}")  # another line may have another geometry
    with pytest.raises(JournalError) as caught:
        journal.bind_line("a", "geom-2", "{}")
    message = str(caught.value)
    assert "'a'" in message and "geom-1" in message and "geom-2" in message
    assert "--state-dir" in message


def test_reopening_after_close_keeps_everything(tmp_path: Path) -> None:
    path = tmp_path / "journal.sqlite3"
    journal = Journal(path)
    journal.bind_line("a", "geom-1", "{}")
    journal.append(rows("a", 3))
    journal.save_snapshot("a", 2, b"state at 2")
    journal.close()
    again = Journal(path)
    try:
        assert [e.payload for e in again.entries_after("a", 2)] == [b"p2"]
        assert again.latest_snapshot("a") == (2, b"state at 2")
        assert again.append(rows("a", 1, first=3)) == [4]  # positions go on, never reused
        with pytest.raises(JournalError):
            again.bind_line("a", "geom-other", "{}")
    finally:
        again.close()


def test_the_connection_runs_wal_with_full_synchronous_commits(tmp_path: Path) -> None:
    # FULL: a commit is on the disk when append returns, so an ack after it never outlives
    # its event; NORMAL in WAL mode may lose the newest commits on power loss
    path = tmp_path / "journal.sqlite3"
    journal = Journal(path)
    try:
        assert journal._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert journal._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        journal.append(rows("a", 1))
        assert (tmp_path / "journal.sqlite3-wal").exists()
    finally:
        journal.close()
