"""Campaign files round-trip: any friction readings written as a spreadsheet would write them
read back as the same readings, in CSV and parquet, with Hypothesis.

The writer here is independent of the reader's ISO parser: it renders each reading's time in
a random whole-minute UTC offset with ``datetime`` arithmetic (and the nanoseconds by hand),
floats with ``repr`` (what CSV writers give for a double), and puts blank lines, a BOM and
CRLF line ends in at random; the expected row numbers count those lines.
"""

import datetime as dt
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.measurements import FrictionReading
from services.tools.measurements_file import read_measurement_rows

SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])
EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
HEAD = ["event_id", "time", "track", "rail", "chainage_m", "from_m", "to_m", "interface", "mu",
        "sigma", "instrument", "campaign"]

finite = {"allow_nan": False, "allow_infinity": False}


@st.composite
def readings(draw: st.DrawFn) -> tuple[FrictionReading, int]:
    """A friction reading and the UTC offset (minutes) its time is written in."""
    point = draw(st.booleans())
    place: dict[str, float | None]
    if point:
        place = {"chainage_m": draw(st.floats(0.0, 5600.0, **finite))}
    else:
        a = draw(st.floats(0.0, 5599.0, **finite))
        place = {"from_m": a, "to_m": draw(st.floats(a, 5600.0, exclude_min=True, **finite))}
    reading = FrictionReading(
        kind="friction", event_id=f"r{draw(st.integers(0, 10**9))}",
        time_ns=draw(st.integers(0, 4_000_000_000 * 10**9)),  # to the year 2096
        track=draw(st.sampled_from(["T1", "T2"])), rail=draw(st.sampled_from(["left", "right"])),
        interface=draw(st.sampled_from(["gauge_face", "top_of_rail"])),
        mu=draw(st.floats(0.0, 1.5, exclude_min=True, **finite)),
        sigma=draw(st.floats(0.0, 1.0, exclude_min=True, **finite)),
        instrument=draw(st.sampled_from(["hand_tribometer", "onboard_estimate", "pendulum", "other"])),
        campaign=draw(st.none() | st.text("abcXYZ 0-9_", min_size=1, max_size=20).filter(str.strip)
                      .map(str.strip)),
        **place,
    )
    return reading, draw(st.integers(-14 * 60, 14 * 60))


def iso(time_ns: int, offset_min: int) -> str:
    seconds, nanos = divmod(time_ns, 10**9)
    zone = dt.timezone(dt.timedelta(minutes=offset_min))
    wall = (EPOCH + dt.timedelta(seconds=seconds)).astimezone(zone)
    sign = "+" if offset_min >= 0 else "-"
    hours, minutes = divmod(abs(offset_min), 60)
    return f"{wall:%Y-%m-%dT%H:%M:%S}.{nanos:09d}{sign}{hours:02d}:{minutes:02d}"


def cells(reading: FrictionReading, offset_min: int) -> list[str]:
    def text(value: object) -> str:
        return "" if value is None else repr(value) if isinstance(value, float) else str(value)

    by_column = {**reading.model_dump(), "time": iso(reading.time_ns, offset_min)}
    return [text(by_column[c]) for c in HEAD]


@SETTINGS
@given(st.lists(readings(), min_size=1, max_size=12, unique_by=lambda r: r[0].event_id),
       st.lists(st.booleans(), min_size=13, max_size=13), st.booleans(), st.booleans())
def test_csv_and_parquet_round_trip(
    tmp_path_factory: object, rows: list[tuple[FrictionReading, int]], blank_after: list[bool],
    bom: bool, crlf: bool,
) -> None:
    directory: Path = tmp_path_factory.mktemp("campaign")  # type: ignore[attr-defined]
    end = "\r\n" if crlf else "\n"
    lines, expected_rows = [",".join(HEAD)], []
    for i, (reading, offset) in enumerate(rows):
        if blank_after[i]:
            lines.append("")
        lines.append(",".join(f'"{c}"' if "," in c else c for c in cells(reading, offset)))
        expected_rows.append(len(lines))  # 1-based: the header is line 1
    path = directory / "campaign.csv"
    path.write_bytes(("\ufeff" if bom else "").encode() + end.join(lines).encode() + end.encode())
    got = read_measurement_rows(path)
    assert [r.event for r in got] == [r for r, _ in rows]
    assert [r.row for r in got] == expected_rows
    table = {c: [cells(r, o)[k] or None for r, o in rows] for k, c in enumerate(HEAD)}
    parquet = directory / "campaign.parquet"
    pq.write_table(pa.table(table), parquet)
    assert [r.event for r in read_measurement_rows(parquet)] == [r for r, _ in rows]
