"""Assimilating one reading on the demo line: the ensemble update and the handler's whole answer.

A handler of the demo line with the assimilation ensemble (default 16 members) takes the
first passages of a demo day, then friction readings one at a time, each at a place of a
curve's outer rail where the members differ, timed at the newest event (no roll-back). Two
figures per reading:

1. ``twin.assimilation.assimilate`` alone (settle, members' predictions, localised update,
   the twin's shift, the ledger);
2. ``TwinHandler.handle_raw`` of the reading's JSON (parse, admit, place, residual, update,
   the corrected track's fields) and then the track's fields with the members' p10/p50/p90
   (``current_fields``): what the daemon publishes for it, the spread after the fields.

With the parameter update on (the default ``parameters.ensemble.parameter_gain`` 0.2;
``--parameter-gain 0`` turns it off), each reading also updates its track's members'
parameters and rebuilds their kernels; the count of readings that moved them is printed.

Target (issue 13): p95 <= 50 ms for assimilating one reading.
Run: ``.venv/bin/python benchmarks/assimilation.py [--members 16] [--passages 150] [--readings 200]
[--parameter-gain G]``.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.workload import demo_traffic  # noqa: E402
from schemas.line import LineConfig  # noqa: E402
from schemas.loading import load_line  # noqa: E402
from schemas.measurements import FrictionReading  # noqa: E402
from services.core.handler import TwinHandler  # noqa: E402
from services.core.inputs import passage_event  # noqa: E402
from twin.assimilation import assimilate  # noqa: E402
from twin.ensemble import with_members  # noqa: E402
from twin.line_model import LineModel  # noqa: E402
from twin.model import TwinModel  # noqa: E402


def places(handler: TwinHandler, rng: np.random.Generator, n: int) -> list[tuple[str, str, float]]:
    """(track, rail, chainage) of curve outer rails where the members differ, drawn at random."""
    model = handler.model
    assert model.ensemble is not None
    found = []
    for track, geometry in model.line.geometry.items():
        for rail in ("left", "right"):
            differ = np.ptp(model.ensemble.rail_mg[(track, rail)], axis=0) > 0.0
            found += [(track, rail, (int(i) + 0.5) * geometry.dx_m) for i in np.flatnonzero(differ)]
    picks = rng.choice(len(found), size=n, replace=len(found) < n)
    return [found[int(i)] for i in picks]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--members", type=int, default=16)
    parser.add_argument("--passages", type=int, default=150)
    parser.add_argument("--readings", type=int, default=200)
    parser.add_argument("--parameter-gain", type=float, default=None,
                        help="parameters.ensemble.parameter_gain (default: the config's, 0.2)")
    args = parser.parse_args()
    raw = with_members(load_line("demo"), args.members).model_dump()
    if args.parameter_gain is not None:
        raw["parameters"]["ensemble"]["parameter_gain"] = args.parameter_gain
    line = LineModel(LineConfig.model_validate(raw))
    handler = TwinHandler(TwinModel(line))
    for passage, dispenses in demo_traffic(args.passages):
        for payload in dispenses:
            handler.handle_raw("dispense", payload)
        handler.handle_raw("passage", passage_event(passage).model_dump_json().encode())
    rng = np.random.default_rng(1)
    alone, whole, used, moved = [], [], 0, 0
    for k, (track, rail, chainage) in enumerate(places(handler, rng, args.readings)):
        body = {
            "kind": "friction", "event_id": f"bench-{k}", "time_ns": handler.watermark_ns + 1,
            "track": track, "rail": rail, "chainage_m": chainage, "interface": "gauge_face",
            "mu": float(rng.uniform(0.15, 0.4)), "sigma": 0.02, "instrument": "hand_tribometer",
        }
        reading = FrictionReading.model_validate(body)
        scratch = TwinModel.restore(line, handler.model.snapshot()) if k < 20 else None
        if scratch is not None:  # the update alone, on a copy (the handler's run stays as it is)
            start = time.perf_counter()
            analysis = assimilate(scratch, reading)
            alone.append(time.perf_counter() - start)
            moved += analysis is not None and analysis.parameters_moved
        start = time.perf_counter()
        out = handler.handle_raw("measurement", json.dumps(body).encode())
        handler.current_fields(track)  # the spread, as the daemon publishes it after the fields
        whole.append(time.perf_counter() - start)
        used += bool(out.fields)
    a50, a95 = np.percentile(np.array(alone) * 1e3, [50, 95])
    w50, w95 = np.percentile(np.array(whole) * 1e3, [50, 95])
    gain = line.params.ensemble.parameter_gain
    print(f"assimilation benchmark, demo line, {args.members} members, after {args.passages} "
          f"passages, parameter update {'on, gain ' + str(gain) if gain > 0 else 'off'}, "
          f"cpus={os.cpu_count()}, load {os.getloadavg()[0]:.1f}")
    print(f"  assimilate() alone over {len(alone)} readings ({moved} moved the parameters): "
          f"p50 {a50:.2f} ms   p95 {a95:.2f} ms")
    print(f"  handler answer and spread (parse .. residual .. update .. fields, p10/p50/p90) over "
          f"{len(whole)} readings ({used} corrected the state): p50 {w50:.2f} ms   "
          f"p95 {w95:.2f} ms   target p95 <= 50 ms: {'met' if w95 <= 50.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
