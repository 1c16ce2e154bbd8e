"""Where a fleet daemon's memory goes, per line and per km of track (issue 18, sizing).

For each count in ``--lines`` (default 1 5 10) a fresh child process runs the real fleet
daemon (``services.daemon.multi.FleetDaemon``: a ``Daemon`` per line, journal and MCAP day
logs on, as ``lubtwin daemon --network DIR`` runs it) serving the first N lines of the network,
in peer mode on a loopback port, and replays those lines' day files onto it from a second
Zenoh session in the same process (``services.tools.fleet_sender.replay_network``, as fast
as the acks allow). It prints:

- RSS (``/proc/self/status`` VmRSS, MB = 10^6 bytes) after the imports, after the lines are
  loaded and warmed (the daemon ready), and after the day, and the peak (``VmHWM``);
- after the day, the Python heap held by each part of every line, found by walking the
  objects reachable from it (``gc.get_referents``; NumPy arrays by their buffers, a view's
  base counted once), each object counted once, in this order, so what two parts share goes
  to the first: the contact cache (``twin.contact_cache``), the rest of the line model (rail
  geometry, speed profiles, kernels' inputs), the twin's rail arrays (``TwinModel``), the
  roll-back history (pre-states, ``services.core.history``), the event timeline, the reading
  horizon, the other handler state (seen ids, residuals, health...), the MCAP day log's
  buffers, the publishers' Python side; what is left of the RSS growth is native: Zenoh's
  publishers' caches and buffers, SQLite's page cache, the allocator's free lists;
- those figures per line and per km of track, and the load average before and after.

Run: ``.venv/bin/python benchmarks/daemon_memory.py --network /work/netday-s18
[--days DIR] [--lines 1 5 10] [--daemon-arg reading_horizon_s=0]``. No target; the figures
are for the README's "Sizing a deployment".
"""

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import types
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MB = 1e6


def status_mb(field: str) -> float:
    """A ``/proc/self/status`` memory field (``VmRSS``, ``VmHWM``) in MB."""
    for row in Path("/proc/self/status").read_text().splitlines():
        if row.startswith(field + ":"):
            return int(row.split()[1]) * 1024 / MB
    return float("nan")


def loadavg() -> str:
    """The 1, 5 and 15 minute load averages (``/proc/loadavg``)."""
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def malloc_trim_mb() -> float:
    """RSS (MB) after glibc's ``malloc_trim(0)`` gave free heap pages back to the system.

    What it frees was memory the allocator held for reuse, not data: freed NumPy temporaries
    in the heaps (arenas) of the worker threads.
    """
    import ctypes

    ctypes.CDLL("libc.so.6").malloc_trim(0)
    return status_mb("VmRSS")


_SKIP = (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType,
         types.MethodType, types.CodeType, types.FrameType)


def heap_bytes(root: object, seen: set[int]) -> int:
    """Bytes of the objects reachable from ``root`` not in ``seen`` (which it extends).

    Arrays count their buffer once (a view adds its header, its base the buffer); modules,
    classes, functions and frames are not followed (code, not data); nor are threads' and
    locks' insides (the walk stays in the object graph of the data).
    """
    total = 0
    stack = [root]
    while stack:
        obj = stack.pop()
        if id(obj) in seen or isinstance(obj, _SKIP):
            continue
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            total += sys.getsizeof(obj)  # header, plus the buffer when it owns it
            if obj.base is not None:
                stack.append(obj.base)
            if obj.dtype == object:
                stack.extend(obj.ravel().tolist())
            continue
        try:
            total += sys.getsizeof(obj)
        except TypeError:
            continue
        stack.extend(gc.get_referents(obj))
    return total


def parts_of_line(runtime: Any) -> list[tuple[str, object]]:
    """A served line's parts, in the order their memory is attributed (module docs)."""
    handler = runtime.handler
    line = runtime.line
    rest = {k: v for k, v in vars(handler).items()
            if k not in ("model", "history", "timeline", "horizon")}
    return [
        ("contact cache", line.contact_cache),
        ("line model", line),
        ("twin rail arrays", handler.model),
        ("roll-back history", handler.history),
        ("event timeline", handler.timeline),
        ("reading horizon", handler.horizon),
        ("other handler state", rest),
        ("MCAP day log", runtime.log),
        ("publishers, summaries, alarms", (runtime.publishers, runtime.track_summaries,
                                           runtime.alarms)),
    ]


def child(network: Path, days: Path, count: int, settings_json: str, trim: str) -> None:
    """Run the daemon on the first ``count`` lines, replay their day, print one JSON line."""
    import zenoh

    from schemas.loading import load_line
    from services.bus.ports import free_loopback_port
    from services.bus.settings import ZenohSettings
    from services.daemon.multi import FleetDaemon, line_metres, network_line_paths
    from services.daemon.settings import DaemonSettings
    from services.tools.fleet_sender import replay_network

    rss_imports = status_mb("VmRSS")
    configs = [load_line(p) for p in network_line_paths(network)[:count]]
    km = {c.id: line_metres(c) / 1000.0 for c in configs}
    port = free_loopback_port()
    with tempfile.TemporaryDirectory(prefix="lubtwin-mem-") as tmp:
        settings = DaemonSettings(
            state_dir=Path(tmp) / "state",
            zenoh=ZenohSettings(mode="peer", listen=(f"tcp/127.0.0.1:{port}",),
                                multicast_scouting=False),
            **json.loads(settings_json),
        )
        # "default": as lubtwin daemon runs it (and an older checkout's FleetDaemon takes it)
        fleet = (FleetDaemon(settings, configs) if trim == "default" else
                 FleetDaemon(settings, configs,
                             trim_every_s=None if trim == "none" else float(trim)))
        started = time.perf_counter()
        fleet.start()
        ready_s = time.perf_counter() - started
        gc.collect()
        rss_ready = status_mb("VmRSS")
        seen_ready: set[int] = set()
        heap_ready = sum(heap_bytes(root, seen_ready) for n in fleet.lines
                         for _, root in parts_of_line(fleet.daemons[n].lines[n])) / MB
        del seen_ready
        sender = ZenohSettings(mode="peer", connect=(f"tcp/127.0.0.1:{port}",),
                               multicast_scouting=False)
        cpu0 = time.process_time()
        with zenoh.open(sender.zenoh_config()) as session:
            result = replay_network([days / f"{c.id}.mcap" for c in configs], session)
        cpu = time.process_time() - cpu0
        gc.collect()
        rss_day = status_mb("VmRSS")
        parts: dict[str, float] = {}
        per_line: dict[str, dict[str, float]] = {}
        seen: set[int] = set()
        for name in fleet.lines:
            runtime = fleet.daemons[name].lines[name]
            per_line[name] = {}
            for part, root in parts_of_line(runtime):
                size = heap_bytes(root, seen) / MB
                per_line[name][part] = size
                parts[part] = parts.get(part, 0.0) + size
        rss_trimmed = malloc_trim_mb()
        cache = {n: fleet.daemons[n].lines[n].line.contact_cache.sizes() for n in fleet.lines}
        out = {
            "lines": count, "km": sum(km.values()), "events": result.events,
            "acked": sum(r.acks for r in result.reports.values()),
            "unanswered": result.unanswered, "failures": result.failures,
            "wall_s": result.wall_s, "cpu_s": cpu, "ready_s": ready_s,
            "rss_imports": rss_imports, "rss_ready": rss_ready, "rss_day": rss_day,
            "rss_peak": status_mb("VmHWM"),
            "rss_trimmed": rss_trimmed, "heap_ready": heap_ready,
            "threads": threading.active_count(), "parts": parts, "per_line": per_line,
            "contact_cache_sizes": cache, "line_km": km,
        }
        fleet.stop()
    print("RESULT " + json.dumps(out), flush=True)


def report(out: dict[str, Any]) -> None:
    """Print one child's figures."""
    km, n = out["km"], out["lines"]
    print(f"\n{n} line(s), {km:,.1f} km of track ({', '.join(sorted(out['line_km']))}): "
          f"{out['events']} events, {out['acked']} acked, {out['unanswered']} unanswered "
          f"in {out['wall_s']:.1f} s ({out['cpu_s']:.1f} s CPU of the process, sender "
          f"included); ready in {out['ready_s']:.1f} s")
    grow_ready = out["rss_ready"] - out["rss_imports"]
    grow_day = out["rss_day"] - out["rss_imports"]
    print(f"RSS: {out['rss_imports']:,.0f} MB after imports, {out['rss_ready']:,.0f} MB ready "
          f"(+{grow_ready:,.0f} MB = {grow_ready / km:.2f} MB/km), {out['rss_day']:,.0f} MB "
          f"after the day (+{grow_day:,.0f} MB = {grow_day / km:.2f} MB/km, "
          f"{grow_day / n:,.0f} MB/line); peak {out['rss_peak']:,.0f} MB")
    heap = sum(out["parts"].values())
    print(f"Python heap of the lines: {out['heap_ready']:,.1f} MB ready, {heap:,.1f} MB after "
          f"the day; RSS after malloc_trim(0) {out['rss_trimmed']:,.0f} MB "
          f"({out['rss_day'] - out['rss_trimmed']:,.0f} MB were the allocator's free pages); "
          f"{out['threads']} threads")
    print(f"{'part':32} {'MB':>9} {'MB/line':>9} {'MB/km':>7}")
    for part, size in out["parts"].items():
        print(f"{part:32} {size:9.1f} {size / n:9.1f} {size / km:7.3f}")
    native = grow_day - heap
    sizes = out["contact_cache_sizes"].values()
    kept_mb = sum(s["kept_bytes"] for s in sizes) / MB
    lru_mb = sum(s["lru_bytes"] for s in sizes) / MB
    print("contact cache over the lines: "
          f"{sum(s['kept'] for s in sizes)} nominal bins ({kept_mb:,.0f} MB), "
          f"{sum(s['lru'] for s in sizes)} other bins ({lru_mb:,.0f} MB), "
          f"{sum(s['evictions'] for s in sizes)} evictions")
    print(f"{'(native/unattributed: Zenoh, SQLite, allocator, code)':32} {native:9.1f} "
          f"{native / n:9.1f} {native / km:7.3f}")


def main() -> None:
    """Run a child per line count and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--network", type=Path, required=True)
    parser.add_argument("--days", type=Path, default=None,
                        help="the day files <line>.mcap (default DIR/days/<only subfolder>)")
    parser.add_argument("--lines", type=int, nargs="+", default=[1, 5, 10])
    parser.add_argument("--setting", action="append", default=[],
                        help="a DaemonSettings field for the daemon, NAME=JSON "
                        "(e.g. reading_horizon_s=0)")
    parser.add_argument("--trim-every-s", default="default",
                        help="FleetDaemon's allocator trim period (s), 'none' for no trim and "
                        "no heap cap, 'default' for the daemon's default")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--settings-json", default="{}", help=argparse.SUPPRESS)
    args = parser.parse_args()
    days = args.days
    if days is None:
        (days,) = [p for p in (args.network / "days").iterdir() if p.is_dir()] or [
            args.network / "days"]
    if args.child is not None:
        child(args.network, days, args.child, args.settings_json, args.trim_every_s)
        return
    settings = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.setting)}
    print(f"checkout {ROOT}; network {args.network}, days {days}, daemon settings "
          f"{settings or 'defaults'}, allocator trim {args.trim_every_s}")
    print(f"load average before (1, 5, 15 min): {loadavg()} on {os.cpu_count()} cores")
    for count in args.lines:
        proc = subprocess.run(
            [sys.executable, __file__, "--network", str(args.network), "--days", str(days),
             "--child", str(count), "--settings-json", json.dumps(settings),
             "--trim-every-s", args.trim_every_s],
            capture_output=True, text=True, cwd=ROOT, check=False,
        )
        rows = [r for r in proc.stdout.splitlines() if r.startswith("RESULT ")]
        if proc.returncode != 0 or not rows:
            print(f"{count} lines: the child failed ({proc.returncode}): {proc.stderr[-3000:]}")
            continue
        report(json.loads(rows[-1][len("RESULT "):]))
        print(f"load average now: {loadavg()}", flush=True)


if __name__ == "__main__":
    main()
