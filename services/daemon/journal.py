"""The event store: accepted events and commands in SQLite (WAL), state snapshots beside it.

Every accepted message is appended (one transaction per batch, ``synchronous=FULL``: durable
when ``append`` returns) before it is applied and before its ack. A snapshot records the
journal position it includes; a restart loads the newest snapshot and re-applies the
journal after it, which gives exactly the state of an uninterrupted run.

Snapshots (``save_snapshot``): each is a file of its own, ``snapshots/<line>/<pos>-<ns>.snap``
beside the database, written without the journal's lock (to a temporary name, fsync, atomic
rename, fsync of the directory); only then does a small row in ``snapshots`` point to it
(its position, file name and SHA-256), in one short transaction. A snapshot of tens of MB
(the ensemble's members) so never holds the lock, nor SQLite's one writer, nor the WAL, while
the worker commits the next events: the blob in the database did (93-150 ms of waiting in
``append`` at each snapshot, ``benchmarks/daemon.py``). A crash before the row leaves an
unreferenced file (removed at the next open) and the older snapshots; the row exists only
once its file is durable, and a file goes only after its row is deleted. Databases written
before keep their snapshots in the ``data`` column (``file`` NULL): read as before, and
compacted away as new snapshots come.

Integrity: every journal row carries a CRC32 of its line, kind, topic and payload
(``events.crc32``) and every snapshot a SHA-256 of its data (``snapshots.sha256``), both
checked when read. A row that fails is a ``JournalCorrupt`` naming its position (the daemon
refuses to start: skipping it would change the state); a snapshot that fails is passed over
for the one before it (``snapshots_newest_first``). Rows and snapshots written before these
columns existed have NULL there and are read unchecked.

Retention (``compact``, at snapshot time): a line keeps its newest few snapshots and the
journal back to the oldest of them, so any kept snapshot plus the journal after it still
gives the newest state; older events and snapshots go, a bounded number per call, and freed
pages are returned to the file system a bounded number at a time (incremental vacuum).
"""

import hashlib
import logging
import os
import re
import sqlite3
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO

log = logging.getLogger(__name__)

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


class JournalCorrupt(JournalError):
    """A stored row or snapshot does not match its checksum, or SQLite finds the file malformed."""


class StorageFull(JournalError):
    """A write could not be committed (disk full, read-only or I/O error); nothing of it is stored."""


# ----- integrity (kept apart from the store's queries) ------------------------------------
# Columns added to databases made before checksums existed; NULL there means "unchecked".
CHECKSUM_COLUMNS = (("events", "crc32", "INTEGER"), ("snapshots", "sha256", "TEXT"))
# The snapshot's file (relative to SNAPSHOT_DIR), added later: NULL = data in the row's blob.
FILE_COLUMNS = (("snapshots", "file", "TEXT"),)
SNAPSHOT_DIR = "snapshots"
"""Directory of the snapshot files, beside the journal's database."""
SNAPSHOT_SUFFIX = ".snap"
SNAPSHOT_READ_CHUNK = 1 << 20
"""Bytes read at a time when a written snapshot file is checksummed."""
_SAFE_LINE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def add_checksum_columns(db: sqlite3.Connection) -> None:
    """Add the checksum and file columns to an older database (its rows keep NULL)."""
    for table, column, kind in CHECKSUM_COLUMNS + FILE_COLUMNS:
        have = {row[1] for row in db.execute(f"PRAGMA table_info({table})")}
        if column not in have:
            db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {kind}")


def row_crc32(line: str, kind: str, topic: str, payload: bytes) -> int:
    """CRC32 of a journal row's fields (NUL-separated, then the payload)."""
    head = b"\0".join(part.encode() for part in (line, kind, topic)) + b"\0"
    return zlib.crc32(payload, zlib.crc32(head))


def snapshot_sha256(data: bytes) -> str:
    """SHA-256 (hex) of a snapshot's bytes."""
    return hashlib.sha256(data).hexdigest()


def snapshot_file_name(line: str, pos: int, taken_ns: int) -> str:
    """A snapshot's file, relative to ``SNAPSHOT_DIR``: ``<line>/<pos>-<taken_ns>.snap``.

    A line name that is not a plain identifier is hex-encoded (``x<hex>``) for the directory.
    """
    folder = line if _SAFE_LINE.match(line) else "x" + line.encode().hex()
    return f"{folder}/{pos:012d}-{taken_ns}{SNAPSHOT_SUFFIX}"


def read_snapshot_data(snapshot_dir: Path, blob: bytes | None, file: str | None) -> bytes:
    """A snapshot row's bytes: its file's (``file`` set) or the blob (written before files).

    A file that is missing or unreadable gives ``b""``, which fails its checksum.
    """
    if file is None:
        return b"" if blob is None else bytes(blob)
    try:
        return (snapshot_dir / file).read_bytes()
    except OSError as exc:
        log.warning("snapshot file %s unreadable: %s", snapshot_dir / file, exc)
        return b""


def fsync_directory(path: Path) -> None:
    """Make a rename or unlink in ``path`` durable (POSIX: fsync of the directory)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _malformed(path: Path, exc: sqlite3.DatabaseError) -> JournalCorrupt:
    return JournalCorrupt(
        f"{path}: SQLite cannot read the journal ({exc}); the file is damaged. Restore the "
        "state directory from a backup, or start from an empty --state-dir."
    )


def _storage_failed(path: Path, exc: BaseException) -> StorageFull:
    return StorageFull(f"{path}: the write could not be committed ({exc}); nothing of it is stored")


class Journal:
    """Append-only store of accepted messages plus snapshots, one SQLite file."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        # owner-only: SQLite gives its -wal and -shm files the database file's mode
        os.close(os.open(path, os.O_RDWR | os.O_CREAT, 0o600))
        os.chmod(path, 0o600)
        self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._lock = threading.Lock()
        # a new file returns freed pages with ``PRAGMA incremental_vacuum`` (``compact``); an
        # older one made without it reuses them (bounded, but the file does not shrink)
        self._db.execute("PRAGMA auto_vacuum=INCREMENTAL")
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)
        add_checksum_columns(self._db)
        self.snapshot_dir = path.parent / SNAPSHOT_DIR
        self.snapshot_dir.mkdir(mode=0o700, exist_ok=True)
        self._remove_unreferenced_files()
        # test hook at the storage boundary: called inside every write transaction, before
        # COMMIT, with the operation's name; what it raises fails the write like SQLite would
        self.fault_hook: Callable[[str], None] | None = None
        # test hook: called once a snapshot's file is durable, before its row is written
        # (no lock held); what it raises fails the save like a crash there would
        self.file_hook: Callable[[str], None] | None = None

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
        positions = []
        with self._lock, self._write("append"):
            for line, kind, topic, payload in rows:
                cursor = self._db.execute(
                    "INSERT INTO events (line, kind, topic, payload, received_ns, crc32) "
                    "VALUES (?, ?, ?, ?, ?, ?)",
                    (line, kind, topic, payload, now, row_crc32(line, kind, topic, payload)),
                )
                assert cursor.lastrowid is not None
                positions.append(cursor.lastrowid)
        return positions

    @contextmanager
    def _write(self, operation: str) -> Iterator[None]:
        """One write transaction, the caller holding the lock: committed when the block ends.

        Rolled back on any error; what the disk refuses becomes ``StorageFull``.
        """
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield
            if self.fault_hook is not None:
                self.fault_hook(operation)
            self._db.execute("COMMIT")
        except (sqlite3.OperationalError, OSError) as exc:
            self._rollback()
            raise _storage_failed(self.path, exc) from exc
        except BaseException:
            self._rollback()
            raise

    def _rollback(self) -> None:
        if self._db.in_transaction:
            self._db.execute("ROLLBACK")

    def entries_after(self, line: str, pos: int) -> Iterator[JournalEntry]:
        """The line's stored messages after position ``pos``, in order."""
        with self._lock:
            try:
                rows = self._db.execute(
                    "SELECT pos, line, kind, topic, payload, crc32 FROM events "
                    "WHERE line = ? AND pos > ? ORDER BY pos",
                    (line, pos),
                ).fetchall()
            except sqlite3.DatabaseError as exc:
                raise _malformed(self.path, exc) from None
        for row in rows:
            entry = JournalEntry(row[0], row[1], row[2], row[3], bytes(row[4]))
            self.verify_entry(entry, row[5])
            yield entry

    def verify_entry(self, entry: JournalEntry, crc: int | None) -> None:
        """``JournalCorrupt`` naming the position if the row does not match its CRC32."""
        if crc is None:
            return  # written before checksums existed
        found = row_crc32(entry.line, entry.kind, entry.topic, entry.payload)
        if found != crc:
            raise JournalCorrupt(
                f"{self.path}: journal row at position {entry.pos} (line {entry.line!r}, "
                f"{entry.kind}) is corrupt: CRC32 {found:08x}, stored {crc:08x}. Refusing to "
                "start: skipping it would change the state. Restore the state directory from "
                "a backup, or start from an empty --state-dir."
            )

    def last_pos(self, line: str) -> int:
        """Position of the line's newest stored message (0 if none)."""
        with self._lock:
            row = self._db.execute(
                "SELECT MAX(pos) FROM events WHERE line = ?", (line,)
            ).fetchone()
        return int(row[0] or 0)

    # ----- snapshots ---------------------------------------------------------------------
    def save_snapshot(
        self, line: str, pos: int, data: bytes | Callable[[IO[bytes]], None], keep: int = 3,
    ) -> int:
        """Store a snapshot that includes every message up to ``pos``; keep the newest few.

        ``data``: the bytes, or what writes them to a file (``CapturedState.write_to``:
        tens of MB never held in memory). The file is written and made durable first,
        without the lock; then its row, in one short transaction, replaces one at the same
        position and drops those beyond ``keep``; their files go after the commit.
        ``StorageFull`` if the disk refuses either (nothing of this snapshot is kept then).
        Returns the snapshot's size (bytes).
        """
        taken_ns = time.time_ns()
        name = snapshot_file_name(line, pos, taken_ns)
        size, sha = self._write_file(name, data)
        try:
            if self.file_hook is not None:
                self.file_hook(name)
            with self._lock, self._write("save_snapshot"):
                before = set(self._files_where("line = ?", (line,)))
                self._db.execute(
                    "INSERT OR REPLACE INTO snapshots (line, pos, taken_ns, data, sha256, file) "
                    "VALUES (?, ?, ?, X'', ?, ?)",
                    (line, pos, taken_ns, sha, name),
                )
                self._db.execute(
                    "DELETE FROM snapshots WHERE line = ? AND pos NOT IN "
                    "(SELECT pos FROM snapshots WHERE line = ? ORDER BY pos DESC LIMIT ?)",
                    (line, line, keep),
                )
                dropped = sorted(before - set(self._files_where("line = ?", (line,))))
        except BaseException:
            self._unlink([name])  # not referenced: the older snapshots stand
            raise
        self._unlink(dropped)
        return size

    def _write_file(self, name: str, data: bytes | Callable[[IO[bytes]], None]) -> tuple[int, str]:
        """Write a snapshot file durably; its size and SHA-256.

        A temporary name, fsync, an atomic rename, fsync of the directory. What was written
        is read back for its checksum: what the disk holds is checked.
        """
        target = self.snapshot_dir / name
        temporary = target.with_name(target.name + ".tmp")
        try:
            target.parent.mkdir(mode=0o700, exist_ok=True)
            fd = os.open(temporary, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
            with open(fd, "w+b") as file:
                if callable(data):
                    data(file)
                else:
                    file.write(data)
                file.flush()
                os.fsync(file.fileno())
                size = file.tell()
                file.seek(0)
                digest = hashlib.sha256()
                while chunk := file.read(SNAPSHOT_READ_CHUNK):
                    digest.update(chunk)
            os.replace(temporary, target)
            fsync_directory(target.parent)
        except OSError as exc:
            temporary.unlink(missing_ok=True)
            raise _storage_failed(self.path, exc) from exc
        except BaseException:
            temporary.unlink(missing_ok=True)
            raise
        return size, digest.hexdigest()

    def _files_where(self, where: str, parameters: tuple[object, ...]) -> list[str]:
        """The files of the snapshot rows matching ``where`` (the caller holds the lock)."""
        return [str(r[0]) for r in self._db.execute(
            f"SELECT file FROM snapshots WHERE file IS NOT NULL AND {where}", parameters
        )]

    def _unlink(self, names: list[str]) -> None:
        """Remove snapshot files no row refers to any more (a failure only leaves the file)."""
        folders = set()
        for name in names:
            try:
                (self.snapshot_dir / name).unlink(missing_ok=True)
                folders.add((self.snapshot_dir / name).parent)
            except OSError as exc:
                log.warning("snapshot file %s not removed: %s", name, exc)
        for folder in folders:
            try:
                fsync_directory(folder)
            except OSError:
                log.debug("fsync of %s failed", folder, exc_info=True)

    def _remove_unreferenced_files(self) -> None:
        """Remove snapshot files no row refers to: a crash between a file and its row.

        At open: a ``Journal`` is opened by the state directory's one owner (the daemon or
        an import, under ``StateLock``), so no other process is between a file and its row.
        """
        referenced = {str(r[0]) for r in self._db.execute(
            "SELECT file FROM snapshots WHERE file IS NOT NULL"
        )}
        stray = [
            str(path.relative_to(self.snapshot_dir))
            for path in self.snapshot_dir.glob("*/*")
            if path.is_file() and str(path.relative_to(self.snapshot_dir)) not in referenced
            and (path.name.endswith(SNAPSHOT_SUFFIX) or path.name.endswith(SNAPSHOT_SUFFIX + ".tmp"))
        ]
        if stray:
            log.warning("%s: removing %d snapshot files no row refers to (an interrupted "
                        "snapshot): %s", self.snapshot_dir, len(stray), ", ".join(sorted(stray)))
            self._unlink(stray)

    def _data(self, blob: bytes | None, file: str | None) -> bytes:
        return read_snapshot_data(self.snapshot_dir, blob, file)

    def latest_snapshot(self, line: str) -> tuple[int, bytes] | None:
        """(position, data) of the line's newest snapshot, or None."""
        with self._lock:
            row = self._db.execute(
                "SELECT pos, data, file FROM snapshots WHERE line = ? ORDER BY pos DESC LIMIT 1",
                (line,),
            ).fetchone()
        return None if row is None else (int(row[0]), self._data(row[1], row[2]))

    def snapshots_newest_first(self, line: str) -> Iterator[tuple[int, bytes, bool]]:
        """(position, data, checksum ok) of the line's snapshots, newest first.

        ``ok`` is True for a snapshot written before checksums existed (nothing to check).
        """
        with self._lock:
            try:
                positions = [int(r[0]) for r in self._db.execute(
                    "SELECT pos FROM snapshots WHERE line = ? ORDER BY pos DESC", (line,)
                )]
            except sqlite3.DatabaseError as exc:
                raise _malformed(self.path, exc) from None
        for pos in positions:
            with self._lock:
                try:
                    row = self._db.execute(
                        "SELECT data, sha256, file FROM snapshots WHERE line = ? AND pos = ?",
                        (line, pos),
                    ).fetchone()
                except sqlite3.DatabaseError as exc:
                    log.warning("%s: snapshot of line %s at %d unreadable: %s", self.path, line, pos, exc)
                    yield pos, b"", False
                    continue
            if row is None:
                continue
            data = self._data(row[0], row[2])
            yield pos, data, row[1] is None or snapshot_sha256(data) == row[1]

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
            with self._write("compact"):
                files = self._files_where("line = ? AND pos < ?", (line, upto))
                snapshots = self._db.execute(
                    "DELETE FROM snapshots WHERE line = ? AND pos < ?", (line, upto)
                ).rowcount
                events = self._db.execute(
                    "DELETE FROM events WHERE pos IN (SELECT pos FROM events "
                    "WHERE line = ? AND pos <= ? ORDER BY pos LIMIT ?)",
                    (line, upto, max_rows),
                ).rowcount
            free_before = self._pragma_int("freelist_count")
            if free_before and self._pragma_int("auto_vacuum") == 2:
                self._db.execute(f"PRAGMA incremental_vacuum({max(1, int(max_rows))})").fetchall()
            freed = free_before - self._pragma_int("freelist_count")
        self._unlink(files)
        return Compaction(line, upto, events, snapshots, freed)

    def _pragma_int(self, name: str) -> int:
        row = self._db.execute(f"PRAGMA {name}").fetchone()
        return int(row[0]) if row else 0

    def snapshots(self, line: str) -> list[tuple[int, int, bytes]]:
        """(position, taken_ns, data) of the line's kept snapshots, newest first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT pos, taken_ns, data, file FROM snapshots WHERE line = ? ORDER BY pos DESC",
                (line,),
            ).fetchall()
        return [(int(r[0]), int(r[1]), self._data(r[2], r[3])) for r in rows]

    def first_pos(self, line: str) -> int:
        """Position of the line's oldest stored message (0 if none)."""
        with self._lock:
            row = self._db.execute(
                "SELECT MIN(pos) FROM events WHERE line = ?", (line,)
            ).fetchone()
        return int(row[0] or 0)
