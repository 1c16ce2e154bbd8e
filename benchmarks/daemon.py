"""Daemon latency and throughput on the demo line, through a real daemon process.

Starts ``lubtwin daemon`` as a subprocess (its own Zenoh session listening on loopback),
connects a client session and

1. sends passages of a demo day at a fixed rate (default 10 per second) — each preceded by
   the dispenses its lubricators' settings give — and measures the time from publishing a
   passage to receiving its mu field (``friction/<track>/<rail>`` with that exit time);
2. sends a burst of passages as fast as possible and measures sustained passages per second
   (first publish to the last passage's ack), journaling on.

Targets: p99 latency <= 20 ms at 10 passages/s (issue 13: with the ensemble's 16 members);
>= 200 passages/s sustained. The slowest passages of the paced run are listed (their index,
latency, and whether the daemon was writing a snapshot meanwhile: its log line "snapshot of
line ... stored ... written in N ms" gives the interval, read from the daemon's stderr), so
a reader sees what made the p99. The burst's latencies (publish to field) are printed too:
they include the queue a burst builds. Each member count given is a run of its own (a fresh daemon);
the default runs 0 (off) and 16. After each run the size of the daemon's newest snapshot is
printed (the journal's, handler state with its history and reading horizon).
Run: ``.venv/bin/python benchmarks/daemon.py [--rate 10] [--passages 300] [--burst 1000]
[--checkpoint-every K] [--ensemble-members N[,N...]]`` (K = 1: a pre-state on every history
item, as before checkpoints). The machine's load average is printed with the figures, and
the daemon's CPU time per passage of the burst (less moved by a loaded machine than the
rates). ``LUBTWIN_BENCH_ROOT=/path/to/checkout`` runs that checkout's daemon instead (an older
main beside this one, ``--ensemble-members default`` if it has no ensemble).
"""

import argparse
import os
import re
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

# LUBTWIN_BENCH_ROOT: another checkout to measure with this script (an older main, say)
ROOT = Path(os.environ.get("LUBTWIN_BENCH_ROOT") or Path(__file__).resolve().parents[1])
sys.path.insert(0, str(ROOT))

from benchmarks.workload import demo_traffic  # noqa: E402
from schemas.events import FieldMeta  # noqa: E402
from services.bus.keys import LineKeys  # noqa: E402
from services.bus.ports import free_loopback_port  # noqa: E402
from services.bus.settings import ZenohSettings  # noqa: E402
from services.core.inputs import passage_event  # noqa: E402
from twin.events import Passage  # noqa: E402

NS = 1_000_000_000

BLOCK = zenoh.CongestionControl.BLOCK  # the default, DROP, loses events under load
DEMO = LineKeys("demo")


def start_daemon(
    port: int, state_dir: str, checkpoint_every: int | None = None,
    ensemble_members: int | None = None,
) -> subprocess.Popen[str]:
    extra = [] if checkpoint_every is None else ["--checkpoint-every", str(checkpoint_every)]
    if ensemble_members is not None:
        extra += ["--ensemble-members", str(ensemble_members)]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli.main",
            "-v",  # info: the snapshot lines DaemonLog reads
            "daemon",
            "--config",
            "demo",
            "--state-dir",
            state_dir,
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--no-multicast",
            "--no-http",
            # the workload's days are fixed dates (2026-12-14 on), some after today: the
            # wall-clock bound (--max-future-skew) would refuse them; the rest stay on
            "--no-skew-check",
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "ready" not in line:
        proc.kill()
        raise SystemExit(f"daemon did not start: {line!r}")
    return proc


SNAPSHOT_LOG = re.compile(r"snapshot of line \S+ at position (\d+) stored: ([\d.]+) MB, written "
                          r"in (\d+) ms")


class DaemonLog:
    """The daemon's stderr (``-v``: info), read as it comes: when it wrote snapshots."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.snapshots: list[tuple[float, float, float]] = []  # (start, end) perf_counter, MB
        self.lines = 0
        assert proc.stderr is not None
        self._thread = threading.Thread(target=self._read, args=(proc.stderr,), daemon=True)
        self._thread.start()

    def _read(self, stream: Any) -> None:
        for text in stream:  # a line is read within a fraction of a ms of its writing
            now = time.perf_counter()
            self.lines += 1
            found = SNAPSHOT_LOG.search(text)
            if found:
                self.snapshots.append((now - int(found[3]) / 1000.0, now, float(found[2])))

    def writing(self, start: float, end: float) -> bool:
        """Whether a snapshot was being written during any of [start, end]."""
        return any(a <= end and start <= b for a, b, _ in self.snapshots)


def latency_run(
    session: zenoh.Session, events: list[tuple[Passage, list[bytes]]], rate: float | None
) -> list[tuple[float, float | None]]:
    """(sent, arrived or None) per passage (perf_counter s); ``rate`` None: as fast as it can."""
    arrived: dict[tuple[str, int], float] = {}
    lock = threading.Lock()

    def on_field(sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        assert sample.attachment is not None
        meta = FieldMeta.model_validate_json(sample.attachment.to_bytes())
        with lock:
            arrived.setdefault((meta.track, meta.event_time_ns), now)

    subscriber = session.declare_subscriber(DEMO.fields("mu"), on_field)
    time.sleep(0.5)
    sent: dict[tuple[str, int], float] = {}
    period = 0.0 if rate is None else 1.0 / rate
    next_at = time.perf_counter()
    for passage, dispenses in events:
        for payload in dispenses:
            session.put(DEMO.event("dispense"), payload, congestion_control=BLOCK)
        key = (passage.track, passage.exit_time_ns)
        sent[key] = time.perf_counter()
        session.put(
            DEMO.event("passage"), passage_event(passage).model_dump_json(), congestion_control=BLOCK
        )
        next_at += period
        if rate is not None:
            time.sleep(max(0.0, next_at - time.perf_counter()))
    deadline = time.perf_counter() + (10.0 if rate is not None else 120.0)
    while time.perf_counter() < deadline:
        with lock:
            if all(k in arrived for k in sent):
                break
        time.sleep(0.01)
    subscriber.undeclare()
    missing = [k for k in sent if k not in arrived]
    if missing:
        print(f"  {len(missing)} passages got no field in time")
    return [(sent[k], arrived.get(k)) for k in sent]


def cpu_seconds(pid: int) -> float:
    """CPU time a process has used so far (user + system, s; Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def snapshot_bytes(state_dir: str) -> int | None:
    """Bytes of the newest snapshot of a state directory (None: none yet)."""
    db = sqlite3.connect(f"file:{Path(state_dir) / 'journal.sqlite3'}?mode=ro", uri=True)
    try:
        columns = {r[1] for r in db.execute("PRAGMA table_info(snapshots)")}
        row = db.execute(
            "SELECT length(data), " + ("file" if "file" in columns else "NULL")
            + " FROM snapshots ORDER BY pos DESC LIMIT 1"
        ).fetchone()
    finally:
        db.close()
    if row is None:
        return None
    if row[1] is None:  # an older checkout's (or state's): the snapshot in the database
        return int(row[0])
    return (Path(state_dir) / "snapshots" / row[1]).stat().st_size


def percentiles(pairs: list[tuple[float, float | None]]) -> str:
    """p50, p99 and max (ms) of the passages that got their field."""
    lat = np.array([(b - a) * 1000.0 for a, b in pairs if b is not None])
    p50, p99 = np.percentile(lat, [50, 99])
    return f"p50 {p50:.2f} ms   p99 {p99:.2f} ms   max {lat.max():.2f} ms"


def worst(pairs: list[tuple[float, float | None]], log: DaemonLog, count: int) -> list[str]:
    """The slowest passages: index, latency, whether a snapshot was being written."""
    done = [(b - a, k, a, b) for k, (a, b) in enumerate(pairs) if b is not None]
    out = []
    for latency, k, a, b in sorted(done, reverse=True)[:count]:
        during = "during a snapshot write" if log.writing(a, b) else "no snapshot write"
        out.append(f"#{k} {latency * 1000.0:.1f} ms ({during})")
    return out


def run(
    args: argparse.Namespace, events: list[tuple[Passage, list[bytes]]], members: int | None
) -> None:
    """One fresh daemon: the latency run, then the burst; prints the figures."""
    port = free_loopback_port()
    with tempfile.TemporaryDirectory() as state_dir:
        proc = start_daemon(port, state_dir, args.checkpoint_every, members)
        log = DaemonLog(proc)
        try:
            config = ZenohSettings(
                connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False
            ).zenoh_config()
            with zenoh.open(config) as session:
                paced = latency_run(session, events[: args.passages], args.rate)
                snapshots_paced = len(log.snapshots)
                cpu_before = cpu_seconds(proc.pid)
                burst = latency_run(session, events[args.passages :], None)
                # the daemon's CPU per passage of the burst: a figure a loaded machine moves
                # less than wall-clock rates (other processes take turns, not CPU seconds)
                cpu_ms = (cpu_seconds(proc.pid) - cpu_before) * 1000.0 / len(events[args.passages :])
        finally:
            proc.terminate()
            proc.wait(timeout=60)
        stored = snapshot_bytes(state_dir)  # the one saved at stop: the state after the burst
    lat = np.array([(b - a) * 1000.0 for a, b in paced if b is not None])
    p99 = float(np.percentile(lat, 99))
    ended = [b for _, b in burst if b is not None]
    rate = len(ended) / (max(ended) - burst[0][0]) if ended else 0.0
    every = "default" if args.checkpoint_every is None else args.checkpoint_every
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"daemon benchmark, demo line, journal on (SQLite WAL, synchronous=FULL), cpus={os.cpu_count()}, "
          f"checkpoint every {every}, ensemble members {members}, load average {load}")
    print(f"  latency publish passage -> mu field at {args.rate:g} passages/s over {len(lat)} passages "
          f"({snapshots_paced} snapshots written meanwhile):")
    print(f"    {percentiles(paced)}   target p99 <= 20 ms: {'met' if p99 <= 20.0 else 'NOT met'}")
    print(f"    slowest: {'; '.join(worst(paced, log, args.worst))}")
    print(
        f"  sustained throughput over {args.burst} passages (with their dispenses): "
        f"{rate:.0f} passages/s   target >= 200: {'met' if rate >= 200 else 'NOT met'}"
    )
    print(f"    latency in the burst (queueing included): {percentiles(burst)}")
    print(f"  daemon CPU in the burst: {cpu_ms:.2f} ms per passage (with its dispenses)")
    if stored is not None:
        print(f"  snapshot at stop: {stored / 1e6:.1f} MB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rate", type=float, default=10.0, help="passages per second")
    parser.add_argument("--passages", type=int, default=300, help="passages in the latency run")
    parser.add_argument("--burst", type=int, default=1000, help="passages in the burst run")
    parser.add_argument("--checkpoint-every", type=int, default=None, metavar="K",
                        help="the daemon's --checkpoint-every (default: the daemon's default)")
    parser.add_argument("--worst", type=int, default=5,
                        help="slowest passages of the paced run to list (default 5)")
    parser.add_argument("--ensemble-members", default="0,16", metavar="N[,N...]",
                        help="the daemon's --ensemble-members, a run each (default 0,16; "
                        "'default': the daemon's own default)")
    args = parser.parse_args()
    counts = [None if n == "default" else int(n) for n in args.ensemble_members.split(",")]
    events = demo_traffic(args.passages + args.burst)
    for members in counts:
        run(args, events, members)


if __name__ == "__main__":
    main()
