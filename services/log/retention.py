"""Retention of a line's day logs: by age in service days and by total size, oldest first.

Age is counted in service days back from the newest day file of the line (event time, not
the wall clock, so a replay at speed keeps what the live twin would): ``keep_days=7`` keeps
the newest seven service days. The size bound removes whole files, oldest first, until the
line's files add up to at most ``max_bytes``. The file being written is never removed, nor
counted out (a day file alone above the bound stays). A crash's kept leftovers
(``<day file>.unfinished``) go with their day.
"""

import datetime as dt
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DayLogFile:
    """One file of a line's day logs: its service day, part, size (bytes)."""

    path: Path
    day: dt.date
    part: int
    size: int


@dataclass
class Pruned:
    """What ``prune_day_logs`` removed, and what is left (bytes)."""

    removed: list[Path] = field(default_factory=list)
    removed_bytes: int = 0
    kept_bytes: int = 0


def line_day_logs(directory: Path, line: str) -> list[DayLogFile]:
    """Every day-log file of ``line`` in ``<directory>/<line>/`` (leftovers too), oldest first."""
    pattern = re.compile(
        rf"^{re.escape(line)}-(?P<day>\d{{4}}-\d{{2}}-\d{{2}})(?:\.(?P<part>\d+))?\.mcap(?:\..+)?$"
    )
    found: list[DayLogFile] = []
    for path in (Path(directory) / line).glob(f"{line}-*.mcap*"):
        match = pattern.match(path.name)
        if match is None or not path.is_file():
            continue
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            continue
        part = int(match["part"]) if match["part"] else 1
        found.append(DayLogFile(path, dt.date.fromisoformat(match["day"]), part, size))
    return sorted(found, key=lambda f: (f.day, f.part, f.path.name))


def prune_day_logs(
    directory: Path,
    line: str,
    *,
    keep_days: int | None = None,
    max_bytes: int | None = None,
    writing: Path | None = None,
) -> Pruned:
    """Remove the line's day logs beyond ``keep_days`` service days or ``max_bytes`` in all.

    ``None`` for both keeps everything. ``writing`` (the file open for writing) always
    stays. A file that cannot be removed is logged and left.
    """
    if keep_days is not None and keep_days < 1:
        raise ValueError(f"keep_days must be at least 1, not {keep_days}")
    if max_bytes is not None and max_bytes < 0:
        raise ValueError(f"max_bytes must not be negative, not {max_bytes}")
    files = line_day_logs(directory, line)
    current = None if writing is None else Path(writing).resolve()
    result = Pruned()
    if not files:
        return result
    doomed: set[Path] = set()
    if keep_days is not None:
        newest = max(f.day for f in files)
        first_kept = newest - dt.timedelta(days=keep_days - 1)
        doomed.update(f.path for f in files if f.day < first_kept)
    if max_bytes is not None:
        total = sum(f.size for f in files if f.path not in doomed)
        for f in files:
            if total <= max_bytes:
                break
            if f.path not in doomed and f.path.resolve() != current:
                doomed.add(f.path)
                total -= f.size
    for f in files:
        if f.path not in doomed or f.path.resolve() == current:
            result.kept_bytes += f.size
            continue
        try:
            f.path.unlink()
        except OSError as exc:
            log.warning("day log %s could not be removed: %s", f.path, exc)
            result.kept_bytes += f.size
            continue
        result.removed.append(f.path)
        result.removed_bytes += f.size
    if result.removed:
        log.info(
            "day logs of %s: removed %d files (%d bytes), %d bytes kept",
            line, len(result.removed), result.removed_bytes, result.kept_bytes,
        )
    return result
