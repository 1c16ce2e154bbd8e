"""``lubtwin traffic``: generate a service day of passages and dispenses into a day file.

The day comes from ``services.tools.traffic_day``: jittered departures, run times, some
measured speeds and the dispenses of every lubricator's controller; deterministic for a seed.
"""

import argparse
import datetime as dt
from pathlib import Path

from schemas.loading import load_line
from services.cli.exits import fail
from services.log.errors import McapLogError
from services.tools.traffic_day import (
    TrafficError,
    TrafficSettings,
    describe,
    generate_day,
    start_state,
    write_traffic_day,
)
from twin.line_model import LineModel


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``traffic``."""
    parser = subparsers.add_parser(
        "traffic",
        help="generate a realistic service day of passage and dispense events (day file)",
        description="Generate one service day of a line's traffic pattern — jittered "
        "departures, run times, some measured speeds, and the dispenses of every "
        "lubricator's controller — into an MCAP day file; deterministic for a seed.",
    )
    parser.add_argument("--config", required=True, metavar="LINE",
                        help="line config (path or name in configs/lines/)")
    parser.add_argument("--date", required=True, type=dt.date.fromisoformat,
                        metavar="YYYY-MM-DD", help="the service day (local date of the line)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--out", required=True, type=Path, metavar="FILE", help="day file to write")
    parser.add_argument(
        "--state", type=Path, default=None, metavar="FILE",
        help="start from this state: a day file (.mcap, its start state) or a snapshot.npz "
        "written by 'lubtwin replay --offline' (default: an empty twin)",
    )
    parser.add_argument("--hours", default=None, metavar="HH:MM-HH:MM",
                        help="only the trains entering in these local hours")
    parser.add_argument("--departure-jitter", type=float, default=None, metavar="S",
                        help="largest departure delay or advance (s, default 60)")
    parser.add_argument("--measured-share", type=float, default=None, metavar="F",
                        help="share of trains reporting a measured mean speed (default 0.25)")
    parser.set_defaults(run=command)


def parse_hours(text: str | None) -> tuple[dt.time, dt.time] | None:
    """``--hours HH:MM-HH:MM`` as (start, end); ``TrafficError`` saying the form if it is not."""
    if text is None:
        return None
    try:
        start, end = text.split("-")
        return dt.time.fromisoformat(start.strip()), dt.time.fromisoformat(end.strip())
    except ValueError:
        raise TrafficError(f"--hours {text!r}: expected HH:MM-HH:MM, e.g. 06:00-09:30") from None


def command(args: argparse.Namespace) -> int:
    """``lubtwin traffic``."""
    try:
        line = LineModel(load_line(args.config))
        defaults = TrafficSettings()
        settings = TrafficSettings(
            departure_jitter_s=defaults.departure_jitter_s if args.departure_jitter is None
            else args.departure_jitter,
            run_time_spread=defaults.run_time_spread,
            measured_speed_share=defaults.measured_speed_share if args.measured_share is None
            else args.measured_share,
        )
        if not 0.0 <= settings.measured_speed_share <= 1.0:
            raise TrafficError(f"--measured-share must be within 0..1, got {args.measured_share}")
        if not 0.0 <= settings.departure_jitter_s <= 3600.0:
            raise TrafficError(f"--departure-jitter must be within 0..3600 s, got {args.departure_jitter}")
        day = generate_day(line, args.date, seed=args.seed, state=start_state(line, args.state),
                           hours=parse_hours(args.hours), settings=settings)
        path = write_traffic_day(day, args.out)
    except (TrafficError, McapLogError, OSError) as exc:
        return fail("traffic", exc)
    print(f"lubtwin traffic: line {line.id}, {args.date} (seed {args.seed}) -> {path} "
          f"({path.stat().st_size / 1024:.0f} KiB)")
    for text in describe(day):
        print(f"  {text}")
    return 0
