"""``lubtwin measurements import``: a field campaign (CSV or parquet) into the twin.

``--check`` validates the file only (and, with ``--line``/``--config``, each row against
the line); ``--publish`` sends every reading to the running twin and waits for its answer
(``services.tools.measurements_publish``); ``--journal STATE_DIR`` appends them to a
stopped daemon's journal (``services.tools.measurements_journal``). Exit 0: every reading
valid (``--check``) or applied or held already; 1: some readings were rejected or not
answered (each listed with the twin's reason); 2: a bad file or argument, or no twin.
"""

import argparse
import datetime as dt
import sys
from collections import Counter
from pathlib import Path

import zenoh

from schemas.loading import ConfigError, load_line
from services.bus.keys import KeyChunkError, check_chunk
from services.cli.exits import EXIT_NOT_ALL_ACCEPTED, fail
from services.cli.zenoh_options import add_zenoh_arguments, joined_settings
from services.core.handler import HandlerSettings
from services.tools.measurements_file import (
    MAX_ROWS,
    FileReading,
    MeasurementFileError,
    read_measurement_rows,
)
from services.tools.measurements_journal import JournalImportError, journal_readings, journal_target
from services.tools.measurements_publish import PublishError, PublishReport, publish_readings
from twin.line_model import LineModel

COMMAND = "measurements import"


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``measurements`` and its action ``import``."""
    parser = subparsers.add_parser(
        "measurements",
        help="feed field readings (a tribometer campaign, inspections) to the twin",
        description="Field measurements: friction readings, inspections and on-board energy "
        "readings of schemas.measurements, one per row of a CSV or parquet file (README "
        "'Feeding a tribometer campaign' lists the columns).",
    )
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    imp = actions.add_parser(
        "import",
        help="check a campaign file, publish it to the twin, or journal it",
        description="Read FILE (.csv or .parquet; time ISO 8601 with its UTC offset; at most "
        f"{MAX_ROWS} rows), then --check it, --publish it to lubtwin/<line>/events/measurement "
        "and wait for the twin's acks (applied, duplicate, rejected with the reason) and the "
        "residuals, or append it to a stopped daemon's --journal STATE_DIR. A re-import of the "
        "same file is answered as duplicates (the ids are derived from the rows).",
    )
    imp.add_argument("file", type=Path, metavar="FILE", help="the campaign (.csv or .parquet)")
    imp.add_argument("--line", default=None, metavar="L",
                     help="the line id on the bus (--publish: required; --journal: default the "
                     "one line of the state directory)")
    imp.add_argument("--config", default=None, metavar="LINE",
                     help="line config (bundled name or YAML) to check the rows against "
                     "(default: the config named --line, if there is one; --journal: the "
                     "config stored with the state)")
    mode = imp.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true", help="validate the file only, send nothing")
    mode.add_argument("--publish", action="store_true",
                      help="send the readings to the running twin and wait for its answers")
    mode.add_argument("--journal", type=Path, default=None, metavar="STATE_DIR",
                      help="append the readings to a stopped daemon's journal (the daemon "
                      "applies them when it starts)")
    imp.add_argument("--max-in-flight", type=int, default=32, metavar="N",
                     help="--publish: readings sent and not yet answered, at most (default 32)")
    imp.add_argument("--answer-timeout", type=float, default=30.0, metavar="S",
                     help="--publish: silence after which unanswered readings are sent again "
                     "(default 30 s; twice, then they are reported unanswered)")
    imp.add_argument("--daemon-wait-s", type=float, default=60.0, metavar="S",
                     help="--publish: how long to wait for a twin that went away (default 60)")
    imp.add_argument("--reorder-window", type=float, default=None, metavar="S",
                     help="--publish: the daemon's reorder window, if not the default "
                     f"{HandlerSettings().reorder_window_s:g} s: readings older than it behind "
                     "the twin's newest event are predicted from its newest state (warned)")
    imp.add_argument("--residual-wait", type=float, default=2.0, metavar="S",
                     help="--publish: how long to wait for the residuals after the acks "
                     "(default 2 s)")
    add_zenoh_arguments(imp)
    imp.set_defaults(run=command)


def _line_model(args: argparse.Namespace) -> LineModel | None:
    """The line config the rows are checked against, None when none is named or found."""
    name = args.config or args.line
    if name is None:
        return None
    try:
        config = load_line(name)
    except ConfigError:
        if args.config is not None:
            raise
        return None  # --line names a line on the bus that has no bundled config
    if args.line is not None:
        config = config.model_copy(update={"id": args.line})
    return LineModel(config)


def command(args: argparse.Namespace) -> int:
    """``lubtwin measurements import``."""
    try:
        _check_options(args)
        if args.journal is not None:
            return _journal(args)
        line = _line_model(args)
        readings = read_measurement_rows(args.file, line=line)
        if args.check:
            print(_check_report(args.file, readings, line))
            return 0
        if args.line is None:
            raise PublishError("--publish needs --line L: the line whose twin takes the readings")
        conf = joined_settings(args, COMMAND).zenoh_config()
        with zenoh.open(conf) as session:
            report = publish_readings(
                session, args.line, readings, max_in_flight=args.max_in_flight,
                answer_timeout_s=args.answer_timeout, daemon_wait_s=args.daemon_wait_s,
                residual_wait_s=args.residual_wait,
                reorder_window_s=(HandlerSettings().reorder_window_s if args.reorder_window is None
                                  else args.reorder_window),
                notify=lambda text: print(f"lubtwin {COMMAND}: {text}", file=sys.stderr, flush=True),
            )
        return _print(report)
    except (MeasurementFileError, PublishError, JournalImportError, KeyChunkError, OSError) as exc:
        return fail(COMMAND, exc)


def _check_options(args: argparse.Namespace) -> None:
    """Refuse a line id that cannot be a bus key chunk and out-of-range numbers, before any I/O."""
    if args.line is not None:
        check_chunk(args.line, "line id (--line)")
    if args.max_in_flight < 1:
        raise PublishError(f"--max-in-flight must be at least 1, got {args.max_in_flight}")
    for option, value in (("--answer-timeout", args.answer_timeout), ("--daemon-wait-s", args.daemon_wait_s),
                          ("--residual-wait", args.residual_wait), ("--reorder-window", args.reorder_window)):
        if value is not None and not 0 <= value <= 86_400:
            raise PublishError(f"{option} must be seconds from 0 to 86400, got {value:g}")


def _journal(args: argparse.Namespace) -> int:
    target = journal_target(args.journal, args.line)
    config = target.config if args.config is None else load_line(args.config)
    line = LineModel(config.model_copy(update={"id": target.line}))
    readings = read_measurement_rows(args.file, line=line)
    report = journal_readings(target, readings)
    code = _print(report)
    print(f"lubtwin {COMMAND}: the daemon applies them when it starts on {args.journal}; the "
          "day's MCAP log does not hold them (replaying that day file goes without them)")
    return code


def _check_report(path: Path, readings: list[FileReading], line: LineModel | None) -> str:
    kinds = Counter(r.event.kind for r in readings)
    what = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items()))
    times = [r.event.time_ns for r in readings]
    against = f"checked against line {line.id}" if line is not None else (
        "not checked against a line (give --line or --config)")
    return (f"lubtwin {COMMAND}: {path}: {len(readings)} readings ({what}), rows "
            f"{readings[0].row}-{readings[-1].row}, event time {_utc(min(times))} to "
            f"{_utc(max(times))}; "
            f"{against}; nothing sent (--check)")


def _utc(time_ns: int) -> str:
    seconds, nanos = divmod(time_ns, 1_000_000_000)
    stamp = dt.datetime.fromtimestamp(seconds, dt.UTC).strftime("%Y-%m-%dT%H:%M:%S")
    return f"{stamp}{'' if nanos == 0 else f'.{nanos:09d}'.rstrip('0')}Z"


def _print(report: PublishReport) -> int:
    for text in report.lines():
        print(f"lubtwin {COMMAND}: {text}")
    return 0 if report.complete else EXIT_NOT_ALL_ACCEPTED
