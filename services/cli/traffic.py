"""``lubtwin traffic``, ``lubtwin record`` and ``lubtwin replay``: traffic days on the command line.

- ``traffic``: generate a service day of passages and dispenses into a day file
  (``services.tools.traffic_day``);
- ``record``: record a line's bus traffic into day files (``services.tools.recorder``);
- ``replay``: replay a day file onto the bus, or ``--offline`` into a fresh twin with the
  end state, per-curve summary and figures written out (``services.tools.replay``).

Errors a user can fix are printed as one line (exit code 2). ``replay`` exits with 1 when it
sends nothing because the twin already holds every event of the file.
"""

import argparse
import datetime as dt
import os
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh
from pydantic import ValidationError

from schemas.loading import load_line
from services.cli.zenoh_options import add_zenoh_arguments, zenoh_settings
from services.core.handler import HandlerSettings
from services.daemon.settings import DaemonSettings
from services.log.day_log import DayLog, McapLogError
from services.tools.bus_replay import replay_to_bus
from services.tools.recorder import Recorder, RecorderError
from services.tools.replay.day import (
    ReplayError,
    Selection,
    file_line,
    open_day,
    parse_time,
    replay_config,
    service_day_of,
)
from services.tools.replay.offline import DayRun, replay_offline
from services.tools.replay.outputs import day_totals, write_offline_outputs
from services.tools.replay.overrides import load_overrides
from services.tools.traffic_day import (
    TrafficError,
    TrafficSettings,
    describe,
    generate_day,
    start_state,
    write_traffic_day,
)
from twin.line_model import LineModel

EXIT_ERROR = 2
EXIT_NOTHING_SENT = 1
PROGRESS_MIN = 50
"""Runs with fewer inputs show no progress bar."""


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``traffic``, ``record`` and ``replay``."""
    _add_traffic(subparsers)
    _add_record(subparsers)
    _add_replay(subparsers)


def _progress(day: DayLog, selection: Selection, desc: str) -> Any:
    """A tqdm bar on stderr for a long replay at a terminal, else None."""
    if not sys.stderr.isatty():
        return None
    total = sum(1 for _ in selection.select(day.inputs(), file_line(day)))
    if total < PROGRESS_MIN:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="event", file=sys.stderr, desc=desc)


def _fail(command: str, exc: Exception) -> int:
    print(f"lubtwin {command}: error: {exc}", file=sys.stderr)
    return EXIT_ERROR


# ----- traffic -----------------------------------------------------------------------------
def _add_traffic(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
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
    parser.set_defaults(handler=traffic_command)


def _hours(text: str | None) -> tuple[dt.time, dt.time] | None:
    if text is None:
        return None
    try:
        start, end = text.split("-")
        return dt.time.fromisoformat(start.strip()), dt.time.fromisoformat(end.strip())
    except ValueError:
        raise TrafficError(f"--hours {text!r}: expected HH:MM-HH:MM, e.g. 06:00-09:30") from None


def traffic_command(args: argparse.Namespace) -> int:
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
                           hours=_hours(args.hours), settings=settings)
        path = write_traffic_day(day, args.out)
    except (TrafficError, McapLogError, OSError) as exc:
        return _fail("traffic", exc)
    print(f"lubtwin traffic: line {line.id}, {args.date} (seed {args.seed}) -> {path} "
          f"({path.stat().st_size / 1024:.0f} KiB)")
    for text in describe(day):
        print(f"  {text}")
    return 0


# ----- record ------------------------------------------------------------------------------
def _add_record(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    parser = subparsers.add_parser(
        "record",
        help="record a line's bus traffic into MCAP day files (the daemon log's format)",
        description="Subscribe to a line's topics and write them into MCAP day files, "
        "rotating by service day in event time (or size), each starting with the line config "
        "and the twin's state where a twin answers. Runs until SIGINT/SIGTERM.",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="directory of the day files (<DIR>/<line>/<line>-<day>.mcap)")
    parser.add_argument("--keys", action="append", default=[], metavar="EXPR",
                        help="key expression to record, below lubtwin/<line>/ (repeatable; "
                        "default lubtwin/<line>/events/*; lubtwin/<line>/** takes outputs too)")
    parser.add_argument("--config", default="demo", metavar="LINE",
                        help="the line config the files carry (default demo)")
    parser.add_argument("--line", default=None, metavar="NAME",
                        help="the line namespace to record (default the config's id)")
    parser.add_argument("--max-size", type=float, default=None, metavar="MB",
                        help="also start a new part when a file has grown past this size")
    parser.add_argument("--snapshot-timeout", type=float, default=2.0, metavar="S",
                        help="how long to wait for the twin's state for a new file (default 2)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after this many seconds (default: at SIGINT/SIGTERM)")
    add_zenoh_arguments(parser)
    parser.set_defaults(handler=record_command)


def record_command(args: argparse.Namespace) -> int:
    """``lubtwin record``: until SIGINT/SIGTERM or ``--duration``."""
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    config = load_line(args.config)
    try:
        conf = zenoh_settings(args).zenoh_config()
        with zenoh.open(conf) as session:
            recorder = Recorder(
                session, config, args.out, line=args.line, keys=args.keys or None,
                max_bytes=None if args.max_size is None else int(args.max_size * 1024 * 1024),
                snapshot_timeout_s=args.snapshot_timeout,
            ).start()
            print(f"lubtwin record: recording {', '.join(recorder.keys)} into "
                  f"{args.out / recorder.name}/", flush=True)
            deadline = None if args.duration is None else time.monotonic() + args.duration
            while not stop.wait(0.2):
                if deadline is not None and time.monotonic() >= deadline:
                    break
            stats = recorder.stop()
    except (RecorderError, McapLogError, OSError, ValueError) as exc:
        return _fail("record", exc)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    inputs = ", ".join(f"{n} {k}" for k, n in sorted(stats.inputs.items())) or "no inputs"
    print(f"lubtwin record: stopped; {inputs}, {stats.outputs} outputs, {stats.dropped} dropped, "
          f"{len(stats.files)} file(s) ({stats.snapshots} starting from the twin's state)")
    for path in stats.files:
        print(f"  {path}")
    return 0


# ----- replay ------------------------------------------------------------------------------
def _add_replay(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    parser = subparsers.add_parser(
        "replay",
        help="replay a day file onto the bus, or --offline into a fresh twin",
        description="Replay a recorded or generated day file. Onto the bus: its events with "
        "their recorded spacing scaled by --speed (or --asap, as fast as the twin acks), "
        "optionally under another line name (--as-line) so the replay never meets the live "
        "twin. --offline: through a fresh twin started from the file's start state, writing "
        "the end state, per-curve summary and figures to --out; --override FILE answers what "
        "the day would have looked like with other lubricator settings.",
    )
    parser.add_argument("file", type=Path, metavar="FILE", help="day file (.mcap)")
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=None, metavar="X",
                      help="recorded spacing divided by X (default 1: original timing)")
    pace.add_argument("--asap", action="store_true",
                      help="as fast as the twin keeps up (bounded unacked events in flight)")
    parser.add_argument("--topics", nargs="+", default=[], metavar="KEY",
                        help="only these topics (key expressions, relative to lubtwin/<line>/, "
                        "e.g. events/passage)")
    parser.add_argument("--start", default=None, metavar="T",
                        help="from this event time: HH:MM[:SS] on the file's day, ISO, or ns")
    parser.add_argument("--end", default=None, metavar="T", help="up to this event time (excluded)")
    parser.add_argument("--as-line", default=None, metavar="NAME",
                        help="replay under this line name (lubtwin/NAME/...)")
    parser.add_argument("--offline", action="store_true", help="replay into a fresh twin, no bus")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="--offline: where to write state.npz, summary.json and figures")
    parser.add_argument("--config", default=None, metavar="LINE",
                        help="--offline: run on this line config instead of the file's")
    parser.add_argument("--override", type=Path, default=None, metavar="FILE",
                        help="--offline: YAML of lubricator settings replacing the recorded dosing")
    parser.add_argument("--no-figures", action="store_true", help="--offline: write no figures")
    parser.add_argument("--reorder-window", type=float, default=None, metavar="S",
                        help="--offline: the handler's reorder window (s), as the daemon's")
    parser.add_argument("--dispense-wait", type=float, default=None, metavar="S",
                        help="--offline: how long a dispense waits for its train (s), as the daemon's")
    parser.add_argument("--max-in-flight", type=int, default=64, metavar="N",
                        help="events sent and not yet acknowledged, at most (default 64)")
    parser.add_argument("--no-acks", action="store_true",
                        help="publish on timing alone, without a twin to acknowledge")
    parser.add_argument("--force", action="store_true",
                        help="send even when the twin already holds every event")
    add_zenoh_arguments(parser)
    parser.set_defaults(handler=replay_command)


def _selection(args: argparse.Namespace, day_file: DayLog) -> Selection:
    config = day_file.config()
    service_day = service_day_of(day_file, config)
    zone = config.traffic.zone
    start = None if args.start is None else parse_time(args.start, service_day, zone)
    end = None if args.end is None else parse_time(args.end, service_day, zone)
    if start is not None and end is not None and not start < end:
        raise ReplayError(f"--start {args.start} must be before --end {args.end}")
    return Selection(tuple(args.topics), start, end)


def replay_command(args: argparse.Namespace) -> int:
    """``lubtwin replay``."""
    try:
        day = open_day(args.file)
        selection = _selection(args, day)
        if args.offline:
            return _replay_offline(args, day, selection)
        for option in ("out", "config", "override"):
            if getattr(args, option) is not None:
                raise ReplayError(f"--{option} applies to --offline replays")
        return _replay_bus(args, day, selection)
    except (ReplayError, McapLogError, OSError) as exc:
        return _fail("replay", exc)


def _replay_offline(args: argparse.Namespace, day: DayLog, selection: Selection) -> int:
    if args.out is None:
        raise ReplayError("--offline needs --out DIR for the end state, summary and figures")
    if args.speed is not None or args.asap:
        raise ReplayError("--speed and --asap apply to replays onto the bus, not --offline")
    config = replay_config(day, None if args.config is None else load_line(args.config), args.as_line)
    line = LineModel(config)
    overrides = None if args.override is None else load_overrides(args.override, line)
    settings = _handler_settings(args)
    bar = _progress(day, selection, "replay")
    try:
        run = replay_offline(day, line=line, overrides=overrides, selection=selection,
                             handler_settings=settings,
                             progress=None if bar is None else (lambda: bar.update(1)))
    finally:
        if bar is not None:
            bar.close()
    baseline = None
    if overrides:
        baseline = replay_offline(day, line=line, selection=selection, handler_settings=settings)
    files = write_offline_outputs(run, args.out, baseline=baseline, figures=not args.no_figures)
    print(_offline_report(run, baseline, args.out, files))
    return 0


def _handler_settings(args: argparse.Namespace) -> HandlerSettings:
    defaults = DaemonSettings.model_fields
    changes = {
        "reorder_window_s": args.reorder_window, "dispense_wait_s": args.dispense_wait,
    }
    values = {}
    for name, value in changes.items():
        field = defaults[name]
        if value is None:
            values[name] = field.default
            continue
        try:  # the bounds the daemon's settings have
            DaemonSettings.model_validate({name: value})
        except ValidationError as exc:
            option = "--" + name.removesuffix("_s").replace("_", "-")
            raise ReplayError(f"{option} {value}: {exc.errors()[0]['msg']}") from None
        values[name] = value
    return HandlerSettings(**values)


def _offline_report(run: DayRun, baseline: DayRun | None, out_dir: Path, files: list[Path]) -> str:
    kinds = ", ".join(f"{n} {k}" for k, n in sorted(run.inputs.items()))
    pace = f", {run.span_s / run.elapsed_s:,.0f}x real time" if run.elapsed_s > 0 else ""
    counters = run.handler.counters
    lines = [
        f"lubtwin replay --offline: {run.path} on line {run.line.id}, from "
        + ("an empty twin (the file holds no state)" if run.start_seq is None
           else "the file's start state (an empty twin)" if run.start_seq == 0
           else f"the file's start state (seq {run.start_seq})"),
        f"  fed {run.fed} inputs ({kinds}) in {run.elapsed_s:.2f} s (event time "
        f"{run.span_s:,.0f} s{pace}); {counters.accepted} accepted, {counters.rejected} "
        f"rejected, {counters.duplicates} duplicates; end state seq {run.handler.seq}",
    ]
    totals = day_totals(run)
    lines.append(f"  grease {totals['grease_g']:.1f} g in {totals['shots']} shots, consumed "
                 f"{totals['consumed_g']:.1f} g, on the rails {totals['on_rail_g']:.1f} g, "
                 f"lubricated {totals['lubricated_length_m']:.0f} m, friction energy saved "
                 f"{totals['energy_saving_j'] / 1e6:.1f} MJ")
    if baseline is not None:
        recorded = day_totals(baseline)
        lines.append(
            f"  override of {len(run.overrides)} lubricator(s): {run.replaced_dispenses} recorded "
            f"dispenses replaced by {run.generated_dispenses}; recorded dosing: grease "
            f"{recorded['grease_g']:.1f} g, lubricated {recorded['lubricated_length_m']:.0f} m, "
            f"saved {recorded['energy_saving_j'] / 1e6:.1f} MJ"
        )
    lines.append(f"  outputs in {out_dir}/: " + ", ".join(f.name for f in files))
    return "\n".join(lines)


def _replay_bus(args: argparse.Namespace, day: DayLog, selection: Selection) -> int:
    if args.max_in_flight < 1:
        raise ReplayError(f"--max-in-flight must be at least 1, got {args.max_in_flight}")
    speed = None if args.asap else (1.0 if args.speed is None else args.speed)
    target = args.as_line or day.config().id
    print(f"lubtwin replay: {args.file} -> lubtwin/{target}/ ("
          + ("as fast as the twin acks" if speed is None else f"speed {speed:g}") + ")", flush=True)
    with zenoh.open(zenoh_settings(args).zenoh_config()) as session:
        bar = _progress(day, selection, "replay")
        try:
            report = replay_to_bus(
                day, session, as_line=args.as_line, speed=speed, selection=selection,
                max_in_flight=args.max_in_flight, wait_for_acks=not args.no_acks,
                force=args.force, command_key=os.environ.get("LUBTWIN_COMMAND_KEY"),
                progress=None if bar is None else (lambda: bar.update(1)),
            )
        finally:
            if bar is not None:
                bar.close()
    for text in report.lines():
        print(f"lubtwin replay: {text}")
    if report.not_sent:
        print("lubtwin replay: to replay beside it, start a daemon under another name from the "
              f"file's start state (lubtwin daemon --config {day.config().id} --as-line "
              f"{target}-replay --from-mcap {args.file} --state-dir <empty dir>) and replay with "
              f"--as-line {target}-replay; or give --force", file=sys.stderr)
        return EXIT_NOTHING_SENT
    return 0

