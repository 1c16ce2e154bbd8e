"""The event store: accepted events and commands, and state snapshots, in SQLite (WAL).

Every accepted message is appended (one transaction per batch, ``synchronous=FULL``: durable
when ``append`` returns) before it is applied and before its ack. A snapshot records the
journal position it includes; a restart loads the newest snapshot and re-applies the
journal after it, which gives exactly the state of an uninterrupted run.

Retention (``compact``, at snapshot time): a line keeps its newest few snapshots and the
journal back to the oldest of them, so any kept snapshot plus the journal after it still
gives the newest state; older events and snapshots go, a bounded number per call, and freed
pages are returned to the file system a bounded number at a time (incremental vacuum).
"""

import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

COMPACT_MAX_ROWS = 100_000
"""Events (and as many free pages) ``compact`` removes in one call at most: bounded work."""

SCHEMA = """
CREATE TABLE IF NOT EXISTS events (
    pos INTEGER PRIMARY KEY AUTOINCREMENT,
    line TEXT NOT NULL,
    kind TEXT NOT NULL,
    topic TEXT NOT NULL,
    payload BLOB NOT NULL,
    received_ns INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS events_line_pos ON events (line, pos);
CREATE TABLE IF NOT EXISTS snapshots (
    line TEXT NOT NULL,
    pos INTEGER NOT NULL,
    taken_ns INTEGER NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (line, pos)
);
CREATE TABLE IF NOT EXISTS lines (
    line TEXT PRIMARY KEY,
    geometry_hash TEXT NOT NULL,
    config_json TEXT NOT NULL
);
"""


@dataclass(frozen=True)
class JournalEntry:
    """One stored message."""

    pos: int
    line: str
    kind: str
    topic: str
    payload: bytes


@dataclass(frozen=True)
class Compaction:
    """What one ``compact`` call removed: the bound, events, snapshots and pages freed."""

    line: str
    upto_pos: int  # events at or before this position may go (the oldest kept snapshot's)
    events_deleted: int
    snapshots_deleted: int
    pages_freed: int


class JournalError(RuntimeError):
    """The state directory cannot be used as asked; the message says why."""


class Journal:
    """Append-only store of accepted messages plus snapshots, one SQLite file."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._lock = threading.Lock()
        # a new file returns freed pages with ``PRAGMA incremental_vacuum`` (``compact``); an
        # older one made without it reuses them (bounded, but the file does not shrink)
        self._db.execute("PRAGMA auto_vacuum=INCREMENTAL")
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        """Close the database (a WAL checkpoint happens on close)."""
        with self._lock:
            self._db.close()

    # ----- lines -------------------------------------------------------------------------
    def bind_line(self, line: str, geometry_hash: str, config_json: str) -> None:
        """Record which config a line's state is built from; refuse a different geometry."""
        with self._lock:
            row = self._db.execute(
                "SELECT geometry_hash FROM lines WHERE line = ?", (line,)
            ).fetchone()
            if row is None:
                self._db.execute(
                    "INSERT INTO lines (line, geometry_hash, config_json) VALUES (?, ?, ?)",
                    (line, geometry_hash, config_json),
                )
            elif row[0] != geometry_hash:
                raise JournalError(
                    f"{self.path}: the state of line {line!r} was built from a config with "
                    f"geometry {row[0]}, but the config given has geometry {geometry_hash} "
                    "(tracks, segments or lubricators changed). Use a new --state-dir, or the "
                    "config the state was built from."
                )

    # ----- events ------------------------------------------------------------------------
    def append(self, rows: list[tuple[str, str, str, bytes]]) -> list[int]:
        """Store (line, kind, topic, payload) rows durably, in one transaction; positions."""
        if not rows:
            return []
        now = time.time_ns()
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                positions = []
                for line, kind, topic, payload in rows:
                    cursor = self._db.execute(
                        "INSERT INTO events (line, kind, topic, payload, received_ns) "
                        "VALUES (?, ?, ?, ?, ?)",
                        (line, kind, topic, payload, now),
                    )
                    assert cursor.lastrowid is not None
                    positions.append(cursor.lastrowid)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return positions

    def entries_after(self, line: str, pos: int) -> Iterator[JournalEntry]:
        """The line's stored messages after position ``pos``, in order."""
        with self._lock:
            rows = self._db.execute(
                "SELECT pos, line, kind, topic, payload FROM events "
                "WHERE line = ? AND pos > ? ORDER BY pos",
                (line, pos),
            ).fetchall()
        for row in rows:
            yield JournalEntry(row[0], row[1], row[2], row[3], bytes(row[4]))

    def last_pos(self, line: str) -> int:
        """Position of the line's newest stored message (0 if none)."""
        with self._lock:
            row = self._db.execute(
                "SELECT MAX(pos) FROM events WHERE line = ?", (line,)
            ).fetchone()
        return int(row[0] or 0)

    # ----- snapshots ---------------------------------------------------------------------
    def save_snapshot(self, line: str, pos: int, data: bytes, keep: int = 3) -> None:
        """Store a snapshot that includes every message up to ``pos``; keep the newest few."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.execute(
                    "INSERT OR REPLACE INTO snapshots (line, pos, taken_ns, data) "
                    "VALUES (?, ?, ?, ?)",
                    (line, pos, time.time_ns(), data),
                )
                self._db.execute(
                    "DELETE FROM snapshots WHERE line = ? AND pos NOT IN "
                    "(SELECT pos FROM snapshots WHERE line = ? ORDER BY pos DESC LIMIT ?)",
                    (line, line, keep),
                )
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def latest_snapshot(self, line: str) -> tuple[int, bytes] | None:
        """(position, data) of the line's newest snapshot, or None."""
        with self._lock:
            row = self._db.execute(
                "SELECT pos, data FROM snapshots WHERE line = ? ORDER BY pos DESC LIMIT 1",
                (line,),
            ).fetchone()
        return None if row is None else (int(row[0]), bytes(row[1]))

    # ----- retention ---------------------------------------------------------------------
    def compact(
        self, line: str, keep_snapshots: int, max_rows: int = COMPACT_MAX_ROWS
    ) -> Compaction:
        """Keep the line's newest ``keep_snapshots`` snapshots and the journal after the oldest.

        Events at or before the oldest kept snapshot's position and older snapshots are
        deleted (at most ``max_rows`` events per call; the rest go at the next call), then at
        most as many free pages as rows deleted are given back (incremental vacuum). Until
        the line holds ``keep_snapshots`` snapshots nothing goes, so a bad newest snapshot
        always has an older one and the journal after it to fall back on.
        """
        if keep_snapshots < 1:
            raise ValueError(f"keep_snapshots must be at least 1, not {keep_snapshots}")
        with self._lock:
            kept = self._db.execute(
                "SELECT pos FROM snapshots WHERE line = ? ORDER BY pos DESC LIMIT ?",
                (line, keep_snapshots),
            ).fetchall()
            if len(kept) < keep_snapshots:  # each kept snapshot is a fallback: wait for all
                return Compaction(line, 0, 0, 0, 0)
            upto = int(kept[-1][0])
            self._db.execute("BEGIN IMMEDIATE")
            try:
                snapshots = self._db.execute(
                    "DELETE FROM snapshots WHERE line = ? AND pos < ?", (line, upto)
                ).rowcount
                events = self._db.execute(
                    "DELETE FROM events WHERE pos IN (SELECT pos FROM events "
                    "WHERE line = ? AND pos <= ? ORDER BY pos LIMIT ?)",
                    (line, upto, max_rows),
                ).rowcount
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            free_before = self._pragma_int("freelist_count")
            if free_before and self._pragma_int("auto_vacuum") == 2:
                self._db.execute(f"PRAGMA incremental_vacuum({max(1, int(max_rows))})").fetchall()
            freed = free_before - self._pragma_int("freelist_count")
        return Compaction(line, upto, events, snapshots, freed)

    def _pragma_int(self, name: str) -> int:
        row = self._db.execute(f"PRAGMA {name}").fetchone()
        return int(row[0]) if row else 0

    def snapshots(self, line: str) -> list[tuple[int, int, bytes]]:
        """(position, taken_ns, data) of the line's kept snapshots, newest first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT pos, taken_ns, data FROM snapshots WHERE line = ? ORDER BY pos DESC",
                (line,),
            ).fetchall()
        return [(int(r[0]), int(r[1]), bytes(r[2])) for r in rows]

    def first_pos(self, line: str) -> int:
        """Position of the line's oldest stored message (0 if none)."""
        with self._lock:
            row = self._db.execute(
                "SELECT MIN(pos) FROM events WHERE line = ?", (line,)
            ).fetchone()
        return int(row[0] or 0)
