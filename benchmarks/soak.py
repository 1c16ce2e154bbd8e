"""Soak: consecutive service days of demo traffic through a daemon process, day after day.

Starts ``lubtwin daemon --config demo`` as a subprocess (journal and MCAP log on, its own
Zenoh session on loopback), then for each simulated day

1. asks the daemon for its exact state (``state/snapshot``) and generates the next service
   day from it (``services.tools.traffic_day.generate_day(..., state=...)``, seed = day
   number): counters and reservoirs carry over, so day N is the day after day N-1;
2. publishes the day's inputs in sending order as fast as the acks allow (at most
   ``--max-in-flight`` unanswered; ``--speed X`` paces them at X times real time instead),
   except ``--probes`` passages spread over the day, each sent alone into an idle daemon
   (everything before it answered) and timed from publishing to its mu field;
3. once every input is answered, reads the daemon's RSS (``/proc/<pid>/status``), the
   journal's size (``journal.sqlite3`` with its ``-wal`` and ``-shm``) and the MCAP logs'.

Per day it prints events/s, RSS, journal and log sizes and the probes' latency p50/p99; at
the end a PASS/FAIL line per target, exiting 1 if one fails:

- **complete**: every input acknowledged, none a duplicate or rejected, every probe's field seen;
- **memory flat**: RSS after every later day at most +10 % over RSS after day 2;
- **journal / MCAP logs bounded**: growth over the last third of the days at most 10 % of the
  size at its start (a size kept by retention stops growing; without retention it grows
  with the days, and this fails);
- **latency unchanged**: p99 of the last third's probes at most 1.5 x (+2 ms) that of the
  days after day 1 in the first third.

The memory, size and latency targets need at least 3 days (n/a otherwise). Daemon settings
pass through: ``--daemon-env LUBTWIN_SNAPSHOT_EVERY=500`` (repeatable; any ``LUBTWIN_...``
setting, e.g. the retention ones) and ``--daemon-arg=--reorder-window=60`` (repeatable).

Run: ``.venv/bin/python benchmarks/soak.py [--days 30] [--speed asap] [--state-dir DIR]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.workload import DEMO_DAY  # noqa: E402
from schemas.loading import load_line  # noqa: E402
from services.bus.client import TwinClient  # noqa: E402
from services.bus.codec import decode_ack, decode_error_report  # noqa: E402
from services.bus.keys import LineKeys  # noqa: E402
from services.bus.ports import free_loopback_port  # noqa: E402
from services.bus.settings import ZenohSettings  # noqa: E402
from services.core.state_codec import restore_handler  # noqa: E402
from services.log.records import InputRecord  # noqa: E402
from services.tools.traffic_day import TrafficDay, generate_day  # noqa: E402
from twin.line_model import LineModel  # noqa: E402

NS = 1_000_000_000
MIB = 1024 * 1024
LINE = "demo"
KEYS = LineKeys(LINE)
BLOCK = zenoh.CongestionControl.BLOCK  # the default, DROP, loses events under load
READY_TIMEOUT_S = 120.0
"""How long the daemon may take to load its state and warm the JIT (s)."""


# ----- figures of one day, and the verdicts over all of them --------------------------------
@dataclass
class DayFigures:
    """What one simulated day measured (sizes in bytes, RSS in bytes, latencies in s)."""

    day: int
    date: dt.date
    events: int
    passages: int
    wall_s: float
    """Publishing the day's inputs until the last is answered (s), generation excluded."""
    generate_s: float
    rss_bytes: int
    rss_peak_bytes: int
    journal_bytes: int
    log_bytes: int
    log_files: int
    snapshot_bytes: int = 0
    """Size of the daemon's exact state at the start of the day (its ``state/snapshot``)."""
    acks: int = 0
    duplicates: int = 0
    errors: int = 0
    probes_missing: int = 0
    latencies_s: list[float] = field(default_factory=list)

    @property
    def events_per_s(self) -> float:
        return self.events / self.wall_s if self.wall_s > 0 else math.nan

    def latency_ms(self, q: float) -> float:
        return float(np.percentile(self.latencies_s, q)) * 1000.0 if self.latencies_s else math.nan


@dataclass(frozen=True)
class Targets:
    """The tolerances of the verdicts (shares and factors)."""

    rss_growth: float = 0.10
    """Largest RSS growth after day 2, as a share of RSS after day 2."""
    size_growth: float = 0.10
    """Largest growth of a size over the last third of the days, as a share of its size then."""
    latency_factor: float = 1.5
    """Largest p99 of the last third over the early days' p99 (a factor) ..."""
    latency_slack_ms: float = 2.0
    """... plus this much (ms): a p99 of a few ms moves by that much from load alone."""


@dataclass(frozen=True)
class Verdict:
    """One target: its name, whether it held (None: not judged), the figures behind it."""

    name: str
    ok: bool | None
    detail: str

    def line(self) -> str:
        word = "n/a " if self.ok is None else ("PASS" if self.ok else "FAIL")
        return f"{word}  {self.name}: {self.detail}"


def _window(n_days: int) -> int:
    """Days in the last third (at least one)."""
    return max(1, n_days // 3)


def judge(days: list[DayFigures], targets: Targets | None = None) -> list[Verdict]:
    """The verdict on each target over the days measured (module docstring)."""
    t = targets or Targets()
    out: list[Verdict] = []
    sent = sum(d.events for d in days)
    acks = sum(d.acks for d in days)
    dup = sum(d.duplicates for d in days)
    err = sum(d.errors for d in days)
    missing = sum(d.probes_missing for d in days)
    out.append(Verdict(
        "complete", acks == sent and dup == 0 and err == 0 and missing == 0,
        f"{sent} events sent, {acks} acknowledged, {dup} duplicates, {err} rejected, "
        f"{missing} probes without a field",
    ))
    if len(days) < 3:
        for name in ("memory flat", "journal bounded", "MCAP logs bounded", "latency unchanged"):
            out.append(Verdict(name, None, f"needs at least 3 days, ran {len(days)}"))
        return out
    base = days[1].rss_bytes
    later = days[2:]
    worst = max(later, key=lambda d: d.rss_bytes)
    growth = worst.rss_bytes / base - 1.0
    out.append(Verdict(
        "memory flat", growth <= t.rss_growth,
        f"RSS after day 2 {base / MIB:.1f} MiB, largest later {worst.rss_bytes / MIB:.1f} MiB "
        f"(day {worst.day}): {growth:+.1%}, target <= {t.rss_growth:+.0%}",
    ))
    w = _window(len(days))
    start = days[-w - 1]
    tail = days[-w:]
    for name, attr in (("journal bounded", "journal_bytes"), ("MCAP logs bounded", "log_bytes")):
        at_start = getattr(start, attr)
        top = max(getattr(d, attr) for d in tail)
        share = (top - at_start) / at_start if at_start > 0 else (math.inf if top > 0 else 0.0)
        out.append(Verdict(
            name, share <= t.size_growth,
            f"{at_start / MIB:.2f} MiB after day {start.day}, at most {top / MIB:.2f} MiB in days "
            f"{tail[0].day}-{tail[-1].day}: {share:+.1%} over the last {w} days, "
            f"target <= {t.size_growth:+.0%}",
        ))
    early = [x for d in days[1 : 1 + w] for x in d.latencies_s]
    late = [x for d in tail for x in d.latencies_s]
    if not early or not late:
        out.append(Verdict("latency unchanged", None, "no probe latencies measured"))
    else:
        p_early = float(np.percentile(early, 99)) * 1000.0
        p_late = float(np.percentile(late, 99)) * 1000.0
        bound = p_early * t.latency_factor + t.latency_slack_ms
        out.append(Verdict(
            "latency unchanged", p_late <= bound,
            f"p99 {p_early:.2f} ms in days 2-{1 + w} ({len(early)} probes), {p_late:.2f} ms in days "
            f"{tail[0].day}-{tail[-1].day} ({len(late)} probes), target <= {bound:.2f} ms "
            f"({t.latency_factor:g} x + {t.latency_slack_ms:g} ms)",
        ))
    return out


# ----- the daemon process and what it keeps on disk -------------------------------------------
def rss_bytes(pid: int) -> tuple[int, int]:
    """Resident set size of a process now and at its peak (bytes), from /proc/<pid>/status."""
    now = peak = 0
    for text in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = text.partition(":")
        if key in ("VmRSS", "VmHWM"):
            kib = int(value.split()[0]) * 1024
            now, peak = (kib, peak) if key == "VmRSS" else (now, kib)
    return now, peak


def journal_bytes(state_dir: Path) -> int:
    """The journal database with its write-ahead log and shared-memory index, and the
    snapshot files beside it (``snapshots/``; they were in the database before), in bytes."""
    files = [*state_dir.glob("journal.sqlite3*"), *state_dir.glob("snapshots/*/*")]
    return sum(p.stat().st_size for p in files if p.is_file())


def log_sizes(log_dir: Path) -> tuple[int, int]:
    """Total size (bytes) and number of the files under the MCAP log directory."""
    files = [p for p in log_dir.rglob("*") if p.is_file()] if log_dir.exists() else []
    return sum(p.stat().st_size for p in files), len(files)


def parse_env(pairs: list[str]) -> dict[str, str]:
    """``KEY=VALUE`` strings as a mapping; ValueError, saying what is wrong, for anything else."""
    env: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key or not key.startswith("LUBTWIN_"):
            raise ValueError(f"--daemon-env takes LUBTWIN_<SETTING>=VALUE, got {pair!r}")
        env[key] = value
    return env


def log_dir_of(state_dir: Path, env: dict[str, str], daemon_args: list[str]) -> Path:
    """Where the daemon will write its MCAP logs: ``--log-dir``, else the env, else state/mcap."""
    log_dir = Path(env["LUBTWIN_LOG_DIR"]) if "LUBTWIN_LOG_DIR" in env else state_dir / "mcap"
    for i, arg in enumerate(daemon_args):
        if arg == "--log-dir" and i + 1 < len(daemon_args):
            log_dir = Path(daemon_args[i + 1])
        elif arg.startswith("--log-dir="):
            log_dir = Path(arg.split("=", 1)[1])
    return log_dir


def start_daemon(port: int, state_dir: Path, env: dict[str, str], extra: list[str],
                 stderr: IO[str]) -> subprocess.Popen[str]:
    """``lubtwin daemon`` on a loopback port, once it says it is ready."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli.main", "daemon", "--config", LINE,
         "--state-dir", str(state_dir), "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast",
         "--no-http", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=stderr, text=True, env={**os.environ, **env},
    )
    assert proc.stdout is not None
    ready: list[str] = []
    reader = threading.Thread(target=lambda: ready.append(proc.stdout.readline()), daemon=True)  # type: ignore[union-attr]
    reader.start()
    reader.join(READY_TIMEOUT_S)
    if not ready or "ready" not in ready[0]:
        proc.kill()
        proc.wait()
        raise SystemExit(f"the daemon did not start: {ready[0] if ready else 'no answer'!r} "
                         f"(its stderr: {stderr.name})")
    # keep reading its stdout so the pipe never fills
    threading.Thread(target=proc.stdout.read, daemon=True).start()
    return proc


# ----- sending a day ----------------------------------------------------------------------------
class Answers:
    """Acks and error reports of the line, and the mu fields a probe waits for (thread-safe)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.ids: set[str] = set()
        self.acked: set[str] = set()
        self.acks = 0
        self.duplicates = 0
        self.errors = 0
        self.reasons: Counter[str] = Counter()
        self.probe: tuple[str, int] | None = None
        self.probe_arrived: float | None = None

    @property
    def answered(self) -> int:
        return self.acks + self.errors

    def on_ack(self, sample: zenoh.Sample) -> None:
        ack = decode_ack(sample.payload.to_bytes())
        with self.cond:
            if ack.event_id in self.ids:
                self.acks += 1
                self.duplicates += ack.duplicate or ack.event_id in self.acked
                self.acked.add(ack.event_id)
                self.cond.notify_all()

    def on_error(self, sample: zenoh.Sample) -> None:
        report = decode_error_report(sample.payload.to_bytes())
        with self.cond:
            self.errors += 1
            self.reasons[report.reason[:100]] += 1
            self.cond.notify_all()

    def on_field(self, sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        if sample.attachment is None:
            return
        meta = json.loads(sample.attachment.to_bytes())
        with self.cond:
            if (self.probe is not None and self.probe_arrived is None
                    and meta["track"] == self.probe[0] and meta["event_time_ns"] >= self.probe[1]):
                self.probe_arrived = now
                self.cond.notify_all()

    def wait_answered(self, count: int, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.answered >= count, timeout=timeout_s)


def _event_id(record: InputRecord) -> str:
    event_id = json.loads(record.payload)["event_id"]
    assert isinstance(event_id, str)
    return event_id


def probe_indices(traffic: TrafficDay, probes: int) -> set[int]:
    """Indices (in ``traffic.inputs``) of ``probes`` passages spread evenly over the day."""
    passages = [i for i, r in enumerate(traffic.inputs) if r.kind == "passage"]
    if probes <= 0 or not passages:
        return set()
    step = len(passages) / min(probes, len(passages))
    return {passages[int(k * step)] for k in range(min(probes, len(passages)))}


def send_day(session: zenoh.Session, publishers: dict[str, zenoh.Publisher], answers: Answers,
             traffic: TrafficDay, *, probes: int, speed: float | None, max_in_flight: int,
             timeout_s: float) -> tuple[float, list[float], int]:
    """Publish a day's inputs (module docstring); wall time, probe latencies, probes missed."""
    inputs = traffic.inputs
    with answers.cond:
        base = answers.answered
        answers.ids.update(_event_id(r) for r in inputs)
    probe_at = probe_indices(traffic, probes)
    passage_of = {p.event_id: p for p in traffic.passages}
    latencies: list[float] = []
    missing = 0
    first_ns = inputs[0].event_time_ns if inputs else 0
    started = time.perf_counter()
    for i, record in enumerate(inputs):
        if speed is not None:
            delay = started + (record.event_time_ns - first_ns) / NS / speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        probe = i in probe_at
        limit = i if probe else i - max_in_flight + 1
        if limit > 0 and not answers.wait_answered(base + limit, timeout_s):
            raise SystemExit(f"the daemon stopped answering: {base + i - answers.answered} inputs "
                             f"without an ack or error for {timeout_s:g} s")
        if probe:
            passage = passage_of[_event_id(record)]
            with answers.cond:
                answers.probe, answers.probe_arrived = (passage.track, passage.exit_time_ns), None
        sent_at = time.perf_counter()
        publishers[record.kind].put(record.payload)
        if probe:
            with answers.cond:
                if answers.cond.wait_for(lambda: answers.probe_arrived is not None, timeout=5.0):
                    assert answers.probe_arrived is not None
                    latencies.append(answers.probe_arrived - sent_at)
                else:
                    missing += 1
                answers.probe = None
    if not answers.wait_answered(base + len(inputs), timeout_s):
        print(f"  {base + len(inputs) - answers.answered} inputs unanswered after {timeout_s:g} s")
    return time.perf_counter() - started, latencies, missing


# ----- the run ------------------------------------------------------------------------------------
def header() -> str:
    return (f"{'day':>4} {'date':>10} {'events':>7} {'pass.':>5} {'ev/s':>6} {'gen s':>5} "
            f"{'RSS MiB':>8} {'peak':>6} {'journal MiB':>11} {'MCAP MiB':>9} {'files':>5} "
            f"{'state KiB':>9} {'p50 ms':>7} {'p99 ms':>7}")


def row(d: DayFigures) -> str:
    return (f"{d.day:>4} {d.date.isoformat():>10} {d.events:>7} {d.passages:>5} "
            f"{d.events_per_s:>6.0f} {d.generate_s:>5.1f} {d.rss_bytes / MIB:>8.1f} "
            f"{d.rss_peak_bytes / MIB:>6.1f} {d.journal_bytes / MIB:>11.2f} "
            f"{d.log_bytes / MIB:>9.2f} {d.log_files:>5} {d.snapshot_bytes / 1024:>9.0f} "
            f"{d.latency_ms(50):>7.2f} "
            f"{d.latency_ms(99):>7.2f}")


def run(args: argparse.Namespace, state_dir: Path) -> list[DayFigures]:
    """Start the daemon, send the days, stop it; the figures of every day."""
    line = LineModel(load_line(LINE))
    env = parse_env(args.daemon_env)
    log_dir = log_dir_of(state_dir, env, args.daemon_arg)
    port = free_loopback_port()
    days: list[DayFigures] = []
    with open(state_dir.parent / f"{state_dir.name}.daemon.log", "w") as stderr:
        proc = start_daemon(port, state_dir, env, args.daemon_arg, stderr)
        print(f"daemon pid {proc.pid} ready; state in {state_dir}, logs in {log_dir}, daemon stderr "
              f"in {stderr.name}", flush=True)
        try:
            conf = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
            with zenoh.open(conf.zenoh_config()) as session:
                days = soak(args, session, proc, line, state_dir, log_dir)
        except SystemExit:
            stderr.flush()
            tail = Path(stderr.name).read_text().splitlines()[-20:]
            print("the daemon's stderr ends:\n  " + "\n  ".join(tail), file=sys.stderr)
            raise
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    if days:
        size, files = log_sizes(log_dir)
        print(f"after shutdown (state saved): journal {journal_bytes(state_dir) / MIB:.2f} MiB, MCAP "
              f"logs {size / MIB:.2f} MiB in {files} files; daemon exit code {proc.returncode}")
    return days


def soak(args: argparse.Namespace, session: zenoh.Session, proc: subprocess.Popen[str],
         line: LineModel, state_dir: Path, log_dir: Path) -> list[DayFigures]:
    answers = Answers()
    declared: list[Any] = [
        session.declare_subscriber(KEYS.acks, answers.on_ack),
        session.declare_subscriber(KEYS.errors, answers.on_error),
        session.declare_subscriber(KEYS.fields("mu"), answers.on_field),
    ]
    publishers = {kind: session.declare_publisher(KEYS.event(kind), congestion_control=BLOCK)
                  for kind in ("passage", "dispense")}
    declared.extend(publishers.values())
    client = TwinClient(session, LINE, timeout_s=30.0)
    time.sleep(0.5)  # let the subscriptions and publishers reach the daemon
    days: list[DayFigures] = []
    print(header(), flush=True)
    try:
        for n in range(1, args.days + 1):
            date = args.start + dt.timedelta(days=n - 1)
            t0 = time.perf_counter()
            snapshot = client.require_snapshot().data
            state = restore_handler(line, snapshot)
            traffic = generate_day(line, date, seed=args.seed + n, state=state)
            generate_s = time.perf_counter() - t0
            before = (answers.acks, answers.duplicates, answers.errors)
            wall, latencies, missing = send_day(
                session, publishers, answers, traffic, probes=args.probes, speed=args.speed,
                max_in_flight=args.max_in_flight, timeout_s=args.timeout,
            )
            rss, peak = rss_bytes(proc.pid)
            size, files = log_sizes(log_dir)
            with answers.cond:
                acks, dup, err = (answers.acks - before[0], answers.duplicates - before[1],
                                  answers.errors - before[2])
            figures = DayFigures(n, date, len(traffic.inputs), len(traffic.passages), wall,
                                 generate_s, rss, peak, journal_bytes(state_dir), size, files,
                                 len(snapshot), acks, dup, err, missing, latencies)
            days.append(figures)
            print(row(figures), flush=True)
            if proc.poll() is not None:
                raise SystemExit(f"the daemon exited ({proc.returncode}) during day {n}")
    finally:
        for entity in reversed(declared):
            entity.undeclare()
    if answers.reasons:
        for reason, count in answers.reasons.most_common(5):
            print(f"  rejected {count}: {reason}")
    return days


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--days", type=int, default=30, help="simulated service days (default 30)")
    parser.add_argument("--speed", default="asap",
                        help="'asap' (as fast as the acks allow, default) or X times real time")
    parser.add_argument("--start", type=dt.date.fromisoformat, default=DEMO_DAY,
                        help=f"first service day (default {DEMO_DAY})")
    parser.add_argument("--seed", type=int, default=0, help="day N is generated with seed + N")
    parser.add_argument("--probes", type=int, default=20,
                        help="passages per day timed alone, publish to mu field (default 20)")
    parser.add_argument("--max-in-flight", type=int, default=64,
                        help="inputs without an answer at most (default 64)")
    parser.add_argument("--timeout", type=float, default=60.0,
                        help="seconds to wait for answers before giving up (default 60)")
    parser.add_argument("--state-dir", type=Path, default=None,
                        help="keep the daemon's state here (must be empty or absent; default: a "
                        "temporary directory, removed at the end)")
    parser.add_argument("--daemon-env", action="append", default=[], metavar="KEY=VALUE",
                        help="environment of the daemon, e.g. LUBTWIN_SNAPSHOT_EVERY=500 (repeat)")
    parser.add_argument("--daemon-arg", action="append", default=[], metavar="ARG",
                        help="extra daemon argument, e.g. --daemon-arg=--reorder-window=60 (repeat)")
    parser.add_argument("--rss-growth", type=float, default=Targets.rss_growth,
                        help="largest RSS growth after day 2 (share, default 0.10)")
    parser.add_argument("--size-growth", type=float, default=Targets.size_growth,
                        help="largest size growth over the last third of the days (share, default 0.10)")
    parser.add_argument("--latency-factor", type=float, default=Targets.latency_factor,
                        help="largest late p99 over early p99 (factor, default 1.5; plus 2 ms)")
    args = parser.parse_args(argv)
    if args.days < 1:
        parser.error("--days must be at least 1")
    if args.max_in_flight < 1:
        parser.error("--max-in-flight must be at least 1")
    if args.speed == "asap":
        args.speed = None
    else:
        try:
            args.speed = float(args.speed)
        except ValueError:
            parser.error(f"--speed is 'asap' or a positive number, got {args.speed!r}")
        if not args.speed > 0:
            parser.error(f"--speed must be positive, got {args.speed}")
    try:
        parse_env(args.daemon_env)
    except ValueError as exc:
        parser.error(str(exc))
    targets = Targets(args.rss_growth, args.size_growth, args.latency_factor)
    pace = "as fast as the acks allow" if args.speed is None else f"at {args.speed:g}x real time"
    print(f"soak: {args.days} service days of line {LINE} from {args.start}, {pace} "
          f"(at most {args.max_in_flight} in flight), journal and MCAP log on, cpus={os.cpu_count()}"
          + (f"; daemon env {' '.join(args.daemon_env)}" if args.daemon_env else "")
          + (f"; daemon args {' '.join(args.daemon_arg)}" if args.daemon_arg else ""), flush=True)
    started = time.perf_counter()
    if args.state_dir is not None:
        state_dir = args.state_dir.resolve()
        if state_dir.exists() and any(state_dir.iterdir()):
            parser.error(f"--state-dir {state_dir} is not empty: give a new or empty directory")
        state_dir.mkdir(parents=True, exist_ok=True)
        days = run(args, state_dir)
    else:
        tmp = Path(tempfile.mkdtemp(prefix="lubtwin-soak-"))
        try:
            days = run(args, tmp / "state")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    total = time.perf_counter() - started
    events = sum(d.events for d in days)
    send = sum(d.wall_s for d in days)
    print(f"{len(days)} days, {events} events in {total / 60:.1f} min wall ({send / 60:.1f} min "
          f"sending: {events / send:.0f} events/s overall)")
    verdicts = judge(days, targets)
    for verdict in verdicts:
        print(verdict.line())
    return 1 if any(v.ok is False for v in verdicts) else 0


if __name__ == "__main__":
    sys.exit(main())
