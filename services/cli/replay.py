"""``lubtwin replay``: a day file onto the bus, or ``--offline`` into a fresh twin.

Onto the bus (``services.tools.replay.bus``): the file's events with their recorded spacing,
or as fast as the twin acks. Offline (``services.tools.replay``): the end state, per-curve
summary and figures written out. Exits with 1 when it sends nothing because the twin
already holds every event of the file.
"""

import argparse
import sys
from contextlib import AbstractContextManager
from pathlib import Path

import zenoh
from pydantic import ValidationError

from schemas.loading import load_line
from services.bus.keys import LineKeys
from services.cli.event_time import event_time_settings
from services.cli.exits import EXIT_NOTHING_SENT, fail
from services.cli.network import replay_network
from services.cli.progress import Step, progress_bar
from services.cli.zenoh_options import add_zenoh_arguments, joined_settings
from services.log.errors import McapLogError
from services.log.reader import DayLog
from services.tools.replay.bus import DAEMON_WAIT_S, replay_to_bus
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
from services.tools.replay.settings import BusReplaySettings
from twin.line_model import LineModel

PROGRESS_MIN = 50
"""Replays of fewer inputs show no progress bar."""


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``replay``."""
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
    parser.add_argument("file", type=Path, metavar="FILE",
                        help="day file (.mcap); with --offline also a directory of day files, "
                        "one per line (a network day), replayed on --jobs processes")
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
    parser.add_argument("--jobs", type=int, default=None, metavar="N",
                        help="--offline of a directory: worker processes (default: every core)")
    parser.add_argument(
        "--accept-old-model", action="store_true",
        help="--offline: run a start state written by an older model version on under this "
        "one (refused otherwise; the file's events are taken by any model)",
    )
    parser.add_argument("--reorder-window", type=float, default=None, metavar="S",
                        help="--offline: the handler's reorder window (s), as the daemon's")
    parser.add_argument("--dispense-wait", type=float, default=None, metavar="S",
                        help="--offline: how long a dispense waits for its train (s), as the daemon's")
    parser.add_argument("--max-in-flight", type=int, default=64, metavar="N",
                        help="events sent and not yet acknowledged, at most (default 64)")
    parser.add_argument("--no-acks", action="store_true",
                        help="publish on timing alone, without a twin to acknowledge")
    parser.add_argument(
        "--send-commands", action="store_true",
        help="also send the file's recorded lubricator commands, signed with the key in "
        "LUBTWIN_COMMAND_KEY (id LUBTWIN_COMMAND_KEY_ID, default 'default'), to the target "
        "line's own command key; without it, commands are not sent",
    )
    parser.add_argument(
        "--command-key-id", default=None, metavar="KID",
        help="with --send-commands: the key id the commands are signed under (default "
        "'default'; LUBTWIN_COMMAND_KEY_ID)",
    )
    parser.add_argument("--force", action="store_true",
                        help="send even when the twin already holds every event")
    parser.add_argument(
        "--daemon-wait-s", type=float, default=None, metavar="S",
        help="if the twin goes away mid-replay, wait this long in all for it to come back, "
        f"then re-send what it did not acknowledge (default {DAEMON_WAIT_S:g}; "
        "LUBTWIN_REPLAY_DAEMON_WAIT_S; 0: give up at once)",
    )
    add_zenoh_arguments(parser)
    parser.set_defaults(run=command)


def _progress(day: DayLog, selection: Selection) -> AbstractContextManager[Step | None]:
    """The progress bar of a replay of the selected inputs (``services.cli.progress``)."""
    return progress_bar(
        lambda: sum(1 for _ in selection.select(day.inputs(), file_line(day))),
        unit="event", desc="replay", minimum=PROGRESS_MIN,
    )


def _selection(args: argparse.Namespace, day_file: DayLog) -> Selection:
    config = day_file.config()
    service_day = service_day_of(day_file, config)
    zone = config.traffic.zone
    start = None if args.start is None else parse_time(args.start, service_day, zone)
    end = None if args.end is None else parse_time(args.end, service_day, zone)
    if start is not None and end is not None and not start < end:
        raise ReplayError(f"--start {args.start} must be before --end {args.end}")
    return Selection(tuple(args.topics), start, end)


def command(args: argparse.Namespace) -> int:
    """``lubtwin replay``."""
    if args.offline and args.file.is_dir():
        return replay_network(args)  # a network day: services.cli.network
    if args.jobs is not None:
        return fail("replay", "--jobs applies to --offline replays of a directory of day files")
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
        return fail("replay", exc)


def _replay_offline(args: argparse.Namespace, day: DayLog, selection: Selection) -> int:
    if args.out is None:
        raise ReplayError("--offline needs --out DIR for the end state, summary and figures")
    if args.speed is not None or args.asap:
        raise ReplayError("--speed and --asap apply to replays onto the bus, not --offline")
    config = replay_config(day, None if args.config is None else load_line(args.config), args.as_line)
    line = LineModel(config)
    overrides = None if args.override is None else load_overrides(args.override, line)
    try:
        settings = event_time_settings(args)
    except ValueError as exc:
        raise ReplayError(str(exc)) from None
    with _progress(day, selection) as step:
        run = replay_offline(day, line=line, overrides=overrides, selection=selection,
                             handler_settings=settings, progress=step,
                             accept_old_model=args.accept_old_model)
    baseline = None
    if overrides:
        baseline = replay_offline(day, line=line, selection=selection, handler_settings=settings,
                                  accept_old_model=args.accept_old_model)
    files = write_offline_outputs(run, args.out, baseline=baseline, figures=not args.no_figures)
    print(_offline_report(run, baseline, args.out, files))
    return 0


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
    lines.append(f"  gauge face: grease {totals['grease_g']:.1f} g in {totals['shots']} shots, "
                 f"consumed {totals['consumed_g']:.1f} g, on the rails {totals['on_rail_g']:.1f} g, "
                 f"lubricated {totals['lubricated_length_m']:.0f} m, friction energy saved "
                 f"{totals['energy_saving_j'] / 1e6:.1f} MJ")
    tor = totals["tor_balance"]
    lines.append(f"  top of rail: product {totals['tor_grease_g']:.1f} g in "
                 f"{totals['tor_shots']} shots, consumed {tor['consumed_g']:.1f} g, on the rails "
                 f"{totals['tor_on_rail_g']:.1f} g, on wheels {tor['on_wheels_g']:.1f} g")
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
    try:
        changes: dict[str, object] = {}
        if args.daemon_wait_s is not None:
            changes["daemon_wait_s"] = args.daemon_wait_s
        if args.command_key_id is not None:
            changes["command_key_id"] = args.command_key_id
        base = BusReplaySettings()
        settings = BusReplaySettings.model_validate({**base.model_dump(), **changes})
    except ValidationError as exc:  # out of bounds, from the option or the environment
        problem = exc.errors()[0]
        where = str(problem["loc"][0]) if problem["loc"] else ""
        if where in ("command_key_id", "LUBTWIN_COMMAND_KEY_ID"):
            raise ReplayError(
                f"--command-key-id (LUBTWIN_COMMAND_KEY_ID) {problem['input']!r}: expected "
                "1-64 of A-Z a-z 0-9 _ . -"
            ) from None
        if where in ("command_key", "LUBTWIN_COMMAND_KEY"):
            raise ReplayError(f"LUBTWIN_COMMAND_KEY: {problem['msg']}") from None
        raise ReplayError(
            f"--daemon-wait-s (LUBTWIN_REPLAY_DAEMON_WAIT_S) {problem['input']!r}: "
            f"{problem['msg'].lower()}; expected seconds from 0 to 86400"
        ) from None
    print(f"lubtwin replay: {args.file} -> {LineKeys(target).prefix} ("
          + ("as fast as the twin acks" if speed is None else f"speed {speed:g}") + ")", flush=True)
    conf = joined_settings(args, "replay").zenoh_config()
    with zenoh.open(conf) as session, _progress(day, selection) as step:
        report = replay_to_bus(
            day, session, as_line=args.as_line, speed=speed, selection=selection,
            max_in_flight=args.max_in_flight, wait_for_acks=not args.no_acks,
            force=args.force, send_commands=args.send_commands,
            command_key=settings.command_key, command_key_id=settings.command_key_id,
            progress=step, daemon_wait_s=settings.daemon_wait_s,
            notify=lambda text: print(f"lubtwin replay: {text}", file=sys.stderr, flush=True),
        )
    for text in report.lines():
        print(f"lubtwin replay: {text}")
    if report.not_sent:
        print("lubtwin replay: to replay beside it, start a daemon under another name from the "
              f"file's start state (lubtwin daemon --config {day.config().id} --as-line "
              f"{target}-replay --from-mcap {args.file} --state-dir <empty dir>) and replay with "
              f"--as-line {target}-replay; or give --force", file=sys.stderr)
        return EXIT_NOTHING_SENT
    return 0
