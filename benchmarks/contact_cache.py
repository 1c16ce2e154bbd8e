"""Memory of the contact cache per km of track after a day of measured speeds, capped or not.

The demo line's day (``generate_day``, seed 7) with every train reporting its measured mean
speed (``measured_speed_share=1``: the run-time spread then spreads the passages over the
2 % speed bins, ``twin.line_model.SPEED_BIN``) is generated once and replayed through a
``TwinHandler`` on a fresh line for each cap: unbounded (the cache before issue 18), the
default ``CONTACT_CACHE_BYTES`` and the caps given. Printed per cap: the bytes of the cached
contacts' arrays (``twin.contact_cache.contact_nbytes``: kept nominal bins + LRU bins) per km
of track (each track counts), the evictions, the wall time of the replay, and whether the
end snapshot's bytes equal the unbounded run's (they must: the script exits 1 otherwise).

``--km KM``: instead of the demo, a synthetic double-track line of KM km
(``tests/services/daemon/fleet_rig.line_config``, as ``benchmarks/fleet.py``: a train every 10
minutes per track from 05:00 to 23:00), a line long enough for the default cap to evict.

Run: ``.venv/bin/python benchmarks/contact_cache.py [--cap-mib 8 0] [--seed 7] [--km 20]``.
"""

import argparse
import datetime as dt
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from schemas.line import LineConfig  # noqa: E402
from schemas.loading import load_line  # noqa: E402
from services.core.handler import TwinHandler  # noqa: E402
from services.tools.traffic_day import TrafficDay, TrafficSettings, generate_day  # noqa: E402
from twin.contact_cache import CONTACT_CACHE_BYTES, UNBOUNDED  # noqa: E402
from twin.line_model import LineModel  # noqa: E402
from twin.model import TwinModel  # noqa: E402

MIB = 2**20


def replay(config: LineConfig, traffic: TrafficDay, cap: int) -> tuple[bytes, LineModel, float]:
    """The day through a handler on a fresh line with ``cap``: snapshot, line, seconds."""
    line = LineModel(config, contact_cache_bytes=cap)
    handler = TwinHandler(TwinModel(line))
    start = time.perf_counter()
    for record in traffic.inputs:
        handler.handle_raw(record.kind, record.payload, record.topic)  # type: ignore[arg-type]
    return handler.snapshot(), line, time.perf_counter() - start


def main() -> int:
    """Print the table; 1 if a capped run's snapshot differs from the unbounded one's."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cap-mib", type=float, nargs="*", default=[8.0, 0.0])
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--km", type=float, default=None)
    args = parser.parse_args()
    if args.km is None:
        config, name = load_line("demo"), "demo"
    else:
        from tests.services.daemon.fleet_rig import line_config

        config = LineConfig.model_validate(
            line_config(1, length_m=1000.0 * args.km, hours=("05:00", "23:00")))
        name = f"synthetic {args.km:g} km"
    source = LineModel(config, contact_cache_bytes=UNBOUNDED)
    traffic = generate_day(source, dt.date(2026, 12, 14), seed=args.seed,
                           settings=TrafficSettings(measured_speed_share=1.0))
    km = sum(g.n_segments for g in source.geometry.values()) * source.dx_m / 1000.0
    print(f"{name} day, seed {args.seed}: {len(traffic.passages)} passages, all with a measured "
          f"speed; {km:.2f} km of track")
    print("| cap | cached contacts | per km of track | kept (nominal) + LRU bins | evictions "
          "| replay wall time | snapshot = unbounded |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    caps = [UNBOUNDED, CONTACT_CACHE_BYTES, *(round(c * MIB) for c in args.cap_mib)]
    reference = b""
    failed = False
    for cap in caps:
        snapshot, line, seconds = replay(config, traffic, cap)
        reference = reference or snapshot
        same = snapshot == reference
        failed |= not same
        s = line.contact_cache.sizes()
        held = s["kept_bytes"] + s["lru_bytes"] + s["pinned_bytes"]
        label = "unbounded" if cap == UNBOUNDED else f"{cap / MIB:g} MiB"
        print(f"| {label} | {held / MIB:.1f} MiB | {held / MIB / km:.1f} MiB/km "
              f"| {s['kept']} + {s['lru']} | {s['evictions']} | {seconds:.1f} s | {same} |")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
