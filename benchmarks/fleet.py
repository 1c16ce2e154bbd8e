"""A network day replayed onto a fleet's bus as fast as the acks allow (issue 18).

Topology, all on loopback: two meshed ``lubtwin router`` processes; ``--daemons`` daemon
processes (``lubtwin daemon --network DIR --share K/N``, client mode, daemon K on router
K mod 2, MCAP logs on, journal on); one ``lubtwin api --network DIR`` on router 1 (asked for
every line's last event after the day); a subscriber to ``lubtwin/*/summary`` on router 2
(counts every line's summaries: what a live page of the whole network receives); one sender
(this process) on router 2, replaying every line's day file at once
(``services.tools.fleet_sender``: a thread per line, at most ``--in-flight`` events unanswered
per line).

Printed: events/s in total and per daemon; CPU per daemon (``/proc/<pid>/stat`` user +
system time over the replay, as cores busy) and events per CPU-second (what one daemon core
takes); latency (first publication to ack, on the sender's clock) p50/p99 per line and over
all; RSS per daemon after the day and its peak (``VmHWM``), and memory per km of track (RSS
above an idle daemon of a 1 km line, divided by the km the daemon serves), and the peak of the
routers, the API and the sender; the load average
(``/proc/loadavg``) before and after, since the machine may be shared.

``--daemon-arg`` passes an option to every daemon (repeatable, e.g. ``--daemon-arg=
--reading-horizon-h=0``: a network day holds no field readings, and the reading horizon keeps
up to 64 MiB of pre-states per track for them).

The network: ``--network DIR`` (H47's ``lubtwin network generate``: ``DIR/lines/*.yaml`` and a
day file per line in ``--days DAYDIR``), or by default a smaller one generated here
(``--lines`` lines of ``--km`` km, a day of 05:00-23:00 every ``--headway`` minutes per track;
``tests/services/daemon/fleet_rig.py``).

Run: ``.venv/bin/python benchmarks/fleet.py [--lines 12 --km 5 20 --headway 10] [--daemons 2]
[--network DIR --days DAYDIR --take N] [--daemon-arg=--reading-horizon-h=0]``.
"""

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from schemas.loading import load_line  # noqa: E402
from services.bus.ports import free_loopback_port  # noqa: E402
from services.bus.settings import ZenohSettings  # noqa: E402
from services.daemon.multi import line_metres, network_share, parse_share  # noqa: E402
from services.tools.fleet_sender import replay_network  # noqa: E402
from tests.services.daemon.fleet_rig import (  # noqa: E402
    client,
    line_config,
    lubtwin,
    processes,
    router,
    write_network,
)

TICKS = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far (s), from ``/proc/<pid>/stat``."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS  # utime, stime (fields 14, 15)


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MB, 10^6 bytes), from ``/proc/<pid>/status``."""
    for row in Path(f"/proc/{pid}/status").read_text().splitlines():
        if row.startswith("VmRSS:"):
            return int(row.split()[1]) * 1024 / 1e6
    return float("nan")


def peak_rss_mb(pid: int) -> float:
    """Peak resident memory of a process (MB), ``VmHWM`` in ``/proc/<pid>/status``."""
    for row in Path(f"/proc/{pid}/status").read_text().splitlines():
        if row.startswith("VmHWM:"):
            return int(row.split()[1]) * 1024 / 1e6
    return float("nan")


def loadavg() -> str:
    """The 1, 5 and 15 minute load averages, as ``/proc/loadavg`` gives them."""
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


class SummaryCount:
    """Summaries seen on ``lubtwin/*/summary``, per line, and the newest seq of each."""

    def __init__(self) -> None:
        self.count: dict[str, int] = {}
        self.seq: dict[str, int] = {}

    def __call__(self, sample: zenoh.Sample) -> None:
        line = str(sample.key_expr).split("/")[1]
        self.count[line] = self.count.get(line, 0) + 1
        with contextlib.suppress(ValueError, KeyError, TypeError):
            self.seq[line] = int(json.loads(sample.payload.to_bytes())["seq"])


def api_last_seq(http: int, line: str) -> int | None:
    """The API's ``state/last-event`` seq of a line (None if it does not answer 200)."""
    url = f"http://127.0.0.1:{http}/v1/lines/{line}/state/last-event"
    try:
        with urllib.request.urlopen(url, timeout=30) as answer:  # noqa: S310 - loopback
            return int(json.loads(answer.read())["seq"])
    except (OSError, ValueError, KeyError):
        return None


def idle_daemon_rss(tmp: Path, port: int) -> float:
    """RSS of a daemon serving one 1 km line, ready and idle (the per-process base)."""
    (tmp / "idle" / "lines").mkdir(parents=True)
    import yaml

    (tmp / "idle" / "lines" / "L00.yaml").write_text(
        yaml.safe_dump(line_config(0, length_m=1000.0), sort_keys=False))
    with processes() as started:
        proc = lubtwin("daemon", "--network", str(tmp / "idle"), "--state-dir",
                       str(tmp / "idle-state"), *client(port))
        started.append(proc)
        time.sleep(1.0)
        return rss_mb(proc.pid)


def take_lines(net: Path, day_dir: Path, take: int | None, out: Path,
               skip: int = 0) -> tuple[Path, Path]:
    """The network (and its days) as given, or ``take`` lines after the first ``skip``.

    The lines taken are copied to ``out``; a copy keeps the lines' relative consist paths
    (``DIR/consists``) working.
    """
    if take is None and not skip:
        return net, day_dir
    lines = sorted((net / "lines").glob("*.yaml"))[skip:None if take is None else skip + take]
    (out / "lines").mkdir(parents=True)
    (out / "days").mkdir()
    if (net / "consists").is_dir():
        shutil.copytree(net / "consists", out / "consists")
    for path in lines:
        shutil.copy(path, out / "lines" / path.name)
        shutil.copy(day_dir / f"{path.stem}.mcap", out / "days" / f"{path.stem}.mcap")
    return out, out / "days"


def main() -> None:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lines", type=int, default=12)
    parser.add_argument("--km", type=float, nargs=2, default=(5.0, 20.0))
    parser.add_argument("--headway", type=float, default=10.0, help="minutes per track")
    parser.add_argument("--daemons", type=int, default=2)
    parser.add_argument("--in-flight", type=int, default=64)
    parser.add_argument("--network", type=Path, default=None)
    parser.add_argument("--days", type=Path, default=None,
                        help="the network's day files (<line>.mcap; default DIR/days)")
    parser.add_argument("--take", type=int, default=None,
                        help="only N lines of --network (by file name; after --skip)")
    parser.add_argument("--skip", type=int, default=0,
                        help="leave out the first M lines of --network (by file name)")
    parser.add_argument("--daemon-arg", action="append", default=[],
                        help="an option for every daemon, e.g. --daemon-arg=--reading-horizon-h=0")
    parser.add_argument("--no-api", action="store_true", help="run no API process")
    args = parser.parse_args()
    # SIGTERM unwinds like Ctrl-C: the processes started are stopped on the way out
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    with tempfile.TemporaryDirectory(prefix="lubtwin-fleet-") as scratch:
        tmp = Path(scratch)
        if args.network is None:
            net = tmp / "net"
            started_at = time.perf_counter()
            days = write_network(net, args.lines, km=tuple(args.km), headway_min=args.headway,
                                 hours=("05:00", "23:00"))
            print(f"network: {args.lines} generated lines of {args.km[0]:g}-{args.km[1]:g} km, "
                  f"a day every {args.headway:g} min per track "
                  f"(made in {time.perf_counter() - started_at:.1f} s)")
        else:
            net, day_dir = take_lines(args.network, args.days or args.network / "days",
                                      args.take, tmp / "net", args.skip)
            days = sorted(day_dir.glob("*.mcap"))
            print(f"network: {args.network}, {len(days)} lines of it "
                  f"({', '.join(p.stem for p in days)}), day files from {day_dir}")
        km = {c.id: line_metres(c) / 1000.0 for c in (load_line(p) for p in
                                                      sorted((net / "lines").glob("*.yaml")))}
        shares = {k: [c.id for c in network_share(net, parse_share(f"{k}/{args.daemons}"))]
                  for k in range(1, args.daemons + 1)}
        ports = free_loopback_port(), free_loopback_port()
        http = free_loopback_port()
        load_before = loadavg()
        print(f"load average before (1, 5, 15 min): {load_before}", flush=True)
        with processes() as started:
            started.append(lubtwin(*router(ports[0])))
            started.append(lubtwin(*router(ports[1], ports[0])))
            base_rss = idle_daemon_rss(tmp, ports[0])
            daemons = {}
            for k in shares:
                proc = lubtwin("daemon", "--network", str(net), "--share",
                               f"{k}/{args.daemons}", "--state-dir", str(tmp / f"d{k}"),
                               *client(ports[k % 2]), *args.daemon_arg)
                started.append(proc)
                daemons[k] = proc
            others = {"router 1": started[0].pid, "router 2": started[1].pid,
                      "sender": os.getpid()}
            if not args.no_api:
                api = lubtwin("api", "--network", str(net), "--http", f"127.0.0.1:{http}",
                              *client(ports[0]), ready="lubtwin api serving")
                started.append(api)
                others["api"] = api.pid
            print(f"started: 2 routers, {len(daemons)} daemons"
                  f"{'' if args.no_api else ', the API'}; replaying", flush=True)
            settings = ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{ports[1]}",))
            with zenoh.open(settings.zenoh_config()) as session:
                summaries = SummaryCount()
                watching = session.declare_subscriber("lubtwin/*/summary", summaries)
                cpu0 = {k: cpu_s(p.pid) for k, p in daemons.items()}
                other0 = {k: cpu_s(pid) for k, pid in others.items()}
                result = replay_network(days, session, max_in_flight=args.in_flight)
                cpu1 = {k: cpu_s(p.pid) for k, p in daemons.items()}
                other_cpu = {k: cpu_s(pid) - other0[k] for k, pid in others.items()}
                time.sleep(2.0)  # the last summaries are on their way
                watching.undeclare()  # type: ignore[no-untyped-call]
            rss = {k: rss_mb(p.pid) for k, p in daemons.items()}
            peak = {k: peak_rss_mb(p.pid) for k, p in daemons.items()}
            peak_others = {name: peak_rss_mb(pid) for name, pid in others.items()}
            api_seq = {} if args.no_api else {n: api_last_seq(http, n) for n in result.reports}
    report(args, result, shares, km, cpu0, cpu1, rss, base_rss)
    print("peak RSS per daemon (VmHWM): " + ", ".join(
        f"{k}/{args.daemons} {mb:,.0f} MB" for k, mb in peak.items()))
    print("peak RSS of the rest (VmHWM): " + ", ".join(
        f"{name} {mb:,.0f} MB" for name, mb in peak_others.items()))
    end_seq = {n: r.last_seq for n, r in result.reports.items()}
    print(f"summaries on lubtwin/*/summary: {sum(summaries.count.values())} from "
          f"{len(summaries.count)} lines; at the end state: "
          f"{sum(summaries.seq.get(n) == s for n, s in end_seq.items())}/{len(end_seq)} lines")
    if api_seq:
        print(f"API state/last-event at the end state: "
              f"{sum(api_seq[n] == s for n, s in end_seq.items())}/{len(end_seq)} lines")
    print("CPU of the rest over the replay: " + ", ".join(
        f"{name} {busy:.1f} s = {busy / result.wall_s:.2f} cores" for name, busy in other_cpu.items()))
    print(f"load average before {load_before}, after {loadavg()} on {os.cpu_count()} cores "
          "(other work on the machine takes its share: figures per CPU-second hold, events/s "
          "do not)")


def report(args: argparse.Namespace, result: object, shares: dict[int, list[str]],
           km: dict[str, float], cpu0: dict[int, float], cpu1: dict[int, float],
           rss: dict[int, float], base_rss: float) -> None:
    """Print the figures."""
    from services.tools.fleet_sender import NetworkReplay

    assert isinstance(result, NetworkReplay)
    if result.failures:
        print("FAILED lines:", result.failures)
    wall = result.wall_s
    total_km = sum(km.values())
    print(f"topology: 2 meshed routers, {args.daemons} daemon processes (client mode), "
          f"1 sender with {len(result.reports)} line threads; {total_km:,.0f} km of track")
    print(f"events: {result.events} sent, {sum(r.acks for r in result.reports.values())} acked, "
          f"{sum(r.errors for r in result.reports.values())} rejected, {result.unanswered} "
          f"unanswered in {wall:.1f} s: {result.events / wall:,.0f} events/s in total")
    for k, names in shares.items():
        events = sum(result.reports[n].events_sent for n in names if n in result.reports)
        busy = cpu1[k] - cpu0[k]
        served_km = sum(km[n] for n in names)
        per_km = (rss[k] - base_rss) / served_km if served_km else float("nan")
        print(f"daemon {k}/{args.daemons}: {len(names)} lines, {served_km:,.0f} km, {events} "
              f"events, {events / wall:,.0f} events/s, CPU {busy:.1f} s = {busy / wall:.2f} "
              f"cores, {events / busy if busy else float('nan'):,.0f} events per CPU-s; RSS "
              f"{rss[k]:,.0f} MB ({per_km:.2f} MB per km above an idle daemon's "
              f"{base_rss:,.0f} MB)")
    every: list[float] = []
    print("line     km  events  p50 ms  p99 ms")
    for name in sorted(result.latencies_s):
        lat = np.array(result.latencies_s[name]) * 1000.0
        every += list(lat)
        print(f"{name:6} {km.get(name, 0):4.0f}  {lat.size:6d}  {np.percentile(lat, 50):6.1f}"
              f"  {np.percentile(lat, 99):6.1f}")
    p99 = [float(np.percentile(np.array(v) * 1000.0, 99)) for v in result.latencies_s.values()]
    print(f"latency over all lines: p50 {np.percentile(every, 50):.1f} ms, p99 "
          f"{np.percentile(every, 99):.1f} ms; p99 per line {min(p99):.1f}-{max(p99):.1f} ms")


if __name__ == "__main__":
    main()
