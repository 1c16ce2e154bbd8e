"""A minimal reader of a tribometer campaign file for ``lubtwin calibrate`` (CSV or Parquet).

Interim, until the general importer (``services.tools.measurements_file``, issue 13 item 1)
lands: it reads friction readings only. Columns (a header row in CSV; names as listed):

| column | required | what |
| --- | --- | --- |
| ``time`` | yes | ISO 8601 date-time **with** its UTC offset (``2026-12-14T07:30:00-05:00``, ``...Z``) |
| ``track`` | yes | track id of the line |
| ``rail`` | yes | ``left`` or ``right`` (in the track's running direction) |
| ``chainage_m`` | yes* | chainage of a point reading (m); *empty when ``from_m``/``to_m`` give a span |
| ``interface`` | yes | ``gauge_face`` or ``top_of_rail`` |
| ``mu`` | yes | measured friction coefficient (-) |
| ``sigma`` | yes | its standard deviation (-) |
| ``instrument`` | yes | ``hand_tribometer``, ``onboard_estimate``, ``pendulum`` or ``other`` |
| ``from_m``, ``to_m`` | no | a span reading (m) |
| ``event_id``, ``campaign``, ``note`` | no | id (default ``<file stem>-row<n>``), campaign, free text |

Each row becomes a ``schemas.measurements.FrictionReading`` (the bus message), checked
against the line (known track, place on it). Any fault stops the read with one message naming
the file, the row (data rows from 1, with the file line for CSV) and the column, what was
wrong and what was expected; nothing is half-read.
"""

import csv
import datetime as dt
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from schemas.measurements import FrictionReading
from twin.line_model import LineModel

REQUIRED = ("time", "track", "rail", "chainage_m", "interface", "mu", "sigma", "instrument")
OPTIONAL = ("from_m", "to_m", "event_id", "campaign", "note")
FLOATS = ("chainage_m", "from_m", "to_m", "mu", "sigma")
MAX_READINGS = 100_000
"""Most rows a file may hold (a campaign is tens to thousands of readings)."""
MAX_FILE_BYTES = 64 * 1024 * 1024
"""Largest file read (bytes)."""
EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)


class ReadingsError(ValueError):
    """A readings file that cannot be used; the message names file, row and column."""


@dataclass(frozen=True)
class Row:
    """One data row: its number (from 1), its line in the file (CSV) and its cells."""

    number: int
    line: int | None
    cells: dict[str, str | None]


def read_readings(path: Path, line: LineModel) -> list[FrictionReading]:
    """The friction readings of a CSV or Parquet file, checked against ``line`` (module docs)."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise ReadingsError(f"{path}: cannot read the readings file ({exc.strerror})") from None
    if size > MAX_FILE_BYTES:
        raise ReadingsError(f"{path}: {size} bytes, more than the {MAX_FILE_BYTES} a file may hold")
    rows = _parquet_rows(path) if path.suffix.lower() in (".parquet", ".pq") else _csv_rows(path)
    readings: list[FrictionReading] = []
    ids: dict[str, int] = {}
    stem = re.sub(r"[^A-Za-z0-9_.:/@+-]", "_", path.stem)[:120] or "reading"
    for row in rows:
        if row.number > MAX_READINGS:
            raise ReadingsError(f"{path}: more than {MAX_READINGS} readings; split the file")
        reading = _reading(path, row, stem, line)
        if reading.event_id in ids:
            raise ReadingsError(
                f"{_where(path, row)}, column 'event_id': id {reading.event_id!r} repeats row "
                f"{ids[reading.event_id]}; expected a unique id per reading"
            )
        ids[reading.event_id] = row.number
        readings.append(reading)
    if not readings:
        raise ReadingsError(f"{path}: no readings; expected a header row and one row per reading")
    return readings


def _where(path: Path, row: Row) -> str:
    return f"{path}: row {row.number}" + ("" if row.line is None else f" (line {row.line})")


def _check_columns(path: Path, columns: list[str]) -> None:
    missing = [c for c in REQUIRED if c not in columns]
    if missing:
        raise ReadingsError(
            f"{path}: missing column {missing[0]!r}; expected the columns "
            f"{','.join(REQUIRED)} (and optionally {','.join(OPTIONAL)}), got {','.join(columns)}"
        )
    unknown = [c for c in columns if c not in REQUIRED + OPTIONAL]
    if unknown:
        raise ReadingsError(
            f"{path}: unknown column {unknown[0]!r}; expected only {','.join(REQUIRED + OPTIONAL)}"
        )


def _csv_rows(path: Path) -> Iterator[Row]:
    try:
        handle = path.open(encoding="utf-8", newline="")
    except OSError as exc:
        raise ReadingsError(f"{path}: cannot read the readings file ({exc.strerror})") from None
    with handle:
        reader = csv.reader(handle)
        try:
            header = next(reader, None)
            if header is None:
                raise ReadingsError(f"{path}: empty file; expected a header row {','.join(REQUIRED)}")
            columns = [c.strip() for c in header]
            _check_columns(path, columns)
            for number, cells in enumerate(reader, start=1):
                if not any(c.strip() for c in cells):
                    continue
                if len(cells) != len(columns):
                    raise ReadingsError(
                        f"{path}: row {number} (line {reader.line_num}): {len(cells)} cells; "
                        f"expected {len(columns)}, one per column of the header"
                    )
                values = {c: (v.strip() or None) for c, v in zip(columns, cells, strict=True)}
                yield Row(number, reader.line_num, values)
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ReadingsError(f"{path}: not a readable CSV file ({exc})") from None


def _parquet_rows(path: Path) -> Iterator[Row]:
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises many kinds; all mean "not a readable file"
        raise ReadingsError(f"{path}: not a readable Parquet file ({exc})") from None
    columns = list(table.column_names)
    _check_columns(path, columns)
    if table.num_rows > MAX_READINGS:
        raise ReadingsError(f"{path}: more than {MAX_READINGS} readings; split the file")
    for number, record in enumerate(table.to_pylist(), start=1):
        yield Row(number, None, {c: _text(record[c]) for c in columns})


def _text(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, dt.datetime):
        return value.isoformat()
    return str(value).strip() or None


def _reading(path: Path, row: Row, stem: str, line: LineModel) -> FrictionReading:
    where = _where(path, row)
    cells = row.cells
    fields: dict[str, Any] = {"kind": "friction"}
    for column in REQUIRED + OPTIONAL:
        text = cells.get(column)
        if column == "time":
            fields["time_ns"] = _time_ns(where, text)
        elif column in FLOATS:
            if text is not None:
                try:
                    fields[column] = float(text)
                except ValueError:
                    raise ReadingsError(
                        f"{where}, column {column!r}: {text!r} is not a number; expected a "
                        "decimal number such as 0.25"
                    ) from None
        elif text is not None:
            fields[column] = text
        elif column in REQUIRED:
            raise ReadingsError(f"{where}, column {column!r}: empty; a value is required")
    fields.setdefault("event_id", f"{stem}-row{row.number}")
    try:
        reading = FrictionReading.model_validate(fields)
    except ValidationError as exc:
        error = exc.errors()[0]
        loc = [str(part) for part in error["loc"]]
        column = "time" if loc[:1] == ["time_ns"] else (loc[0] if loc else "chainage_m")
        raise ReadingsError(
            f"{where}, column {column!r}: {error['msg']} (got {error.get('input')!r})"
        ) from None
    geometry = line.geometry.get(reading.track)
    if geometry is None:
        raise ReadingsError(
            f"{where}, column 'track': unknown track {reading.track!r}; expected one of "
            f"{sorted(line.geometry)} (line {line.id})"
        )
    end_m = geometry.n_segments * geometry.dx_m
    for column in ("chainage_m", "from_m", "to_m"):
        value = getattr(reading, column)
        if value is not None and value > end_m:
            raise ReadingsError(
                f"{where}, column {column!r}: {value} m is beyond the end of track "
                f"{reading.track} ({end_m:g} m); expected 0..{end_m:g} m"
            )
    return reading


def _time_ns(where: str, text: str | None) -> int:
    expected = "expected ISO 8601 with its UTC offset, e.g. 2026-12-14T07:30:00-05:00"
    if text is None:
        raise ReadingsError(f"{where}, column 'time': empty; {expected}")
    try:
        moment = dt.datetime.fromisoformat(text)
    except ValueError:
        raise ReadingsError(f"{where}, column 'time': {text!r} is not a date-time; {expected}") from None
    if moment.tzinfo is None:
        raise ReadingsError(f"{where}, column 'time': {text!r} has no UTC offset; {expected}")
    return (moment - EPOCH) // dt.timedelta(microseconds=1) * 1000
