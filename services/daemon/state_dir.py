"""A state directory as an operator sees it: inspect, verify, export (backup) and import.

The journal is opened read-only (``inspect``, ``verify``) or copied with SQLite's online
backup API (``export``), so all of it works beside a running daemon. An export is one
``.tar.gz``: ``journal.sqlite3`` (a consistent copy), the snapshot files it refers to under
``snapshots/`` (``services.daemon.journal``), the MCAP day logs under ``mcap/`` and
``MANIFEST.json`` (what it holds, the journal's SHA-256). ``import_state`` restores it into
an empty directory only.
"""

import datetime as dt
import hashlib
import io
import json
import sqlite3
import tarfile
import tempfile
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from schemas.line import LineConfig
from services.core.handler import HandlerSettings, TwinHandler
from services.core.state_codec import StateError, restore_handler, state_model_version
from services.daemon.journal import SNAPSHOT_DIR, read_snapshot_data, row_crc32, snapshot_sha256
from services.daemon.state_lock import LOCK_NAME, StateDirLocked, StateLock
from services.log.retention import line_day_logs
from twin.line_model import LineModel
from twin.model import TwinModel

JOURNAL_NAME = "journal.sqlite3"
MANIFEST_NAME = "MANIFEST.json"
EXPORT_FORMAT = "lubtwin-state-export/1"


class StateDirError(RuntimeError):
    """A state directory or export that cannot be used as asked; the message says why."""


@contextmanager
def _read_only(state_dir: Path) -> Iterator[sqlite3.Connection]:
    path = Path(state_dir) / JOURNAL_NAME
    if not path.is_file():
        raise StateDirError(f"{state_dir}: no {JOURNAL_NAME} here (is this a lubtwin --state-dir?)")
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        yield db
    finally:
        db.close()


# ----- inspect ---------------------------------------------------------------------------------
@dataclass
class LineInfo:
    """One line of a state directory: its geometry, journal range, snapshots, day logs."""

    line: str
    geometry_hash: str
    journal_first_pos: int
    journal_last_pos: int
    journal_entries: int
    snapshots: list[dict[str, Any]]  # pos, taken (UTC ISO), bytes, model (version); newest first
    day_logs: int = 0
    day_log_bytes: int = 0
    first_day: str | None = None
    last_day: str | None = None


@dataclass
class StateInfo:
    """What ``inspect`` reports about a state directory."""

    state_dir: str
    journal_bytes: int  # the SQLite file with its WAL
    lines: list[LineInfo] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON data."""
        return asdict(self)


def inspect_state(state_dir: Path, log_dir: Path | None = None) -> StateInfo:
    """The lines, journal ranges and size, snapshots and day logs of a state directory."""
    state_dir = Path(state_dir)
    logs = Path(log_dir) if log_dir is not None else state_dir / "mcap"
    sizes = sum(
        p.stat().st_size for p in state_dir.glob(f"{JOURNAL_NAME}*") if p.is_file()
    )
    info = StateInfo(str(state_dir), sizes)
    with _read_only(state_dir) as db:
        for line, geometry in db.execute("SELECT line, geometry_hash FROM lines ORDER BY line"):
            first, last, count = db.execute(
                "SELECT MIN(pos), MAX(pos), COUNT(*) FROM events WHERE line = ?", (line,)
            ).fetchone()
            snapshots = [
                {"pos": int(pos), "taken": _utc(int(taken)), "bytes": len(data),
                 "model": _model_of(data)}
                for pos, taken, data in (
                    (pos, taken, read_snapshot_data(state_dir / SNAPSHOT_DIR, blob, file))
                    for pos, taken, blob, file in db.execute(
                        f"SELECT pos, taken_ns, data, {_file_column(db)} FROM snapshots "
                        "WHERE line = ? ORDER BY pos DESC", (line,)
                    ).fetchall()
                )
            ]
            entry = LineInfo(line, geometry, int(first or 0), int(last or 0), int(count), snapshots)
            files = line_day_logs(logs, line)
            if files:
                entry.day_logs = len(files)
                entry.day_log_bytes = sum(f.size for f in files)
                entry.first_day, entry.last_day = files[0].day.isoformat(), files[-1].day.isoformat()
            info.lines.append(entry)
    return info


def _utc(ns: int) -> str:
    return dt.datetime.fromtimestamp(ns / 1e9, tz=dt.UTC).isoformat(timespec="seconds")


# ----- verify ----------------------------------------------------------------------------------
def verify_state(state_dir: Path, settings: HandlerSettings | None = None) -> list[str]:
    """What is wrong with a state directory (an empty list: nothing).

    Per line: every kept snapshot and journal entry after the oldest one matches its stored
    checksum; every kept snapshot restores; no journal position after the oldest kept
    snapshot is missing (one at or before another line's oldest snapshot may have been
    compacted with that line); the newest snapshot plus the journal after it replays; and
    every older kept snapshot plus the journal after it gives the same state, byte for byte.
    ``settings`` must be the daemon's handler settings (windows, horizon).
    """
    problems: list[str] = []
    with _read_only(state_dir) as db:
        lines = db.execute("SELECT line, config_json FROM lines ORDER BY line").fetchall()
        bounds = {
            line: int(pos or 0)
            for line, pos in db.execute("SELECT line, MIN(pos) FROM snapshots GROUP BY line")
        }
        compacted_upto = max(bounds.values(), default=0)
        present = {int(p) for (p,) in db.execute("SELECT pos FROM events")}
        for line, config_json in lines:
            problems += _verify_line(db, Path(state_dir) / SNAPSHOT_DIR, line, config_json,
                                     bounds.get(line, 0), compacted_upto, present, settings)
    return problems


def _verify_line(
    db: sqlite3.Connection, snapshot_dir: Path, line: str, config_json: str, oldest: int,
    compacted_upto: int,
    present: set[int], settings: HandlerSettings | None,
) -> list[str]:
    problems: list[str] = []
    try:
        model = LineModel(LineConfig.model_validate_json(config_json))
    except ValueError as exc:
        return [f"line {line}: the stored config is not valid: {exc}"]
    last = int(db.execute("SELECT MAX(pos) FROM events WHERE line = ?", (line,)).fetchone()[0] or 0)
    missing = [p for p in range(max(oldest, compacted_upto) + 1, last + 1) if p not in present]
    if missing:
        problems.append(
            f"line {line}: journal positions missing after the oldest snapshot (pos {oldest}): "
            f"{_ranges(missing)}"
        )
    snapshots = [
        (pos, read_snapshot_data(snapshot_dir, blob, file), sha)
        for pos, blob, sha, file in db.execute(
            f"SELECT pos, data, sha256, {_file_column(db)} FROM snapshots WHERE line = ? "
            "ORDER BY pos DESC", (line,),
        ).fetchall()
    ]
    entries = db.execute(
        "SELECT pos, kind, topic, payload, crc32 FROM events WHERE line = ? AND pos > ? "
        "ORDER BY pos",
        (line, oldest),
    ).fetchall()
    # the checksums the journal stores (NULL in a journal older than them: not checked)
    bad_rows = [
        int(pos) for pos, kind, topic, payload, crc in entries
        if crc is not None and row_crc32(line, kind, topic, bytes(payload)) != crc
    ]
    if bad_rows:
        problems.append(f"line {line}: journal entries failing their checksum: {_ranges(bad_rows)}")
    starts: list[tuple[int, bytes | None]] = []
    for pos, stored, sha in snapshots:
        if sha is not None and snapshot_sha256(stored) != sha:
            problems.append(f"line {line}: the snapshot at pos {pos} fails its checksum")
            continue
        starts.append((int(pos), stored))
    if not snapshots:  # the whole journal is the state: the missing check covered it from 1
        starts = [(0, None)]
    states: list[tuple[int, bytes]] = []
    for pos, data in starts:
        try:
            handler = (
                restore_handler(model, data, settings) if data is not None
                else _empty_handler(model, settings)
            )
        except StateError as exc:
            problems.append(f"line {line}: the snapshot at pos {pos} does not restore: {exc}")
            continue
        for entry_pos, kind, topic, payload, _ in entries:
            if entry_pos <= pos:
                continue
            try:
                handler.handle_raw(kind, bytes(payload), topic)
            except Exception as exc:  # noqa: BLE001 - reported, as the daemon would log it
                problems.append(f"line {line}: journal entry {entry_pos} fails to re-apply: {exc!r}")
                break
        states.append((pos, handler.snapshot()))
    if states:
        newest_pos, newest = states[0]
        for pos, state in states[1:]:
            if state != newest:
                problems.append(
                    f"line {line}: the snapshot at pos {pos} plus the journal after it does not "
                    f"give the state of the newest snapshot (pos {newest_pos}) plus its tail"
                )
    return problems


def _model_of(data: bytes) -> int | None:
    """The model version a snapshot was written by, None if it is no state."""
    try:
        return state_model_version(data)
    except StateError:
        return None


def _empty_handler(model: LineModel, settings: HandlerSettings | None) -> TwinHandler:
    return TwinHandler(TwinModel(model), settings)


def _ranges(positions: list[int]) -> str:
    """``1-3, 7`` for [1, 2, 3, 7] (the first 20 runs)."""
    runs: list[list[int]] = []
    for p in positions:
        if runs and p == runs[-1][1] + 1:
            runs[-1][1] = p
        else:
            runs.append([p, p])
    text = [str(a) if a == b else f"{a}-{b}" for a, b in runs[:20]]
    return ", ".join(text) + (" ..." if len(runs) > 20 else "")


# ----- export and import -----------------------------------------------------------------------
def export_state(state_dir: Path, out: Path, log_dir: Path | None = None) -> dict[str, Any]:
    """Write a consistent backup of a state directory to ``out`` (``.tar.gz``); its manifest.

    The journal is copied with SQLite's backup API (one consistent copy while a daemon
    writes); the day logs are copied as they are (the file being written is an unfinished
    one, which a daemon started on the restored directory recovers).
    """
    state_dir = Path(state_dir)
    logs = Path(log_dir) if log_dir is not None else state_dir / "mcap"
    with _read_only(state_dir):
        pass  # the clear error for a directory without a journal
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="lubtwin-export-") as tmp:
        copy = Path(tmp) / JOURNAL_NAME
        snapshot_files = _copy_journal(state_dir, copy, Path(tmp) / SNAPSHOT_DIR)
        digest = hashlib.sha256(copy.read_bytes()).hexdigest()
        with closing(sqlite3.connect(copy)) as db:
            lines = {
                line: int(last or 0)
                for line, last in db.execute(
                    "SELECT l.line, MAX(e.pos) FROM lines l LEFT JOIN events e ON e.line = l.line "
                    "GROUP BY l.line"
                )
            }
        day_logs = sorted(p for p in logs.glob("*/*.mcap*") if p.is_file()) if logs.is_dir() else []
        manifest = {
            "format": EXPORT_FORMAT,
            "exported": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "journal_sha256": digest,
            "lines": lines,
            "day_logs": [str(p.relative_to(logs)) for p in day_logs],
        }
        partial = out.with_name(out.name + ".partial")
        with tarfile.open(partial, "w:gz") as tar:
            body = json.dumps(manifest, indent=1).encode()
            member = tarfile.TarInfo(MANIFEST_NAME)
            member.size = len(body)
            tar.addfile(member, io.BytesIO(body))
            tar.add(copy, arcname=JOURNAL_NAME)
            for name in snapshot_files:
                tar.add(Path(tmp) / SNAPSHOT_DIR / name, arcname=f"{SNAPSHOT_DIR}/{name}")
            for path in day_logs:
                tar.add(path, arcname=f"mcap/{path.relative_to(logs)}")
        partial.replace(out)
    return manifest


EXPORT_ATTEMPTS = 5
"""Journal copies an export makes at most when a daemon's retention removes a snapshot file
between the copy and the file's copy (each new one refers to newer files)."""


def _copy_journal(state_dir: Path, copy: Path, snapshots: Path) -> list[str]:
    """Copy the journal consistently to ``copy``, its snapshot files under ``snapshots``.

    Returns the files' names.

    A file is removed only after its row is gone, so a file missing after the copy was
    dropped by retention meanwhile: the journal is copied again (newer rows, newer files).
    """
    for _ in range(EXPORT_ATTEMPTS):
        copy.unlink(missing_ok=True)
        with closing(sqlite3.connect(state_dir / JOURNAL_NAME)) as source, \
                closing(sqlite3.connect(copy)) as target:
            source.backup(target)
            target.execute("PRAGMA journal_mode=DELETE")  # one self-contained file
            names = _snapshot_files(target)
        try:
            for name in names:
                (snapshots / name).parent.mkdir(parents=True, exist_ok=True)
                (snapshots / name).write_bytes((state_dir / SNAPSHOT_DIR / name).read_bytes())
        except FileNotFoundError:
            continue
        return names
    raise StateDirError(
        f"{state_dir}: snapshot files kept disappearing while they were copied "
        f"({EXPORT_ATTEMPTS} attempts); export again, or while the daemon is stopped"
    )


def _file_column(db: sqlite3.Connection) -> str:
    """``file``, or ``NULL`` in a journal written before snapshot files.

    Such a journal is opened read-only here; the daemon adds the column when it opens it.
    """
    columns = {row[1] for row in db.execute("PRAGMA table_info(snapshots)")}
    return "file" if "file" in columns else "NULL"


def _snapshot_files(db: sqlite3.Connection) -> list[str]:
    """The snapshot files a journal refers to (none in one written before snapshot files)."""
    if _file_column(db) == "NULL":
        return []
    return sorted(str(r[0]) for r in db.execute(
        "SELECT file FROM snapshots WHERE file IS NOT NULL"
    ))


def import_state(archive: Path, state_dir: Path) -> dict[str, Any]:
    """Restore an export into ``state_dir``, which must be empty or absent; the manifest.

    The import holds the directory's lock: one a daemon holds is refused (a lock file left
    by a stopped daemon does not count as content).
    """
    state_dir = Path(state_dir)
    if state_dir.exists() and not state_dir.is_dir():
        raise StateDirError(f"{state_dir} is not a directory")
    try:
        lock = StateLock.acquire(state_dir, owner="lubtwin state import")
    except StateDirLocked as exc:
        raise StateDirError(f"cannot import: {exc}") from None
    with lock:
        return _import_locked(Path(archive), state_dir)


def _import_locked(archive: Path, state_dir: Path) -> dict[str, Any]:
    if any(p.name != LOCK_NAME for p in state_dir.iterdir()):
        raise StateDirError(
            f"{state_dir} is not empty: import restores into an empty or new directory only "
            "(move the old state away first)"
        )
    try:
        tar = tarfile.open(archive, "r:gz")  # noqa: SIM115 - closed by the with below
    except (OSError, tarfile.TarError) as exc:
        raise StateDirError(f"{archive}: not a lubtwin state export: {exc}") from None
    with tar:
        try:
            manifest = json.loads(tar.extractfile(MANIFEST_NAME).read())  # type: ignore[union-attr]
        except (KeyError, AttributeError, ValueError) as exc:
            raise StateDirError(f"{archive}: no readable {MANIFEST_NAME}: {exc}") from None
        if manifest.get("format") != EXPORT_FORMAT:
            raise StateDirError(
                f"{archive}: export format {manifest.get('format')!r}, expected {EXPORT_FORMAT!r}"
            )
        names = {m.name for m in tar.getmembers()}
        if JOURNAL_NAME not in names:
            raise StateDirError(f"{archive}: holds no {JOURNAL_NAME}")
        state_dir.mkdir(parents=True, exist_ok=True)
        tar.extractall(state_dir, filter="data")
    journal = state_dir / JOURNAL_NAME
    if hashlib.sha256(journal.read_bytes()).hexdigest() != manifest["journal_sha256"]:
        raise StateDirError(f"{archive}: the journal does not match its checksum (damaged export)")
    with closing(sqlite3.connect(journal)) as db:
        check = db.execute("PRAGMA integrity_check").fetchone()[0]
        missing = [n for n in _snapshot_files(db) if not (state_dir / SNAPSHOT_DIR / n).is_file()]
    if check != "ok":
        raise StateDirError(f"{archive}: the journal fails SQLite's integrity check: {check}")
    if missing:
        raise StateDirError(f"{archive}: the snapshot files {', '.join(missing)} the journal "
                            "refers to are not in the export (damaged export)")
    (state_dir / MANIFEST_NAME).unlink(missing_ok=True)
    return dict(manifest)
