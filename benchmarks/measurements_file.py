"""Reading campaign files: rows per second of ``services.tools.measurements_file``.

Writes a CSV and a parquet file of ``--rows`` friction readings on the demo line (default the
reader's cap, 100 000) into a temporary directory, reads each ``--repeat`` times (best kept),
with and without the line check, and prints rows/s and the peak of Python allocations.
"""

import argparse
import tempfile
import time
import tracemalloc
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from schemas.loading import load_line
from services.tools.measurements_file import MAX_ROWS, read_measurement_rows
from twin.line_model import LineModel

HEAD = "time,track,rail,chainage_m,interface,mu,sigma,instrument,note"


def write_files(directory: Path, rows: int) -> tuple[Path, Path]:
    times = [f"2026-12-14T{5 + i // 3600 % 18:02d}:{i // 60 % 60:02d}:{i % 60:02d}-05:00"
             for i in range(rows)]
    chainage = [690.0 + (i % 320) for i in range(rows)]
    mu = [0.12 + (i % 30) / 100 for i in range(rows)]
    csv = directory / "campaign.csv"
    with csv.open("w") as out:
        out.write(HEAD + "\n")
        for t, x, m in zip(times, chainage, mu, strict=True):
            out.write(f"{t},T1,right,{x},gauge_face,{m},0.02,hand_tribometer,walk\n")
    parquet = directory / "campaign.parquet"
    pq.write_table(pa.table({
        "time": times, "track": ["T1"] * rows, "rail": ["right"] * rows, "chainage_m": chainage,
        "interface": ["gauge_face"] * rows, "mu": mu, "sigma": [0.02] * rows,
        "instrument": ["hand_tribometer"] * rows, "note": ["walk"] * rows,
    }), parquet)
    return csv, parquet


def best(path: Path, line: LineModel | None, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        read_measurement_rows(path, line=line)
        times.append(time.perf_counter() - started)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rows", type=int, default=MAX_ROWS)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    line = LineModel(load_line("demo"))
    with tempfile.TemporaryDirectory() as tmp:
        csv, parquet = write_files(Path(tmp), args.rows)
        print(f"{args.rows} rows: CSV {csv.stat().st_size / 1e6:.1f} MB, parquet "
              f"{parquet.stat().st_size / 1e6:.1f} MB")
        for path in (csv, parquet):
            for checked in (None, line):
                seconds = best(path, checked, args.repeat)
                what = "with the line check" if checked else "readings only"
                print(f"  {path.suffix[1:]:8s} {what:20s}: {seconds:6.2f} s, "
                      f"{args.rows / seconds:9,.0f} rows/s")
            tracemalloc.start()
            read_measurement_rows(path, line=line)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            print(f"  {path.suffix[1:]:8s} peak Python allocations {peak / 1e6:.0f} MB")


if __name__ == "__main__":
    main()
