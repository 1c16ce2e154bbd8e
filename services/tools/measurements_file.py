"""Field campaigns as files: a CSV or parquet table of readings -> measurement events.

One row is one reading of ``schemas.measurements`` (a friction reading, an inspection or an
on-board energy reading, by the ``kind`` column; ``friction`` when blank or absent). The
columns are the reading's fields (README "Feeding a tribometer campaign" lists them) with
two exceptions: ``time`` is ISO 8601 text WITH a UTC offset (``2026-12-14T09:30:00+01:00``,
``...Z``; a parquet file may also give a timestamp column with a time zone), converted to
``time_ns`` (ns since the epoch, UTC), and ``event_id`` may be left out.

A row without ``event_id`` gets ``meas-<row>-<digest>``: ``<row>`` its row number and
``<digest>`` 16 hex of a SHA-256 over that number and the reading the row holds. The same file
imported again, under any name, gives the same ids, and the daemon answers those readings
as duplicates instead of counting them twice; a row edited after an import is a new reading
(the old one stays in the twin), and rows inserted above others renumber them: append new
readings at the end, or give ``event_id``.

Every problem names the file, the row as a spreadsheet shows it (1-based, the header is row
1, blank lines count) and the column, and what was expected; the file is read whole before
anything is returned, so a file with a problem yields nothing. Bounded: at most
``MAX_FILE_BYTES`` and ``MAX_ROWS`` data rows. CSV: UTF-8 with or without a BOM, CRLF or
LF, blank lines skipped.
"""

import csv
import datetime as dt
import hashlib
import io
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from schemas.measurements import EnergyReading, FrictionReading, Inspection, Measurement
from twin.line_model import LineModel

MAX_FILE_BYTES = 64 * 1024 * 1024
"""Largest campaign file read (bytes)."""
MAX_ROWS = 100_000
"""Most data rows of one file (a campaign of a line is hundreds; a year of on-board
estimates of one train tens of thousands)."""
MAX_PROBLEMS = 50
"""Problems listed at most in one error (the count says how many there were)."""
MAX_CELL_CHARS = 1024
"""Longest cell accepted (characters): the longest text field (``note``) is 512."""

KINDS: dict[str, type[FrictionReading] | type[Inspection] | type[EnergyReading]] = {
    "friction": FrictionReading, "inspection": Inspection, "energy": EnergyReading,
}
"""``kind`` column value -> the reading it makes."""
DEFAULT_KIND = "friction"

FLOAT_COLUMNS = frozenset({
    "chainage_m", "from_m", "to_m", "mu", "sigma", "film_g_per_m", "sigma_g_per_m", "mass_kg",
    "mean_speed_m_s", "acceleration_m_s2", "gradient", "frontal_area_m2", "catenary_voltage_v",
    "current_a", "power_w", "p_rest_sigma_w",
})
BOOL_COLUMNS = frozenset({"lubricant_seen"})
TEXT_COLUMNS = frozenset({
    "event_id", "track", "rail", "interface", "instrument", "campaign", "note", "film_class",
    "inspector", "train_id",
})
TIME_COLUMN = "time"
KIND_COLUMN = "kind"
COLUMNS = frozenset({TIME_COLUMN, KIND_COLUMN} | FLOAT_COLUMNS | BOOL_COLUMNS | TEXT_COLUMNS)
"""Every column a campaign file may have."""
REQUIRED_COLUMNS = ("time", "track")
"""Columns every file needs (the others depend on the kind of each row)."""
PLACE_COLUMNS = ("chainage_m", "from_m", "to_m")

TRUE_WORDS = frozenset({"true", "yes", "y", "1"})
FALSE_WORDS = frozenset({"false", "no", "n", "0"})

_ISO = re.compile(
    r"(\d{4}-\d{2}-\d{2}[T ]\d{2}:\d{2}(?::\d{2})?)(?:[.,](\d{1,9}))?"
    r"(?:(Z|z)|([+-])(\d{2})(?::?(\d{2}))?)?"
)
_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
TIME_EXAMPLE = "2026-12-14T09:30:00+01:00"


class MeasurementFileError(ValueError):
    """A campaign file that cannot be read; ``problems`` are its lines, each placed."""

    def __init__(self, path: Path, problems: Sequence[str], total: int | None = None) -> None:
        self.path = path
        self.problems = list(problems)
        count = len(self.problems) if total is None else total
        if count == 1:
            text = f"{self.problems[0]}; nothing imported"
        else:
            more = "" if count <= len(self.problems) else f"\n  ... and {count - len(self.problems)} more"
            text = f"{path}: {count} problems, nothing imported:\n  " + "\n  ".join(self.problems) + more
        super().__init__(text)


@dataclass(frozen=True)
class FileReading:
    """One reading of a campaign file and the row it came from (1-based, header = row 1)."""

    row: int
    event: Measurement


class CellError(ValueError):
    """A cell that does not hold what its column needs; the message says what was expected."""


def parse_time_ns(text: str) -> int:
    """ISO 8601 text with a UTC offset -> ns since the epoch (UTC), exact to the ns.

    ``CellError`` without an offset: a local time is ambiguous (which zone, which side of a
    clock change) and a reading placed an hour off meets another state of the rail.
    """
    match = _ISO.fullmatch(text.strip())
    if match is None:
        raise CellError(
            f"{text!r} is not an ISO 8601 time; expected e.g. {TIME_EXAMPLE} or 2026-12-14T08:30:00Z"
        )
    stamp, fraction, zulu, sign, hours, minutes = match.groups()
    if zulu is None and sign is None:
        raise CellError(
            f"{text!r} has no UTC offset; expected one, e.g. {TIME_EXAMPLE} (local time and its "
            "offset) or ...Z (UTC): without it the time is ambiguous"
        )
    offset = "+00:00" if zulu is not None else f"{sign}{hours}:{minutes or '00'}"
    try:
        when = dt.datetime.fromisoformat(stamp.replace(" ", "T") + offset)
    except ValueError as exc:
        raise CellError(f"{text!r} is not a valid time ({exc}); expected e.g. {TIME_EXAMPLE}") from None
    delta = when - _EPOCH
    nanos = int((fraction or "").ljust(9, "0"))
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + nanos


def _float(value: object) -> float:
    if isinstance(value, bool):
        raise CellError(f"{value!r} is not a number")
    if isinstance(value, int | float):
        return float(value)
    assert isinstance(value, str)
    try:
        return float(value)
    except ValueError:
        hint = " (use a decimal point, not a comma)" if re.fullmatch(r"-?\d+,\d+", value) else ""
        raise CellError(f"{value!r} is not a number{hint}; expected e.g. 0.25") from None


def _bool(value: object) -> bool:
    if isinstance(value, bool):
        return value
    word = str(value).strip().lower()
    if word in TRUE_WORDS:
        return True
    if word in FALSE_WORDS:
        return False
    raise CellError(f"{value!r} is not yes or no; expected true/false, yes/no or 1/0")


def _text(value: object) -> str:
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise CellError(f"{value!r} is not text")
    return str(value)


class NanosUTC(int):
    """A time already in ns since the epoch, UTC: a parquet timestamp with a time zone."""


def _time(value: object) -> int:
    if isinstance(value, NanosUTC):
        return int(value)
    if isinstance(value, int | float) and not isinstance(value, bool):
        raise CellError(
            f"{value!r} is a number, not a time; expected ISO 8601 text with its offset (e.g. "
            f"{TIME_EXAMPLE}) or, in parquet, a timestamp column with a time zone"
        )
    if not isinstance(value, str):
        raise CellError(f"{value!r} is not a time; expected ISO 8601 text, e.g. {TIME_EXAMPLE}")
    return parse_time_ns(value)


def _converter(column: str) -> Callable[[object], object]:
    if column in FLOAT_COLUMNS:
        return _float
    if column in BOOL_COLUMNS:
        return _bool
    return _text


PLACEHOLDER_ID = "meas-pending"
"""The id a row without ``event_id`` is validated under before its own is derived."""


def default_event_id(row: int, reading: Measurement) -> str:
    """``meas-<row>-<16 hex>``: the id of a row without ``event_id`` (module docs).

    The digest is over the row number and the reading as validated (its JSON without the
    id), so a CSV and a parquet file of the same readings, or ``720`` and ``720.0``, agree.
    """
    body = reading.model_dump_json(exclude={"event_id"})
    return f"meas-{row}-{hashlib.sha256(f'{row}|{body}'.encode()).hexdigest()[:16]}"


def _where(path: Path, row: int, column: str | None) -> str:
    return f"{path} row {row}" + ("" if column is None else f", column {column}")


def _pydantic_problems(path: Path, row: int, kind: str, exc: ValidationError) -> list[str]:
    """The model's complaints, each placed at its column (the model's own check: its columns)."""
    out = []
    for error in exc.errors():
        loc = [str(part) for part in error["loc"]]
        field = loc[0] if loc else None
        column = "time" if field == "time_ns" else field
        message = error["msg"].removeprefix("Value error, ")
        if error["type"] == "extra_forbidden":
            message = f"does not apply to a {kind} reading: leave it blank"
        elif error["type"] == "missing":
            message = f"missing: a {kind} reading needs it"
        elif column is not None and "input" in error:
            message = f"{error['input']!r}: {message}"
        if column is None:  # a check of several columns: the message names them
            columns = {
                "friction": "chainage_m/from_m/to_m",
                "inspection": "chainage_m/from_m/to_m/lubricant_seen/film_class/film_g_per_m",
                "energy": "from_m/to_m/current_a/power_w",
            }[kind]
            out.append(f"{_where(path, row, columns)}: {message}")
        else:
            out.append(f"{_where(path, row, column)}: {message}")
    return out


def _line_problems(path: Path, row: int, event: Measurement, line: LineModel) -> list[str]:
    """Track of the line, place on the track (what the daemon would refuse, said per row)."""
    geometry = line.geometry.get(event.track)
    if geometry is None:
        return [f"{_where(path, row, 'track')}: {event.track!r} is not a track of line "
                f"{line.id}; expected one of {', '.join(sorted(line.geometry))}"]
    length = geometry.n_segments * geometry.dx_m  # as the daemon holds it (check_measurement)
    out = []
    for column in PLACE_COLUMNS:
        value = getattr(event, column, None)
        if value is not None and value > length:
            out.append(f"{_where(path, row, column)}: {value:g} m lies beyond the end of track "
                       f"{event.track} ({length:g} m); expected 0 to {length:g}")
    return out


def _make(path: Path, row: int, cells: dict[str, object]) -> tuple[Measurement | None, list[str]]:
    """One row's reading, or its problems."""
    problems: list[str] = []
    kind = str(cells.pop(KIND_COLUMN, DEFAULT_KIND)).strip().lower()
    model = KINDS.get(kind)
    if model is None:
        return None, [f"{_where(path, row, KIND_COLUMN)}: {kind!r} is not a kind of reading; "
                      f"expected one of {', '.join(KINDS)} (blank: {DEFAULT_KIND})"]
    body: dict[str, object] = {"kind": kind}
    for column, value in cells.items():
        try:
            if column == TIME_COLUMN:
                body["time_ns"] = _time(value)
            else:
                body[column] = _converter(column)(value)
        except CellError as exc:
            problems.append(f"{_where(path, row, column)}: {exc}")
    if TIME_COLUMN not in cells:
        problems.append(f"{_where(path, row, TIME_COLUMN)}: blank; expected a time, e.g. {TIME_EXAMPLE}")
    if problems:
        return None, problems
    derive = "event_id" not in body
    body.setdefault("event_id", PLACEHOLDER_ID)
    try:
        reading = model.model_validate(body)
    except ValidationError as exc:
        return None, _pydantic_problems(path, row, kind, exc)
    if derive:
        reading = reading.model_copy(update={"event_id": default_event_id(row, reading)})
    return reading, []


def _csv_rows(path: Path, data: bytes) -> Iterator[tuple[int, dict[str, object]]]:
    """(row number, non-blank cells by column) of a CSV file; the header checked."""
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MeasurementFileError(
            path, [f"{path}: not UTF-8 text (byte {exc.start}); expected a UTF-8 CSV file"]
        ) from None
    reader = csv.reader(io.StringIO(text, newline=""))
    header: list[str] | None = None
    for row, cells in enumerate(reader, start=1):
        if not any(c.strip() for c in cells):
            continue  # a blank line (or a row of empty cells): a spreadsheet's empty row
        if header is None:
            header = _header(path, row, cells)
            continue
        if len(cells) > len(header):
            extra = [c for c in cells[len(header):] if c.strip()]
            if extra:
                raise MeasurementFileError(path, [
                    f"{_where(path, row, None)}: {len(cells)} cells but the header (row 1) names "
                    f"{len(header)} columns; expected at most {len(header)}"
                ])
        yield row, {
            header[i]: _cell(path, row, header[i], c.strip())
            for i, c in enumerate(cells[:len(header)]) if c.strip()
        }
    if header is None:
        raise MeasurementFileError(path, [f"{path}: empty; expected a header row naming "
                                          "the columns, then one reading per row"])


def _cell(path: Path, row: int, column: str, value: str) -> str:
    if len(value) > MAX_CELL_CHARS:
        raise MeasurementFileError(path, [
            f"{_where(path, row, column)}: {len(value)} characters; expected at most {MAX_CELL_CHARS}"
        ])
    return value


def _header(path: Path, row: int, cells: list[str]) -> list[str]:
    names = [c.strip().lower() for c in cells]
    problems = []
    for index, name in enumerate(names, start=1):
        if name not in COLUMNS:
            problems.append(
                f"{path} row {row}, column {index} ({cells[index - 1].strip()!r}): not a "
                f"column of a campaign file; expected one of {', '.join(sorted(COLUMNS))}"
            )
        elif names.index(name) != index - 1:
            problems.append(f"{path} row {row}, column {index}: {name!r} named twice")
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        problems.append(f"{path} row {row}: no column {', '.join(missing)}; the header must "
                        f"name at least {', '.join(REQUIRED_COLUMNS)}")
    if problems:
        raise MeasurementFileError(path, problems)
    return names


def _parquet_rows(path: Path) -> Iterator[tuple[int, dict[str, object]]]:
    """(row number as in the CSV form: the first data row is 2, non-null cells) of a parquet file."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    try:
        file = pq.ParquetFile(path)
    except (pa.ArrowException, OSError) as exc:
        raise MeasurementFileError(path, [f"{path}: not a parquet file ({exc})"]) from None
    rows = file.metadata.num_rows
    if rows > MAX_ROWS:
        raise MeasurementFileError(path, [_too_many(path, rows)])
    table = file.read()
    names = [n.strip().lower() for n in table.column_names]
    _header(path, 1, list(table.column_names))
    columns: list[list[Any]] = []
    for name, column in zip(names, table.columns, strict=True):
        if pa.types.is_timestamp(column.type):
            if name != TIME_COLUMN:
                raise MeasurementFileError(path, [f"{path}, column {name}: a timestamp; "
                                                  "expected it only in column time"])
            if column.type.tz is None:
                raise MeasurementFileError(path, [
                    f"{path}, column time: timestamps without a time zone; expected them "
                    "with one (UTC or the local zone), or ISO 8601 text with an offset"
                ])
            nanos = pc.cast(pc.cast(column, pa.timestamp("ns", column.type.tz)), pa.int64())
            columns.append([None if v is None else NanosUTC(v) for v in nanos.to_pylist()])
            continue
        columns.append(column.to_pylist())
    for index in range(table.num_rows):
        cells = {}
        for name, values in zip(names, columns, strict=True):
            value = values[index]
            if value is None or (isinstance(value, str) and not value.strip()):
                continue
            cells[name] = _cell(path, index + 2, name, value.strip()) if isinstance(value, str) else value
        if cells:
            yield index + 2, cells


def _too_many(path: Path, rows: int) -> str:
    return (f"{path}: {rows} rows or more; expected at most {MAX_ROWS} readings in one "
            "file (split the campaign into several files)")


def read_measurement_rows(path: Path, *, line: LineModel | None = None) -> list[FileReading]:
    """Every reading of a campaign file with its row (module docs); ``MeasurementFileError``.

    ``line``: also check each row's track and place against that line (the daemon refuses
    them otherwise); without it only the readings themselves are checked.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise MeasurementFileError(path, [f"{path}: cannot be read ({exc.strerror})"]) from None
    if size > MAX_FILE_BYTES:
        raise MeasurementFileError(path, [
            f"{path}: {size} bytes; expected at most {MAX_FILE_BYTES} (split the campaign)"
        ])
    suffix = path.suffix.lower()
    if suffix == ".csv":
        rows = _csv_rows(path, path.read_bytes())
    elif suffix in (".parquet", ".pq"):
        rows = _parquet_rows(path)
    else:
        raise MeasurementFileError(path, [
            f"{path}: unknown file type {suffix or '(none)'!r}; expected .csv or .parquet"
        ])
    readings: list[FileReading] = []
    problems: list[str] = []
    count = 0
    first_of: dict[str, int] = {}
    for row, cells in rows:
        if len(readings) + count >= MAX_ROWS:
            raise MeasurementFileError(path, [_too_many(path, MAX_ROWS + 1)])
        event, found = _make(path, row, cells)
        if event is not None and line is not None:
            found = _line_problems(path, row, event, line)
        if event is not None and not found:
            earlier = first_of.setdefault(event.event_id, row)
            if earlier != row:
                found = [f"{_where(path, row, 'event_id')}: {event.event_id!r} is also the id of "
                         f"row {earlier}; expected every reading to have its own"]
        if found:
            count += 1
            problems.extend(found)
            continue
        assert event is not None
        readings.append(FileReading(row, event))
    if problems:
        raise MeasurementFileError(path, problems[:MAX_PROBLEMS], total=len(problems))
    if not readings:
        raise MeasurementFileError(path, [f"{path}: no readings; expected a row per reading "
                                          "below the header"])
    return readings


def read_measurements(path: Path, *, line: LineModel | None = None) -> list[Measurement]:
    """Every reading of a campaign file, in file order (``read_measurement_rows``)."""
    return [r.event for r in read_measurement_rows(path, line=line)]
