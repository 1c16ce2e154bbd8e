"""``lubtwin network``: generate a network of lines and a network traffic day.

``lubtwin network generate --lines 40 --seed S --out DIR`` writes the line configs and
``network.yaml`` (``services.tools.network.generate``); ``lubtwin network day --network DIR
--date D --seed S`` one day file per line (``services.tools.network.day``). A network day
replays offline on every core with ``lubtwin replay DIR/days/D --offline --jobs N --out OUT``
(``replay_network`` below, reached from ``services.cli.replay``).
"""

import argparse
import datetime as dt
import json
import sys
from pathlib import Path
from typing import Any

from schemas.loading import ConfigError
from services.cli.exits import fail
from services.cli.traffic import parse_hours
from services.log.errors import McapLogError
from services.tools.network.day import generate_network_day
from services.tools.network.generate import NetworkSettings, generate_network
from services.tools.network.manifest import NetworkError
from services.tools.replay.day import ReplayError
from services.tools.replay.parallel import LineReplay, NetworkReplay, replay_many
from services.tools.traffic_day import TrafficError

NETWORK_REPORT = "network.json"
"""What ``lubtwin replay DIR --offline`` writes beside the lines' outputs."""


def add_parser(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Register ``network`` with ``generate`` and ``day``."""
    parser = subparsers.add_parser(
        "network", help="generate a network of lines and a network traffic day",
        description="Generate a synthetic network of double-track lines (configs and a "
        "manifest) and service days of every line; replay a day with 'lubtwin replay "
        "DIR/days/DATE --offline --jobs N'.",
    )
    actions = parser.add_subparsers(dest="network_command", required=True, metavar="ACTION")
    gen = actions.add_parser("generate", help="write DIR/lines/*.yaml and DIR/network.yaml",
                             description="Write a generated network, deterministic for a seed.")
    gen.add_argument("--lines", type=int, default=40, help="number of lines (default 40)")
    gen.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    gen.add_argument("--out", type=Path, required=True, metavar="DIR", help="new directory")
    gen.add_argument("--min-km", type=float, default=20.0, help="shortest line (km, default 20)")
    gen.add_argument("--max-km", type=float, default=80.0, help="longest line (km, default 80)")
    gen.add_argument("--daemons", type=int, default=4,
                     help="daemons the lines are shared between in network.yaml (default 4)")
    gen.add_argument("--time-zone", default="Europe/Berlin", help="the lines' IANA time zone")
    gen.set_defaults(run=_generate)
    day = actions.add_parser("day", help="one day file per line into DIR/days/DATE/",
                             description="Generate a service day of every line of a network.")
    day.add_argument("--network", type=Path, required=True, metavar="DIR",
                     help="a directory written by 'lubtwin network generate'")
    day.add_argument("--date", required=True, type=dt.date.fromisoformat, metavar="YYYY-MM-DD",
                     help="the service day (local date of the lines)")
    day.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    day.add_argument("--jobs", type=int, default=None, metavar="N",
                     help="worker processes (default: every core)")
    day.add_argument("--hours", default=None, metavar="HH:MM-HH:MM",
                     help="only the trains entering in these local hours")
    day.add_argument("--line", nargs="+", default=[], metavar="ID", help="only these lines")
    day.set_defaults(run=_day)


def _generate(args: argparse.Namespace) -> int:
    try:
        settings = NetworkSettings(lines=args.lines, min_km=args.min_km, max_km=args.max_km,
                                   daemons=args.daemons, time_zone=args.time_zone)
        manifest = generate_network(args.out, seed=args.seed, settings=settings)
    except (NetworkError, OSError) as exc:
        return fail("network generate", exc)
    lubricators = sum(line.lubricators for line in manifest.lines)
    print(f"lubtwin network generate: {len(manifest.lines)} lines, {manifest.route_km:.1f} km of "
          f"route, {manifest.track_km:.1f} km of track, {lubricators} lubricators, "
          f"{len(manifest.daemons)} daemons -> {args.out}/network.yaml")
    return 0


def _day(args: argparse.Namespace) -> int:
    try:
        made = generate_network_day(args.network, args.date, seed=args.seed, jobs=args.jobs,
                                    hours=parse_hours(args.hours), lines=tuple(args.line))
    except (NetworkError, TrafficError, ReplayError, McapLogError, OSError) as exc:
        return fail("network day", exc)
    passages = sum(d.passages for d in made)
    dispenses = sum(d.dispenses for d in made)
    size = sum(d.bytes for d in made)
    folder = Path(made[0].path).parent if made else args.network
    print(f"lubtwin network day: {len(made)} lines, {passages} passages, {dispenses} dispenses, "
          f"{size / 2**20:.1f} MiB -> {folder}/")
    return 0


def replay_network(args: argparse.Namespace) -> int:
    """``lubtwin replay DIR --offline [--jobs N] --out OUT``: every line's day on every core."""
    for option in ("config", "as_line", "start", "end", "reorder_window",
                   "dispense_wait"):
        if getattr(args, option, None) not in (None, [], False):
            return fail("replay", f"--{option.replace('_', '-')} applies to one day file, not "
                        "a directory of them")
    if args.topics:
        return fail("replay", "--topics applies to one day file, not a directory of them")
    if args.out is None:
        return fail("replay", "--offline of a directory needs --out DIR for network.json "
                    "and every line's state and summary")
    try:
        def done(line: LineReplay) -> None:
            print(f"  {line.line}: {line.passages} passages in {line.wall_s:.1f} s "
                  f"(worker {line.worker})", file=sys.stderr, flush=True)

        result = replay_many(args.file, jobs=args.jobs, out=args.out, overrides=args.override,
                             progress=done)
    except (ReplayError, ConfigError, McapLogError, OSError) as exc:
        return fail("replay", exc)
    report = network_report(result)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / NETWORK_REPORT).write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    totals = result.totals
    print(f"lubtwin replay --offline: {len(result.lines)} lines of {args.file} on {result.jobs} "
          f"process(es) in {result.wall_s:.1f} s ({result.passages / result.wall_s:,.0f} "
          f"passages/s; CPU {result.cpu_s:.1f} s)")
    print(f"  {int(totals['passages'])} passages, {int(totals['inputs'])} inputs "
          f"({int(totals['rejected'])} rejected), {totals['track_km']:.1f} km of track; grease "
          f"{totals['grease_g'] / 1000:.1f} kg, consumed {totals['consumed_g'] / 1000:.1f} kg, "
          f"friction energy saved {totals['energy_saving_j'] / 1e9:.2f} GJ")
    if result.baseline_totals is not None:
        recorded = result.baseline_totals
        changed = sum(line.overridden for line in result.lines)
        print(f"  override {args.override} changed {changed} lubricator(s); recorded dosing: "
              f"grease {recorded['grease_g'] / 1000:.1f} kg, consumed "
              f"{recorded['consumed_g'] / 1000:.1f} kg, friction energy saved "
              f"{recorded['energy_saving_j'] / 1e9:.2f} GJ")
    print(f"  end states and totals in {args.out}/{NETWORK_REPORT}; each line's in "
          f"{args.out}/<line>/")
    return 0


def network_report(result: NetworkReplay) -> dict[str, Any]:
    """``network.json``: the digests, counts and totals of every line and of the network.

    Wall and CPU times are under ``timing`` (they differ run to run; the rest does not).
    """
    return {
        "lines": {
            line.line: {
                "digest": line.digest, "file": line.path, "inputs": line.inputs,
                "accepted": line.accepted, "rejected": line.rejected,
                "duplicates": line.duplicates, "passages": line.passages, "seq": line.seq,
                "state_bytes": line.state_bytes, "track_km": line.track_km,
                "totals": {k: line.totals[k] for k in ("grease_g", "shots", "consumed_g",
                                                       "on_rail_g", "energy_j", "dry_energy_j",
                                                       "energy_saving_j", "lubricated_length_m")},
            }
            for line in result.lines
        },
        "totals": result.totals,
        "baseline_totals": result.baseline_totals,
        "overridden": {line.line: line.overridden for line in result.lines}
        if result.baseline_totals is not None else None,
        "timing": {
            "jobs": result.jobs, "wall_s": result.wall_s, "cpu_s": result.cpu_s,
            "peak_rss_kib": {str(pid): kib for pid, kib in result.peak_rss_kib().items()},
            "lines": {line.line: {"wall_s": line.wall_s, "cpu_s": line.cpu_s,
                                  "worker": line.worker, "peak_rss_kib": line.peak_rss_kib}
                      for line in result.lines},
        },
    }
