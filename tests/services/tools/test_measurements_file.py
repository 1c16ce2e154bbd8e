"""Campaign files -> measurement events, checked field by field against hand-written rows.

Times are checked against ``calendar.timegm`` of the wall clock minus the offset, worked out
by hand in each test (an implementation independent of the reader's ISO parser).
"""

import calendar
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from schemas.loading import load_line
from schemas.measurements import EnergyReading, FrictionReading, Inspection
from services.tools import measurements_file
from services.tools.measurements_file import (
    MeasurementFileError,
    parse_time_ns,
    read_measurement_rows,
    read_measurements,
)
from twin.line_model import LineModel

NS = 1_000_000_000
EXAMPLE = Path(__file__).parents[3] / "configs" / "measurements" / "demo-c4-tribometer.csv"


def utc_ns(y: int, mo: int, d: int, h: int, mi: int, s: int = 0, frac_ns: int = 0) -> int:
    return calendar.timegm((y, mo, d, h, mi, s, 0, 0, 0)) * NS + frac_ns


@pytest.fixture(scope="module")
def demo() -> LineModel:
    return LineModel(load_line("demo"))


def write(tmp_path: Path, text: str, name: str = "campaign.csv", *, raw: bytes | None = None) -> Path:
    path = tmp_path / name
    path.write_bytes(raw if raw is not None else text.encode())
    return path


def problem(path: Path) -> str:
    with pytest.raises(MeasurementFileError) as caught:
        read_measurements(path)
    return str(caught.value)


def test_friction_rows_field_by_field(tmp_path: Path) -> None:
    path = write(tmp_path, (
        "time,track,rail,chainage_m,interface,mu,sigma,instrument,event_id\n"
        "2026-12-14T10:05:00-05:00,T1,right,720,gauge_face,0.16,0.02,hand_tribometer,a1\n"
        "2026-12-14T16:06:07.123456789+01:00,T2,left,12.5,top_of_rail,0.4,0.05,pendulum,a2\n"
    ))
    first, second = read_measurements(path)
    assert first == FrictionReading(
        kind="friction", event_id="a1", time_ns=utc_ns(2026, 12, 14, 15, 5), track="T1",
        rail="right", chainage_m=720.0, interface="gauge_face", mu=0.16, sigma=0.02,
        instrument="hand_tribometer",
    )
    assert second.time_ns == utc_ns(2026, 12, 14, 15, 6, 7, 123_456_789)  # 16:06 at +01:00
    assert isinstance(second, FrictionReading)
    assert (second.track, second.rail, second.interface, second.mu, second.sigma) == (
        "T2", "left", "top_of_rail", 0.4, 0.05)
    assert second.chainage_m == 12.5 and second.instrument == "pendulum"


def test_span_inspection_and_energy_rows(tmp_path: Path) -> None:
    path = write(tmp_path, (
        "kind,time,track,rail,from_m,to_m,chainage_m,interface,mu,sigma,instrument,film_class,"
        "lubricant_seen,film_g_per_m,inspector,train_id,mass_kg,mean_speed_m_s,gradient,"
        "frontal_area_m2,catenary_voltage_v,power_w\n"
        "friction,2026-12-14T08:00:00Z,T1,right,700,740,,gauge_face,0.2,0.03,other,,,,,,,,,,,\n"
        "inspection,2026-12-14T08:01:00Z,T1,left,,,800,gauge_face,,,visual,thin,,,Ana,,,,,,,\n"
        "Inspection,2026-12-14T08:02:00Z,T1,left,,,801,top_of_rail,,,,,No,,,,,,,,,\n"
        "energy,2026-12-14T08:03:00Z,T1,,690,1010,,,,,,,,,,R12,143000,12.5,0.002,9.8,1500,"
        "250000\n"
    ))
    span, seen_class, not_seen, energy = read_measurements(path)
    assert isinstance(span, FrictionReading)
    assert (span.from_m, span.to_m, span.chainage_m, span.instrument) == (700.0, 740.0, None, "other")
    assert isinstance(seen_class, Inspection)
    assert (seen_class.film_class, seen_class.lubricant_seen, seen_class.chainage_m,
            seen_class.instrument, seen_class.inspector) == ("thin", None, 800.0, "visual", "Ana")
    assert isinstance(not_seen, Inspection)
    assert not_seen.lubricant_seen is False and not_seen.interface == "top_of_rail"
    assert energy == EnergyReading(
        kind="energy", event_id=energy.event_id, time_ns=utc_ns(2026, 12, 14, 8, 3), track="T1",
        train_id="R12", from_m=690.0, to_m=1010.0, mass_kg=143000.0, mean_speed_m_s=12.5,
        gradient=0.002, frontal_area_m2=9.8, catenary_voltage_v=1500.0, power_w=250000.0,
    )


def test_time_without_offset_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, (
        "time,track,rail,chainage_m,interface,mu,sigma,instrument\n"
        "2026-12-14T10:05:00Z,T1,right,720,gauge_face,0.16,0.02,hand_tribometer\n"
        "2026-12-14T10:05:00,T1,right,720,gauge_face,0.16,0.02,hand_tribometer\n"
    ))
    text = problem(path)
    assert f"{path} row 3, column time" in text
    assert "no UTC offset" in text and "nothing imported" in text


@pytest.mark.parametrize("text, ns", [
    ("2026-12-14T10:05:00+01:00", utc_ns(2026, 12, 14, 9, 5)),
    ("2026-12-14T10:05:00-0530", utc_ns(2026, 12, 14, 15, 35)),
    ("2026-12-14 10:05+02", utc_ns(2026, 12, 14, 8, 5)),
    ("2026-12-14T00:30:00.5+01:00", utc_ns(2026, 12, 13, 23, 30, 0, 500_000_000)),
    ("2026-03-29T01:59:59.000000001Z", utc_ns(2026, 3, 29, 1, 59, 59, 1)),
])
def test_iso_times_with_offsets(text: str, ns: int) -> None:
    assert parse_time_ns(text) == ns


def test_rows_counted_as_a_spreadsheet_shows_them(tmp_path: Path) -> None:
    # a BOM, CRLF line ends and a blank line: the bad cell is on the sheet's row 4
    raw = ("\ufefftime,track,rail,chainage_m,interface,mu,sigma,instrument\r\n"
           "2026-12-14T10:05:00Z,T1,right,720,gauge_face,0.16,0.02,hand_tribometer\r\n"
           "\r\n"
           "2026-12-14T10:06:00Z,T1,right,730,gauge_face,0,25,0.02,hand_tribometer\r\n").encode()
    path = write(tmp_path, "", raw=raw)
    text = problem(path)
    assert f"{path} row 4" in text and "9 cells" in text
    fixed = raw.replace(b"0,25,0.02", b"0.25,0.02")
    rows = read_measurement_rows(write(tmp_path, "", "fixed.csv", raw=fixed))
    assert [r.row for r in rows] == [2, 4]
    assert rows[1].event.time_ns == utc_ns(2026, 12, 14, 10, 6)


def test_each_problem_is_placed(tmp_path: Path) -> None:
    path = write(tmp_path, (
        "time,track,rail,chainage_m,interface,mu,sigma,instrument,kind,current_a\n"
        "2026-12-14T10:05:00Z,T1,right,720,gauge_face,\"0,16\",0.02,hand_tribometer,,\n"
        "2026-12-14T10:05:00Z,T1,up,720,gauge_face,0.16,0.02,hand_tribometer,,\n"
        "2026-12-14T10:05:00Z,T1,right,720,gauge_face,2.5,0.02,hand_tribometer,,\n"
        "2026-12-14T10:05:00Z,T1,right,720,gauge_face,0.16,0.02,hand_tribometer,,3\n"
        "2026-12-14T10:05:00Z,T1,right,720,gauge_face,0.16,0.02,hand_tribometer,wear,\n"
        "2026-12-14T10:05:00Z,T1,right,,gauge_face,0.16,,hand_tribometer,,\n"
    ))
    with pytest.raises(MeasurementFileError) as caught:
        read_measurements(path)
    lines = caught.value.problems
    assert f"{path} row 2, column mu: '0,16' is not a number (use a decimal point" in lines[0]
    assert lines[1].startswith(f"{path} row 3, column rail: 'up'")
    assert lines[2].startswith(f"{path} row 4, column mu: 2.5")
    assert lines[3].startswith(f"{path} row 5, column current_a: does not apply to a friction")
    assert lines[4].startswith(f"{path} row 6, column kind: 'wear' is not a kind")
    assert any(x.startswith(f"{path} row 7, column sigma: missing") for x in lines)
    assert "problems, nothing imported" in str(caught.value)


def test_header_problems(tmp_path: Path) -> None:
    text = problem(write(tmp_path, "time,track,mu_measured\n2026-12-14T10:05:00Z,T1,0.2\n"))
    assert "row 1, column 3 ('mu_measured'): not a column" in text
    assert "no column track" in problem(write(tmp_path, "time,rail\nx,y\n", "b.csv"))
    assert "empty" in problem(write(tmp_path, "\n\n", "c.csv"))
    assert "no readings" in problem(write(tmp_path, "time,track\n", "d.csv"))
    assert "expected .csv or .parquet" in problem(write(tmp_path, "x", "e.xlsx"))


def test_default_ids_deduplicate_a_reimport(tmp_path: Path) -> None:
    head = "time,track,rail,chainage_m,interface,mu,sigma,instrument\n"
    row = "2026-12-14T10:05:00Z,T1,right,720,gauge_face,0.16,0.02,hand_tribometer\n"
    other = "2026-12-14T10:06:00Z,T1,right,730,gauge_face,0.2,0.02,hand_tribometer\n"
    first = read_measurements(write(tmp_path, head + row + row + other, "a.csv"))
    renamed = read_measurements(write(tmp_path, head + row + row + other, "renamed.csv"))
    assert [e.event_id for e in first] == [e.event_id for e in renamed]
    # two equal readings in one file are two readings (a repeat at the same spot)
    assert len({e.event_id for e in first}) == 3
    assert first[0].event_id.startswith("meas-2-") and first[2].event_id.startswith("meas-4-")
    edited = read_measurements(write(tmp_path, head + row + row + other.replace("0.2,", "0.3,"), "b.csv"))
    assert [e.event_id for e in edited][:2] == [e.event_id for e in first][:2]
    assert edited[2].event_id != first[2].event_id


def test_duplicate_explicit_ids(tmp_path: Path) -> None:
    path = write(tmp_path, (
        "time,track,rail,chainage_m,interface,mu,sigma,instrument,event_id\n"
        "2026-12-14T10:05:00Z,T1,right,720,gauge_face,0.16,0.02,hand_tribometer,x\n"
        "2026-12-14T10:06:00Z,T1,right,730,gauge_face,0.16,0.02,hand_tribometer,x\n"
    ))
    assert f"{path} row 3, column event_id: 'x' is also the id of row 2" in problem(path)


def test_line_check(tmp_path: Path, demo: LineModel) -> None:
    path = write(tmp_path, (
        "time,track,rail,from_m,to_m,interface,mu,sigma,instrument\n"
        "2026-12-14T10:05:00Z,T9,right,1,2,gauge_face,0.16,0.02,hand_tribometer\n"
        "2026-12-14T10:05:00Z,T1,right,5000,5601,gauge_face,0.16,0.02,hand_tribometer\n"
    ))
    assert len(read_measurements(path)) == 2  # without a line only the readings are checked
    with pytest.raises(MeasurementFileError) as caught:
        read_measurements(path, line=demo)
    assert caught.value.problems == [
        f"{path} row 2, column track: 'T9' is not a track of line demo; expected one of T1, T2",
        f"{path} row 3, column to_m: 5601 m lies beyond the end of track T1 (5600 m); "
        "expected 0 to 5600",
    ]


def test_bounds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    head = "time,track,rail,chainage_m,interface,mu,sigma,instrument\n"
    row = "2026-12-14T10:05:00Z,T1,right,720,gauge_face,0.16,0.02,hand_tribometer\n"
    path = write(tmp_path, head + row * 4)
    monkeypatch.setattr(measurements_file, "MAX_ROWS", 3)
    assert "expected at most 3 readings" in problem(path)
    monkeypatch.setattr(measurements_file, "MAX_ROWS", 4)
    assert len(read_measurements(path)) == 4
    monkeypatch.setattr(measurements_file, "MAX_FILE_BYTES", path.stat().st_size - 1)
    assert f"{path.stat().st_size} bytes; expected at most" in problem(path)
    monkeypatch.undo()
    long_note = head.strip() + ",note\n" + row.strip() + "," + "x" * 2000 + "\n"
    assert "2000 characters; expected at most 1024" in problem(write(tmp_path, long_note, "n.csv"))


def test_parquet_gives_the_same_readings(tmp_path: Path) -> None:
    csv_path = write(tmp_path, (
        "time,track,rail,chainage_m,interface,mu,sigma,instrument\n"
        "2026-12-14T10:05:00-05:00,T1,right,720,gauge_face,0.16,0.02,hand_tribometer\n"
        "2026-12-14T10:08:00-05:00,T1,right,760,gauge_face,0.18,0.02,hand_tribometer\n"
    ))
    columns = {
        "track": ["T1", "T1"], "rail": ["right", "right"], "chainage_m": [720, 760.0],
        "interface": ["gauge_face"] * 2, "mu": [0.16, 0.18], "sigma": [0.02, 0.02],
        "instrument": ["hand_tribometer"] * 2,
    }
    as_text = tmp_path / "text.parquet"
    pq.write_table(pa.table({"time": ["2026-12-14T10:05:00-05:00", "2026-12-14T10:08:00-05:00"],
                             **columns}), as_text)
    stamps = pa.array([utc_ns(2026, 12, 14, 15, 5), utc_ns(2026, 12, 14, 15, 8)],
                      pa.timestamp("ns", "America/Bogota"))
    as_stamps = tmp_path / "stamps.parquet"
    pq.write_table(pa.table({"time": stamps, **columns}), as_stamps)
    expected = read_measurements(csv_path)
    assert read_measurements(as_text) == expected
    assert read_measurements(as_stamps) == expected
    naive = tmp_path / "naive.parquet"
    pq.write_table(pa.table({"time": pa.array([0, 1], pa.timestamp("s")), **columns}), naive)
    assert "timestamps without a time zone" in problem(naive)
    numbers = tmp_path / "numbers.parquet"  # epoch seconds? ns? refused, not guessed
    pq.write_table(pa.table({"time": [1797260700, 1797260880], **columns}), numbers)
    assert f"{numbers} row 2, column time: 1797260700 is a number, not a time" in problem(numbers)
    bad = tmp_path / "bad.parquet"
    pq.write_table(pa.table({"time": ["2026-12-14T10:05:00Z", "x"], **columns}), bad)
    assert f"{bad} row 3, column time: 'x' is not an ISO 8601 time" in problem(bad)


def test_example_campaign_reads_on_the_demo_line(demo: LineModel) -> None:
    rows = read_measurement_rows(EXAMPLE, line=demo)
    assert [r.row for r in rows] == list(range(2, 12))
    c4 = next(c for c in demo.geometry["T1"].curves if c.id == "C4")
    for r in rows:
        assert isinstance(r.event, FrictionReading)
        assert r.event.track == "T1" and r.event.chainage_m is not None
        assert c4.start_m <= r.event.chainage_m <= c4.end_m
    assert rows[0].event.time_ns == utc_ns(2026, 12, 14, 15, 5)  # 10:05 in Bogota (UTC-5)
