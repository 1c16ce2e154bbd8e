"""A network traffic day: one day file per line, from the existing traffic-day generator.

``lubtwin network day --network DIR --date 2026-12-14 --seed S`` writes
``DIR/days/<date>/<line>.mcap``: for every line of ``DIR/network.yaml`` the day
``services.tools.traffic_day.generate_day`` makes of its traffic pattern (jittered
departures, run times, measured speeds, every lubricator's dispenses), from an empty twin,
in the day-file layout the daemon logs and ``lubtwin replay`` reads (one file per line:
a day file holds one line's config and start state, ``services.log.day_file``).

A line's seed is ``S * 1000 + k`` (``k`` its 0-based place in the manifest): the lines'
days are independent draws, and each is the same whatever else is generated or on how many
cores (``jobs``: the lines are made in parallel like a replay, ``services.tools.replay.
parallel.run_in_pool``). A directory of day files replays with ``lubtwin replay DIR
--offline``.
"""

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

from schemas.loading import ConfigError, load_line
from services.tools.network.manifest import NetworkError, read_manifest
from services.tools.replay.parallel import check_jobs, run_in_pool
from services.tools.traffic_day import TrafficError, generate_day, write_traffic_day
from twin.line_model import LineModel

SEED_STRIDE = 1000
"""A line's seed is ``seed * SEED_STRIDE + k``."""

MAX_DAY_LINES = 1000
"""Most lines one network day makes."""


@dataclass(frozen=True)
class LineDay:
    """One generated line's day file and its counts."""

    line: str
    path: str
    seed: int
    passages: int
    dispenses: int
    grease_g: float
    bytes: int


def day_dir(root: Path, day: dt.date) -> Path:
    """Where a network's day files of ``day`` go: ``root/days/<date>``."""
    return Path(root) / "days" / day.isoformat()


def make_line_day(config: Path, day: dt.date, seed: int, out: Path,
                  hours: tuple[dt.time, dt.time] | None = None) -> LineDay:
    """Generate and write one line's day (in this process)."""
    try:
        line = LineModel(load_line(config))
    except ConfigError as exc:
        raise NetworkError(f"line config {config}: {exc}") from None
    traffic = generate_day(line, day, seed=seed, hours=hours)
    path = write_traffic_day(traffic, out / f"{line.id}.mcap")
    return LineDay(line.id, str(path), seed, len(traffic.passages), len(traffic.dispenses),
                   sum(d.mass_g for d in traffic.dispenses), path.stat().st_size)


def generate_network_day(
    root: Path, day: dt.date, *, seed: int = 0, jobs: int | None = None,
    hours: tuple[dt.time, dt.time] | None = None, lines: tuple[str, ...] = (),
) -> list[LineDay]:
    """Every line's day (module docs), in manifest order; ``lines``: only these."""
    manifest = read_manifest(root)
    chosen = check_jobs(jobs)
    entries = list(enumerate(manifest.lines))
    if lines:
        known = {entry.id for _, entry in entries}
        unknown = sorted(set(lines) - known)
        if unknown:
            raise NetworkError(f"no lines {unknown} in {root}/network.yaml; it has "
                               f"{sorted(known)[:5]}...")
        entries = [(k, e) for k, e in entries if e.id in lines]
    if len(entries) > MAX_DAY_LINES:
        raise NetworkError(f"{len(entries)} lines: at most {MAX_DAY_LINES} in one network day")
    out = day_dir(root, day)
    existing = sorted(out.glob("*.mcap")) if out.exists() else []
    if existing:
        raise NetworkError(f"{out} already holds day files ({existing[0].name}, ...): "
                           "remove them or choose another date")
    out.mkdir(parents=True, exist_ok=True)
    args = [(Path(root) / entry.file, day, seed * SEED_STRIDE + k, out, hours)
            for k, entry in sorted(entries, key=lambda e: (-e[1].track_km, e[1].id))]
    try:
        made: list[LineDay] = run_in_pool(make_line_day, args, chosen)
    except TrafficError as exc:
        raise NetworkError(str(exc)) from None
    return sorted(made, key=lambda d: d.line)
