"""A bad readings file (or option) stops ``lubtwin calibrate`` with one clear line, exit 2.

The line names the file, the row (as a spreadsheet numbers it: the header is row 1) and the
column, what was wrong and what was expected; no traceback, and nothing is written. The file
is read by the campaign importer (``services.tools.measurements_file``, tested on its own);
these tests hold what ``calibrate`` makes of it.
"""

import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from services.cli.main import main
from services.tools.calibrate.readings import ReadingsError, read_readings
from services.tools.replay.day import open_day
from tests.services.tools.test_calibrate_synthetic import DEMO_DAY, ROOT
from twin.line_model import LineModel

HEADER = "time,track,rail,chainage_m,interface,mu,sigma,instrument"
GOOD = "2026-12-14T06:10:00-05:00,T1,right,700.5,gauge_face,0.2,0.02,hand_tribometer"


def _write(tmp_path: Path, *rows: str, header: str = HEADER) -> Path:
    path = tmp_path / "readings.csv"
    path.write_text("\n".join([header, *rows]) + "\n", encoding="utf-8")
    return path


def _calibrate(path: Path, out: Path, *extra: str) -> list[str]:
    return ["calibrate", str(DEMO_DAY), "--measurements", str(path), "--out", str(out), *extra]


def test_a_missing_column_fails_without_a_traceback(tmp_path: Path) -> None:
    path = _write(tmp_path, "2026-12-14T06:10:00-05:00,T1,right,700.5,gauge_face,0.2,0.02",
                  header="time,track,rail,chainage_m,interface,mu,sigma")
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", *_calibrate(path, tmp_path / "out")],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert done.stderr.startswith("lubtwin calibrate: error: ")
    assert "row 2, column instrument: missing: a friction reading needs it" in done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("row", "expected"),
    [
        ("2026-12-14T06:10:00,T1,right,700.5,gauge_face,0.2,0.02,hand_tribometer",
         "row 3, column time: '2026-12-14T06:10:00' has no UTC offset; expected one"),
        ("14/12/2026 06:10,T1,right,700.5,gauge_face,0.2,0.02,hand_tribometer",
         "row 3, column time: '14/12/2026 06:10' is not an ISO 8601 time; expected e.g."),
        ("2026-12-14T06:10:00-05:00,T9,right,700.5,gauge_face,0.2,0.02,hand_tribometer",
         "row 3, column track: 'T9' is not a track of line demo; expected one of T1, T2"),
        ("2026-12-14T06:10:00-05:00,T1,right,700.5,gauge_face,low,0.02,hand_tribometer",
         "row 3, column mu: 'low' is not a number; expected e.g. 0.25"),
        ("2026-12-14T06:10:00-05:00,T1,right,9000,gauge_face,0.2,0.02,hand_tribometer",
         "row 3, column chainage_m: 9000 m lies beyond the end of track T1 (5600 m)"),
        ("2026-12-14T06:10:00-05:00,T1,middle,700.5,gauge_face,0.2,0.02,hand_tribometer",
         "row 3, column rail: 'middle': Input should be 'left' or 'right'"),
        ("2026-12-14T06:10:00-05:00,T1,right,700.5,gauge_face,0.2,0,hand_tribometer",
         "row 3, column sigma: 0.0: Input should be greater than 0"),
        ("2026-12-14T06:10:00-05:00,T1,right,700.5,gauge_face,0.2,0.02,",
         "row 3, column instrument: missing: a friction reading needs it"),
    ],
)
def test_a_bad_row_names_its_row_and_column(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], row: str, expected: str,
) -> None:
    path = _write(tmp_path, GOOD, row)
    assert main(_calibrate(path, tmp_path / "out")) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"lubtwin calibrate: error: {path} ")
    assert expected in err, err
    assert err.count("\n") == 1  # one line
    assert not (tmp_path / "out").exists()


def test_unknown_parameters_and_readings_off_the_day_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    path = _write(tmp_path, GOOD, GOOD.replace("06:10", "06:20"))
    assert main(_calibrate(path, tmp_path / "out", "--params", "transport.k")) == 2
    err = capsys.readouterr().err
    assert "unknown parameter 'transport.k'" in err and "transport.k_consume_mg_per_j" in err
    early = _write(tmp_path, GOOD.replace("2026-12-14", "2026-12-01"))
    assert main(_calibrate(early, tmp_path / "out")) == 2
    assert "is before every day file" in capsys.readouterr().err
    assert main(_calibrate(path, tmp_path / "out", "--jobs", "0")) == 2
    assert "--jobs 0" in capsys.readouterr().err


def test_parquet_and_csv_read_the_same_readings(tmp_path: Path) -> None:
    line = LineModel(open_day(DEMO_DAY).config())
    csv_path = _write(tmp_path, GOOD, GOOD.replace("T1,right,700.5", "T2,left,4700"))
    table = pa.table({
        "time": ["2026-12-14T06:10:00-05:00"] * 2, "track": ["T1", "T2"],
        "rail": ["right", "left"], "chainage_m": [700.5, 4700.0],
        "interface": ["gauge_face"] * 2, "mu": [0.2, 0.2], "sigma": [0.02, 0.02],
        "instrument": ["hand_tribometer"] * 2,
    })
    parquet_path = tmp_path / "readings.parquet"
    pq.write_table(table, parquet_path)
    from_csv = read_readings(csv_path, line).friction
    from_parquet = read_readings(parquet_path, line).friction
    assert [r.model_dump(exclude={"event_id"}) for r in from_csv] == [
        r.model_dump(exclude={"event_id"}) for r in from_parquet
    ]
    assert from_csv[0].time_ns == 1_797_246_600 * 10**9  # 2026-12-14 11:10 UTC, by hand


def test_inspections_are_left_out_and_a_file_of_none_but_them_is_refused(tmp_path: Path) -> None:
    line = LineModel(open_day(DEMO_DAY).config())
    header = HEADER + ",kind,lubricant_seen"
    inspection = "2026-12-14T06:10:00-05:00,T1,right,700.5,gauge_face,,,,inspection,yes"
    mixed = _write(tmp_path, GOOD + ",friction,", inspection, header=header)
    found = read_readings(mixed, line)
    assert len(found.friction) == 1 and found.other == 1
    only = _write(tmp_path, inspection, header=header)
    with pytest.raises(ReadingsError, match="no friction readings among its 1 rows"):
        read_readings(only, line)
