"""Handling one field reading in the one handler: its prediction and residual, timed.

Feeds the first passages of a demo day with their shots into a handler, then readings at
times spread over the day: one after every passage (the newest state), and one placed back
an hour back inside the reorder window (the state as of its time: the track restored from the
checkpoint before it and the items after it re-applied, what a late event costs). Then, on
the whole day with the default 120 s window, readings 6 h late: far outside the window, the
state as of their time rebuilt from the reading horizon (the nearest pre-state before, the
changes after it re-applied on a scratch model), and the horizon's memory per track. Prints
p50/p95/max per case; no target is asserted here.

    .venv/bin/python benchmarks/measurements.py [--passages 120] [--readings 200]
"""

import argparse
import datetime as dt
import json
import statistics
import time

from schemas.loading import load_line
from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from twin.controllers import apply_with_controllers
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day


def friction(event_id: str, time_ns: int, chainage_m: float) -> bytes:
    """A gauge-face tribometer reading on T1's right rail."""
    return json.dumps({
        "kind": "friction", "event_id": event_id, "time_ns": time_ns, "track": "T1",
        "rail": "right", "chainage_m": chainage_m, "interface": "gauge_face", "mu": 0.2,
        "sigma": 0.02, "instrument": "hand_tribometer",
    }).encode()


def quantiles_ms(samples: list[float]) -> str:
    """p50, p95 and max of samples in s, as ms."""
    ordered = sorted(samples)
    p95 = ordered[min(len(ordered) - 1, int(0.95 * len(ordered)))]
    return f"p50 {statistics.median(ordered) * 1e3:.2f} ms, p95 {p95 * 1e3:.2f} ms, " \
           f"max {ordered[-1] * 1e3:.2f} ms ({len(ordered)} readings)"


def main() -> None:
    """Run the cases and print their figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--passages", type=int, default=120)
    parser.add_argument("--readings", type=int, default=200)
    args = parser.parse_args()
    line = LineModel(load_line("demo"))
    day = passages_for_day(line, dt.date(2026, 12, 14))[: args.passages]
    groups = apply_with_controllers(TwinModel(line), day)  # the shots the controllers fire
    handler = TwinHandler(TwinModel(line), HandlerSettings(reorder_window_s=7200.0))
    for passage, dispenses in groups:
        for d in dispenses:
            handler.handle_raw("dispense", dispense_event(d).model_dump_json().encode())
        handler.handle_raw("passage", passage_event(passage).model_dump_json().encode())
    newest = handler.watermark_ns
    length = line.geometry["T1"].n_segments * line.dx_m
    cases: dict[str, list[float]] = {"at the newest state": [], "an hour back in the window": []}
    for k in range(args.readings):
        chainage = (k * 97.3) % length
        for case, at in (("at the newest state", newest + k * 10**6),
                         ("an hour back in the window", newest - 3600 * 10**9 + k * 10**6)):
            payload = friction(f"{case[:2]}-{k}", at, chainage)
            start = time.perf_counter()
            out = handler.handle_raw("measurement", payload)
            cases[case].append(time.perf_counter() - start)
            assert out.accepted and out.residuals, out.errors
    for case, samples in cases.items():
        print(f"reading {case}: {quantiles_ms(samples)}")
    print(f"residuals kept: {len(handler.residuals)}")
    six_hours_late(line, args.readings)


def six_hours_late(line: LineModel, readings: int) -> None:
    """The whole demo day, default windows, then readings timed 6 h back (the horizon)."""
    day = passages_for_day(line, dt.date(2026, 12, 14))
    groups = apply_with_controllers(TwinModel(line), day)
    handler = TwinHandler(TwinModel(line))
    for passage, dispenses in groups:
        for d in dispenses:
            handler.handle_raw("dispense", dispense_event(d).model_dump_json().encode())
        handler.handle_raw("passage", passage_event(passage).model_dump_json().encode())
    back = handler.watermark_ns - 6 * 3600 * 10**9
    length = line.geometry["T1"].n_segments * line.dx_m
    samples = []
    for k in range(readings):  # spread over an hour: every place between two pre-states
        payload = friction(f"late-{k}", back + k * 18 * 10**9, (k * 97.3) % length)
        start = time.perf_counter()
        out = handler.handle_raw("measurement", payload)
        samples.append(time.perf_counter() - start)
        assert out.accepted and out.residuals[0].as_of == "event_time", out.errors
    print(f"reading 6 h late (reading horizon): {quantiles_ms(samples)}")
    hours = (handler.watermark_ns - groups[0][0].exit_time_ns) / 3.6e12
    for track, held in handler.horizon.tracks.items():
        items = sum(len(s.items) for s in held.segments)
        print(f"horizon {track}: {held.held_bytes / 1e6:.2f} MB estimated over {hours:.1f} h "
              f"({len(held.segments)} pre-states, {items} changes: "
              f"{held.item_bytes / 1e6:.2f} MB of them); "
              f"{held.held_bytes / 1e6 * 48 / hours:.2f} MB for 48 h at this traffic")


if __name__ == "__main__":
    main()
