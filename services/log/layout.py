"""Where a day log lives: service days in the line's zone, their bounds, file names and listing."""

import datetime as dt
import os
import re
from pathlib import Path
from zoneinfo import ZoneInfo

from schemas.events import (
    DispenseEvent,
    LubricatorCommand,
    PassageEvent,
    ReportedSettings,
    WeatherEvent,
)
from schemas.measurements import EnergyReading, FrictionReading, Inspection, MeasurementEvent

NS = 1_000_000_000
_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
_DAY_FILE = re.compile(r"^(?P<line>.+)-(?P<day>\d{4}-\d{2}-\d{2})(?:\.(?P<part>\d+))?\.mcap$")


def service_day(event_time_ns: int, zone: ZoneInfo) -> dt.date:
    """The service day of an event time (ns UTC): its local date in ``zone``."""
    return dt.datetime.fromtimestamp(event_time_ns // NS, tz=zone).date()


def day_bounds_ns(day: dt.date, zone: ZoneInfo) -> tuple[int, int]:
    """[start, end) of a service day in ns UTC: local midnight to the next local midnight."""
    return _midnight_ns(day, zone), _midnight_ns(day + dt.timedelta(days=1), zone)


def _midnight_ns(day: dt.date, zone: ZoneInfo) -> int:
    # A midnight skipped by a DST change resolves (fold=0) to the instant of the change.
    local = dt.datetime.combine(day, dt.time.min, tzinfo=zone)
    return (local - _EPOCH) // dt.timedelta(microseconds=1) * 1000


def event_time_of(
    event: PassageEvent | DispenseEvent | LubricatorCommand | ReportedSettings | WeatherEvent
    | FrictionReading | Inspection | EnergyReading | MeasurementEvent,
) -> int:
    """The event time (ns UTC) that places an event in a service day (a passage: its exit)."""
    if isinstance(event, MeasurementEvent):  # the payload of the measurement topic: its reading
        return event.root.time_ns
    return event.exit_time_ns if isinstance(event, PassageEvent) else event.time_ns


def day_file_path(directory: Path, line: str, day: dt.date, part: int = 1) -> Path:
    """``<directory>/<line>/<line>-<YYYY-MM-DD>[.<part>].mcap`` (no part number for part 1)."""
    suffix = "" if part == 1 else f".{part}"
    return Path(directory) / line / f"{line}-{day.isoformat()}{suffix}.mcap"


def day_files(directory: Path, line: str) -> list[Path]:
    """The day files of a line in ``<directory>/<line>/``, by day and part."""
    found: list[tuple[dt.date, int, Path]] = []
    for path in (Path(directory) / line).glob("*.mcap"):
        match = _DAY_FILE.match(path.name)
        if match is None or match["line"] != line:
            continue
        part = int(match["part"]) if match["part"] else 1
        found.append((dt.date.fromisoformat(match["day"]), part, path))
    return [path for _, _, path in sorted(found)]


def fsync_dir(directory: Path) -> None:
    """Make a new file's directory entry durable (POSIX; a no-op where unsupported)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
