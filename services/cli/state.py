"""``lubtwin state``: inspect, verify, export (backup) and import (restore) a state directory.

The work is ``services.daemon.state_dir``'s; this module parses, prints and sets exit codes:
0 fine, 1 ``verify`` found something wrong (each problem printed), 2 could not run.
"""

import argparse
import json
from pathlib import Path

from services.cli.event_time import event_time_settings
from services.cli.exits import fail
from services.daemon.state_dir import (
    StateDirError,
    export_state,
    import_state,
    inspect_state,
    verify_state,
)
from twin.model_version import MODEL_VERSION


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``state`` and its subcommands."""
    parser = subparsers.add_parser(
        "state",
        help="inspect, verify, back up and restore a daemon's state directory",
        description="Work on a --state-dir: safe beside a running daemon (read-only, or a "
        "consistent copy with SQLite's backup API), except import, which needs an empty one.",
    )
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    inspect = actions.add_parser("inspect", help="lines, journal range and size, snapshots, day logs")
    inspect.add_argument("state_dir", type=Path, metavar="DIR", help="the daemon's --state-dir")
    inspect.add_argument("--log-dir", type=Path, default=None, help="MCAP logs (default DIR/mcap)")
    inspect.add_argument("--json", action="store_true", help="print JSON")
    inspect.set_defaults(run=_inspect)
    verify = actions.add_parser(
        "verify",
        help="every snapshot restores, the journal has no gap, snapshots plus tails agree",
        description="Exit 1 and name each problem if the state is not usable. Replays with the "
        "daemon's event-time settings (LUBTWIN_REORDER_WINDOW_S, ... or the options).",
    )
    verify.add_argument("state_dir", type=Path, metavar="DIR", help="the daemon's --state-dir")
    verify.add_argument(
        "--reorder-window", type=float, default=None, metavar="S",
        help="the daemon's reorder window, if not the default 120 s",
    )
    verify.add_argument(
        "--dispense-wait", type=float, default=None, metavar="S",
        help="the daemon's dispense wait, if not the default (the line's own: 1800 s or "
        "twice its longest nominal run time)",
    )
    verify.add_argument(
        "--dedupe-horizon", type=float, default=None, metavar="S",
        help="the daemon's dedupe horizon, if not the default 7 days",
    )
    verify.set_defaults(run=_verify)
    export = actions.add_parser("export", help="a consistent backup (.tar.gz), daemon running or not")
    export.add_argument("state_dir", type=Path, metavar="DIR", help="the daemon's --state-dir")
    export.add_argument(
        "--out", type=Path, required=True, metavar="FILE", help="the backup to write (.tar.gz)",
    )
    export.add_argument("--log-dir", type=Path, default=None, help="MCAP logs (default DIR/mcap)")
    export.set_defaults(run=_export)
    restore = actions.add_parser("import", help="restore an export into an empty --state-dir")
    restore.add_argument("archive", type=Path, metavar="FILE", help="a `state export` backup")
    restore.add_argument(
        "--state-dir", type=Path, required=True, metavar="DIR",
        help="the empty (or new) state directory to restore into",
    )
    restore.set_defaults(run=_import)


def _inspect(args: argparse.Namespace) -> int:
    try:
        info = inspect_state(args.state_dir, args.log_dir)
    except (StateDirError, OSError) as exc:
        return fail("state inspect", exc)
    if args.json:
        print(json.dumps(info.to_json(), indent=1))
        return 0
    print(f"{info.state_dir}: journal {info.journal_bytes / 1e6:.2f} MB")
    for line in info.lines:
        print(f"line {line.line} (geometry {line.geometry_hash[:12]})")
        print(f"  journal: {line.journal_entries} entries, pos {line.journal_first_pos}"
              f"..{line.journal_last_pos}")
        for snap in line.snapshots:
            model = snap["model"]
            note = "" if model == MODEL_VERSION else (
                f" (this twin runs model {MODEL_VERSION}: the daemon refuses it without "
                "--accept-old-model)" if model is not None else " (not a lubtwin state)")
            print(f"  snapshot at pos {snap['pos']}, taken {snap['taken']}, {snap['bytes']} bytes, "
                  f"model {model}{note}")
        if line.day_logs:
            print(f"  day logs: {line.day_logs} files, {line.day_log_bytes / 1e6:.2f} MB, "
                  f"{line.first_day} .. {line.last_day}")
        else:
            print("  day logs: none")
    return 0


def _verify(args: argparse.Namespace) -> int:
    try:
        problems = verify_state(args.state_dir, event_time_settings(args))
    except (StateDirError, OSError, ValueError) as exc:
        return fail("state verify", exc)
    for problem in problems:
        print(f"lubtwin state verify: {problem}")
    if problems:
        return 1
    print(f"{args.state_dir}: ok")
    return 0


def _export(args: argparse.Namespace) -> int:
    try:
        manifest = export_state(args.state_dir, args.out, args.log_dir)
    except (StateDirError, OSError) as exc:
        return fail("state export", exc)
    lines = ", ".join(f"{line} to pos {pos}" for line, pos in manifest["lines"].items())
    print(f"exported {args.state_dir} to {args.out}: {lines}; {len(manifest['day_logs'])} day logs")
    return 0


def _import(args: argparse.Namespace) -> int:
    try:
        manifest = import_state(args.archive, args.state_dir)
    except (StateDirError, OSError) as exc:
        return fail("state import", exc)
    print(f"imported {args.archive} into {args.state_dir} (exported {manifest['exported']})")
    return 0
