"""What a daemon's journal snapshot costs, in CPU time: the worker's capture and the encoding.

Feeds demo traffic through one handler (the daemon's, with ``--ensemble-members`` members)
and every ``--every`` events takes a snapshot as the daemon does: ``capture_handler`` (on the
worker: the passage path waits for it) and then the encoding into a file (on the snapshot
thread: it competes for the interpreter lock and the cores). Times are CPU seconds of this
thread (``time.thread_time``), so a loaded machine moves them less than wall-clock times;
the median and max over the snapshots are printed with the load average.
``LUBTWIN_BENCH_ROOT=/path/to/checkout`` measures that checkout's code (an older main).
Run: ``.venv/bin/python benchmarks/snapshot.py [--passages 600] [--every 1000]
[--ensemble-members 16]``.
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(os.environ.get("LUBTWIN_BENCH_ROOT") or Path(__file__).resolve().parents[1])
sys.path.insert(0, str(ROOT))

from benchmarks.workload import demo_traffic  # noqa: E402
from schemas.loading import load_line  # noqa: E402
from services.core.handler import TwinHandler  # noqa: E402
from services.core.inputs import passage_event  # noqa: E402
from services.core.state_codec import capture_handler  # noqa: E402
from twin.ensemble import with_members  # noqa: E402
from twin.line_model import LineModel  # noqa: E402
from twin.model import TwinModel  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--passages", type=int, default=600)
    parser.add_argument("--every", type=int, default=1000, help="events between snapshots")
    parser.add_argument("--ensemble-members", type=int, default=16)
    args = parser.parse_args()
    line = LineModel(with_members(load_line("demo"), args.ensemble_members))
    handler = TwinHandler(TwinModel(line))
    capture_ms: list[float] = []
    encode_ms: list[float] = []
    sizes: list[int] = []
    events = 0
    with tempfile.TemporaryDirectory() as tmp:
        target = Path(tmp) / "snapshot"
        for passage, dispenses in demo_traffic(args.passages):
            for payload in dispenses:
                handler.handle_raw("dispense", payload)
            handler.handle_raw("passage", passage_event(passage).model_dump_json().encode())
            events += 1 + len(dispenses)
            if events < args.every:
                continue
            events = 0
            handler.current_fields(passage.track)  # the daemon's spread: members flushed
            start = time.thread_time()
            captured = capture_handler(handler)
            capture_ms.append((time.thread_time() - start) * 1e3)
            start = time.thread_time()
            with open(target, "wb") as file:
                write_to = getattr(captured, "write_to", None)  # older checkouts: bytes
                if write_to is not None:
                    write_to(file)
                else:
                    file.write(captured.to_bytes())
                file.flush()
                os.fsync(file.fileno())
            encode_ms.append((time.thread_time() - start) * 1e3)
            sizes.append(target.stat().st_size)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"snapshot cost, {ROOT}, demo line, {args.ensemble_members} members, "
          f"{args.passages} passages, a snapshot every {args.every} events, load average {load}")
    if not capture_ms:
        print("  no snapshot taken: more passages, or a smaller --every")
        return
    print(f"  {len(capture_ms)} snapshots, {sizes[0] / 1e6:.1f} to {sizes[-1] / 1e6:.1f} MB")
    print(f"  worker's capture (CPU): median {np.median(capture_ms):.1f} ms, max {max(capture_ms):.1f} ms")
    print(f"  encoding into a file (CPU): median {np.median(encode_ms):.1f} ms, "
          f"max {max(encode_ms):.1f} ms")


if __name__ == "__main__":
    main()
