"""Daemon latency and throughput on the demo line, through a real daemon process.

Starts ``lubtwin daemon`` as a subprocess (its own Zenoh session listening on loopback),
connects a client session and

1. sends passages of a demo day at a fixed rate (default 10 per second) — each preceded by
   the dispenses its lubricators' settings give — and measures the time from publishing a
   passage to receiving its mu field (``friction/<track>/<rail>`` with that exit time);
2. sends a burst of passages as fast as possible and measures sustained passages per second
   (first publish to the last passage's ack), journaling on.

Targets: p99 latency <= 20 ms at 10 passages/s (issue 13: with the ensemble's 16 members);
>= 200 passages/s sustained. Each member count given is a run of its own (a fresh daemon);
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
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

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
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if "ready" not in line:
        proc.kill()
        raise SystemExit(f"daemon did not start: {line!r}")
    return proc


def latency_run(
    session: zenoh.Session, events: list[tuple[Passage, list[bytes]]], rate: float
) -> list[float]:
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
    period = 1.0 / rate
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
        time.sleep(max(0.0, next_at - time.perf_counter()))
    deadline = time.perf_counter() + 10.0
    while time.perf_counter() < deadline:
        with lock:
            if all(k in arrived for k in sent):
                break
        time.sleep(0.01)
    subscriber.undeclare()
    missing = [k for k in sent if k not in arrived]
    if missing:
        print(f"  {len(missing)} passages got no field within 10 s")
    return [arrived[k] - sent[k] for k in sent if k in arrived]


def cpu_seconds(pid: int) -> float:
    """CPU time a process has used so far (user + system, s; Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def throughput_run(session: zenoh.Session, events: list[tuple[Passage, list[bytes]]]) -> float:
    want = {p.event_id for p, _ in events}
    done = threading.Event()
    seen: set[str] = set()

    def on_ack(sample: zenoh.Sample) -> None:
        ack = json.loads(sample.payload.to_bytes())
        if ack["event_id"] in want:
            seen.add(ack["event_id"])
            if len(seen) == len(want):
                done.set()

    subscriber = session.declare_subscriber(DEMO.acks, on_ack)
    time.sleep(0.5)
    start = time.perf_counter()
    for passage, dispenses in events:
        for payload in dispenses:
            session.put(DEMO.event("dispense"), payload, congestion_control=BLOCK)
        session.put(
            DEMO.event("passage"), passage_event(passage).model_dump_json(), congestion_control=BLOCK
        )
    if not done.wait(120.0):
        print(f"  only {len(seen)} of {len(want)} passages acknowledged within 120 s")
    elapsed = time.perf_counter() - start
    subscriber.undeclare()
    return len(seen) / elapsed


def snapshot_bytes(state_dir: str) -> int | None:
    """Bytes of the newest snapshot in a state directory's journal (None: none yet)."""
    db = sqlite3.connect(f"file:{Path(state_dir) / 'journal.sqlite3'}?mode=ro", uri=True)
    try:
        row = db.execute("SELECT length(data) FROM snapshots ORDER BY pos DESC LIMIT 1").fetchone()
    finally:
        db.close()
    return None if row is None else int(row[0])


def run(
    args: argparse.Namespace, events: list[tuple[Passage, list[bytes]]], members: int | None
) -> None:
    """One fresh daemon: the latency run, then the burst; prints the figures."""
    port = free_loopback_port()
    with tempfile.TemporaryDirectory() as state_dir:
        proc = start_daemon(port, state_dir, args.checkpoint_every, members)
        try:
            config = ZenohSettings(
                connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False
            ).zenoh_config()
            with zenoh.open(config) as session:
                lat = np.array(latency_run(session, events[: args.passages], args.rate)) * 1000.0
                cpu_before = cpu_seconds(proc.pid)
                rate = throughput_run(session, events[args.passages :])
                # the daemon's CPU per passage of the burst: a figure a loaded machine moves
                # less than wall-clock rates (other processes take turns, not CPU seconds)
                cpu_ms = (cpu_seconds(proc.pid) - cpu_before) * 1000.0 / len(events[args.passages :])
        finally:
            proc.terminate()
            proc.wait(timeout=60)
        stored = snapshot_bytes(state_dir)  # the one saved at stop: the state after the burst
    p50, p99 = np.percentile(lat, [50, 99])
    every = "default" if args.checkpoint_every is None else args.checkpoint_every
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"daemon benchmark, demo line, journal on (SQLite WAL, synchronous=FULL), cpus={os.cpu_count()}, "
          f"checkpoint every {every}, ensemble members {members}, load average {load}")
    print(f"  latency publish passage -> mu field at {args.rate:g} passages/s over {len(lat)} passages:")
    print(
        f"    p50 {p50:.2f} ms   p99 {p99:.2f} ms   max {lat.max():.2f} ms   "
        f"target p99 <= 20 ms: {'met' if p99 <= 20.0 else 'NOT met'}"
    )
    print(
        f"  sustained throughput over {args.burst} passages (with their dispenses): "
        f"{rate:.0f} passages/s   target >= 200: {'met' if rate >= 200 else 'NOT met'}"
    )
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
