"""``lubtwin record``: a line's bus traffic into MCAP day files (``services.tools.recorder``).

Runs until SIGINT/SIGTERM or ``--duration``; warns on stderr when no Zenoh peer or router is
reached within ``PEER_WAIT_S`` and keeps recording.
"""

import argparse
import sys
import time
from pathlib import Path

import zenoh

from schemas.loading import load_line
from services.cli.exits import fail
from services.cli.signals import stop_on_signals
from services.cli.zenoh_options import add_zenoh_arguments, joined_settings
from services.log.errors import McapLogError
from services.tools.recorder import Recorder, RecorderError
from twin.ensemble import with_members

PEER_WAIT_S = 3.0
"""How long ``record`` waits for a Zenoh peer or router before it warns (s)."""


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``record``."""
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
                        "default the line's traffic: events/*, acks, errors, summary, "
                        "friction/**, lubricant/**, device/**)")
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
    parser.set_defaults(run=command)


def command(args: argparse.Namespace) -> int:
    """``lubtwin record``: until SIGINT/SIGTERM or ``--duration``."""
    # the config as a daemon runs it by default (its ensemble; a config's own value wins), so
    # the day file replays offline as the live twin ran (twin.ensemble.with_members)
    config = with_members(load_line(args.config), None)
    try:
        conf = joined_settings(args, "record").zenoh_config()
        with stop_on_signals() as stop, zenoh.open(conf) as session:
            recorder = Recorder(
                session, config, args.out, line=args.line, keys=args.keys or None,
                max_bytes=None if args.max_size is None else int(args.max_size * 1024 * 1024),
                snapshot_timeout_s=args.snapshot_timeout,
            ).start()
            print(f"lubtwin record: recording {', '.join(recorder.keys)} into "
                  f"{args.out / recorder.name}/", flush=True)
            started = time.monotonic()
            deadline = None if args.duration is None else started + args.duration
            peers = "waiting"  # -> "warned" (none after PEER_WAIT_S) -> "reached"
            while not stop.wait(0.2):
                now = time.monotonic()
                if peers != "reached" and recorder.reached():
                    if peers == "warned":
                        print("lubtwin record: reached a Zenoh peer or router; recording",
                              file=sys.stderr, flush=True)
                    peers = "reached"
                elif peers == "waiting" and now - started >= PEER_WAIT_S:
                    endpoints = ", ".join(args.connect) if args.connect else "none given"
                    print(f"lubtwin record: warning: no Zenoh peer or router reached after "
                          f"{PEER_WAIT_S:.0f} s (--connect: {endpoints}): nothing arrives to "
                          "record until one is; still trying", file=sys.stderr, flush=True)
                    peers = "warned"
                if deadline is not None and now >= deadline:
                    break
            stats = recorder.stop()
    except (RecorderError, McapLogError, OSError, ValueError) as exc:
        return fail("record", exc)
    inputs = ", ".join(f"{n} {k}" for k, n in sorted(stats.inputs.items())) or "no inputs"
    print(f"lubtwin record: stopped; {inputs}, {stats.outputs} outputs, {stats.dropped} dropped, "
          f"{len(stats.files)} file(s) ({stats.snapshots} starting from the twin's state)")
    for path in stats.files:
        print(f"  {path}")
    return 0
