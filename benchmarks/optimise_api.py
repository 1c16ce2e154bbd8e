"""The optimiser as an API job: its wall time, and how the API answers while it runs.

Starts a daemon (real Zenoh on loopback) with the REST API in this process on a free port,
sends the first passages of a demo day, then POSTs an optimisation of the demo line (all its
lubricators) over ``--hours`` of traffic and polls it to done. Meanwhile a client asks
``GET /v1/lines/demo/state`` and ``GET /v1/lines/demo/lubricators`` back to back; their
latencies while the job runs are printed beside the same requests with no job running.

Run: ``.venv/bin/python benchmarks/optimise_api.py [--hours 24] [--processes 2]``.
"""

import argparse
import datetime as dt
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx2
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from schemas.loading import load_line  # noqa: E402
from services.api import ApiServer, ApiSettings, LocalSource, create_app  # noqa: E402
from services.bus.ports import free_loopback_port  # noqa: E402
from services.bus.settings import ZenohSettings  # noqa: E402
from services.core.inputs import dispense_event, passage_event  # noqa: E402
from services.daemon.daemon import Daemon  # noqa: E402
from services.daemon.settings import DaemonSettings  # noqa: E402
from twin.controllers import controller_dispenses  # noqa: E402
from twin.line_model import LineModel  # noqa: E402
from twin.model import TwinModel  # noqa: E402
from twin.traffic import passages_for_day  # noqa: E402

PATHS = ("/v1/lines/demo/state", "/v1/lines/demo/lubricators")


def latencies(http: httpx2.Client, until: threading.Event | None, count: int) -> list[float]:
    """Seconds per GET of PATHS, back to back: ``count`` of them, or until ``until`` is set."""
    out: list[float] = []
    while (until is None and len(out) < count) or (until is not None and not until.is_set()):
        started = time.perf_counter()
        got = http.get(PATHS[len(out) % len(PATHS)])
        got.raise_for_status()
        out.append(time.perf_counter() - started)
    return out


def figures(name: str, values: list[float]) -> str:
    ms = sorted(v * 1000.0 for v in values)
    p95 = ms[min(len(ms) - 1, int(0.95 * len(ms)))]
    return (f"{name:<22} {len(ms):>6} GETs  median {statistics.median(ms):7.1f} ms  "
            f"p95 {p95:7.1f} ms  max {ms[-1]:7.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, default=24.0, help="horizon (h of traffic)")
    parser.add_argument("--processes", type=int, default=2, help="the optimiser's processes")
    parser.add_argument("--morning", type=int, default=20, help="passages sent before")
    args = parser.parse_args()

    port = free_loopback_port()
    key = "bench-key-0123456789abcdef0123456789abcdef"
    with tempfile.TemporaryDirectory() as state_dir:
        zenoh_settings = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
        daemon = Daemon(DaemonSettings(state_dir=Path(state_dir), zenoh=zenoh_settings,
                                       command_key=key), [load_line("demo")])
        api = ApiSettings(optimise_processes=args.processes, optimise_max_hours=336.0)
        server = ApiServer(create_app(LocalSource(daemon), api, open_source=False),
                           "127.0.0.1", free_loopback_port())
        server.start()
        daemon.start()
        client = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
        try:
            line = LineModel(load_line("demo"))
            model = TwinModel(line)
            with zenoh.open(client.zenoh_config()) as session:
                for passage in passages_for_day(line, dt.date(2026, 12, 14))[:args.morning]:
                    dispenses = controller_dispenses(model, passage)
                    model.apply_passage(passage, dispenses)
                    for dispense in dispenses:
                        session.put("lubtwin/demo/events/dispense",
                                    dispense_event(dispense).model_dump_json())
                    session.put("lubtwin/demo/events/passage",
                                passage_event(passage).model_dump_json())
                time.sleep(1.0)
            with httpx2.Client(base_url=server.url, timeout=60.0) as http:
                idle = latencies(http, None, 200)
                done = threading.Event()
                busy: list[float] = []
                asker = threading.Thread(
                    target=lambda: busy.extend(latencies(http, done, 0)), name="asker")
                started = time.perf_counter()
                job = http.post("/v1/lines/demo/optimise",
                                json={"horizon": {"type": "hours", "hours": args.hours}}).json()
                asker.start()
                while True:
                    now = http.get(f"/v1/lines/demo/optimise/{job['id']}").json()
                    if now["status"] not in ("queued", "running"):
                        break
                    time.sleep(0.2)
                wall = time.perf_counter() - started
                done.set()
                asker.join()
        finally:
            server.stop()
            daemon.stop()
    result = now.get("result") or {}
    print(f"optimisation of the demo line ({len(line.lubricators)} lubricators), "
          f"{args.hours:g} h, {args.processes} processes, through the API: {now['status']} "
          f"in {wall:.1f} s (optimiser {result.get('elapsed_s', float('nan')):.1f} s, "
          f"{result.get('runs', 0)} what-if runs, {result.get('horizon', {}).get('passages', 0)} "
          "passages)")
    if now["status"] != "done":
        print(f"  {now['message']}")
    print(figures("idle", idle))
    print(figures("while it runs", busy))


if __name__ == "__main__":
    main()
