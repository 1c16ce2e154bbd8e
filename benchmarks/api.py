"""REST API latency on the demo line, through a real uvicorn server on loopback.

Starts a daemon in this process (Zenoh on a loopback port, journal in a temporary folder),
loads a morning of demo traffic into it, serves the API with uvicorn and measures over HTTP:

1. what-if latency for 24 hours of demo-line traffic with one override (T1-C4-1 giving 3 g a
   shot on every second train): warm (the baseline cached, as for repeated questions on
   the same state), cold (baseline computed too), and warm while events arrive at
   ``--rate`` passages per second;
2. state-query latency: line summary, per-curve summaries, a curve's mu as JSON, a whole
   rail as binary float32, the last event, the lubricator list.

Targets: what-if p95 <= 250 ms, state query p95 <= 10 ms.
Run: ``.venv/bin/python benchmarks/api.py [--whatifs 30] [--queries 200] [--rate 10]``.
"""

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.workload import demo_traffic  # noqa: E402
from schemas.loading import load_line  # noqa: E402
from services.api import ApiServer, LocalSource, create_app  # noqa: E402
from services.bus.ports import free_loopback_port  # noqa: E402
from services.bus.settings import ZenohSettings  # noqa: E402
from services.core.inputs import passage_event  # noqa: E402
from services.daemon.daemon import Daemon  # noqa: E402
from services.daemon.settings import DaemonSettings  # noqa: E402
from twin.events import Passage  # noqa: E402

OVERRIDE = {"T1-C4-1": {"dose_g": 3.0, "every_n_trains": 2}}





def submit(daemon: Daemon, groups: list[tuple[Passage, list[bytes]]], rate: float = 0.0) -> None:
    next_at = time.perf_counter()
    for passage, dispenses in groups:
        for payload in dispenses:
            daemon.submit("demo", "dispense", payload)
        daemon.submit("demo", "passage", passage_event(passage).model_dump_json().encode())
        if rate:
            next_at += 1.0 / rate
            time.sleep(max(0.0, next_at - time.perf_counter()))


def timed(http: httpx2.Client, method: str, url: str, **kwargs: Any) -> float:
    start = time.perf_counter()
    response = http.request(method, url, **kwargs)
    elapsed = (time.perf_counter() - start) * 1000.0
    if response.status_code != 200:
        raise SystemExit(f"{method} {url}: {response.status_code} {response.text[:300]}")
    return elapsed


def report(name: str, ms: list[float], target_ms: float | None = None) -> bool:
    p50, p95 = np.percentile(ms, [50, 95])
    met = target_ms is None or p95 <= target_ms
    verdict = "" if target_ms is None else f"   target p95 <= {target_ms:g} ms: {'met' if met else 'NOT met'}"
    print(f"  {name:<46} n={len(ms):<4} p50 {p50:7.2f} ms   p95 {p95:7.2f} ms{verdict}")
    return met


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--whatifs", type=int, default=30, help="warm what-ifs measured")
    parser.add_argument("--cold", type=int, default=5, help="cold what-ifs measured")
    parser.add_argument("--queries", type=int, default=200, help="requests per state query")
    parser.add_argument("--preload", type=int, default=150, help="passages applied first")
    parser.add_argument("--rate", type=float, default=10.0, help="passages/s during the load run")
    args = parser.parse_args()
    groups = demo_traffic(args.preload + 400)
    with tempfile.TemporaryDirectory() as state_dir:
        settings = DaemonSettings(
            state_dir=Path(state_dir),
            zenoh=ZenohSettings(
                listen=(f"tcp/127.0.0.1:{free_loopback_port()}",), multicast_scouting=False
            ),
        )
        daemon = Daemon(settings, [load_line("demo")])
        server = ApiServer(create_app(LocalSource(daemon), open_source=False), "127.0.0.1", 0)
        server.start()
        daemon.start()
        try:
            submit(daemon, groups[: args.preload])
            while daemon.lines["demo"].handler.counters.passages_applied < args.preload:
                time.sleep(0.01)
            ok = run(server.url, daemon, groups[args.preload :], args)
        finally:
            server.stop()
            daemon.stop()
    sys.exit(0 if ok else 1)


def run(url: str, daemon: Daemon, later: list[tuple[Passage, list[bytes]]], args: argparse.Namespace) -> bool:
    whatif = "/v1/lines/demo/whatif"
    body = {"horizon": {"type": "hours", "hours": 24}, "overrides": OVERRIDE}
    with httpx2.Client(base_url=url, timeout=60.0) as http:
        answer = http.post(whatif, json=body).json()
        print(f"API benchmark, demo line, cpus={os.cpu_count()}, state after {args.preload} passages")
        print(f"  what-if: 24 h of traffic from the watermark = {answer['horizon']['passages']} passages "
              f"({answer['horizon']['per_track']}), override {OVERRIDE}, re-run {answer['rerun_tracks']}")
        warm = [timed(http, "POST", whatif, json=body) for _ in range(args.whatifs)]
        # a horizon a quarter of an hour shorter holds other passages: no cached baseline
        shorter = [{**body, "horizon": {"type": "hours", "hours": 24 - 0.25 * (k + 1)}}
                   for k in range(args.cold)]
        cold = [timed(http, "POST", whatif, json=ask) for ask in shorter]
        feeder = threading.Thread(target=submit, args=(daemon, later, args.rate), daemon=True)
        feeder.start()
        loaded = [timed(http, "POST", whatif, json=body) for _ in range(args.whatifs)]
        queries = {
            "GET state (line summary)": "/v1/lines/demo/state",
            "GET state/curves?track=T1": "/v1/lines/demo/state/curves?track=T1",
            "GET fields C4 mu, JSON (320 values)":
                "/v1/lines/demo/state/fields/T1/right?start_m=690&end_m=1010&quantity=mu",
            "GET fields whole rail, binary (5600 values)":
                "/v1/lines/demo/state/fields/T1/right?quantity=mu&format=binary",
            "GET state/last-event": "/v1/lines/demo/state/last-event",
            "GET lubricators": "/v1/lines/demo/lubricators",
        }
        measured = {
            name: [timed(http, "GET", path) for _ in range(args.queries)]
            for name, path in queries.items()
        }
        applied = daemon.lines["demo"].handler.counters.passages_applied
    ok = report("what-if, baseline cached", warm, 250.0)
    report("what-if, cold (baseline computed too)", cold)
    ok &= report(f"what-if, cached, events at {args.rate:g} passages/s", loaded, 250.0)
    print(f"  (the twin applied {applied} passages by the end; the what-ifs never changed it)")
    for name, ms in measured.items():
        ok &= report(name, ms, 10.0)
    return ok


if __name__ == "__main__":
    main()
