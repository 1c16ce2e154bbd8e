"""CPU per passage the members' own top of rail adds, in process, on the demo line.

The demo line's curve 4 has a top-of-rail unit (T1-C4-1), so its members' top of rail holds
product and every T1 passage runs the tread kernel once per member and rail. The same
passages (with their dispenses) go through a ``TwinHandler`` with the ensemble on, its
members' top of rail on and off (``parameters.ensemble.tor_members``), alternately, so both
see the same load; after each passage both spreads are computed (the daemon's publication,
``Ensemble.flush``), so the members' queued work is in the figure. The machine's load average
is printed with the figures. A difference of two runs is noisy on a shared machine, so the
CPU spent inside the members' top-of-rail code itself (``TorMembers`` advance, deposit,
spread, pre-state blocks and restores, timed around each call) is printed too. Run:
``.venv/bin/python benchmarks/tor_members.py [--passages 300] [--members 16] [--rounds 3]``.
"""

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.workload import demo_traffic  # noqa: E402
from schemas.line import LineConfig  # noqa: E402
from schemas.loading import load_line  # noqa: E402
from services.core.handler import HandlerSettings, TwinHandler  # noqa: E402
from services.core.inputs import passage_event  # noqa: E402
from twin.ensemble import with_members  # noqa: E402
from twin.line_model import LineModel  # noqa: E402
from twin.model import TwinModel  # noqa: E402
from twin.tor_members import TorMembers  # noqa: E402

INSIDE = [0.0]
"""CPU seconds spent inside the timed ``TorMembers`` methods (``timed``)."""


def timed(name: str) -> None:
    """Wrap ``TorMembers.<name>`` to add its CPU time to ``INSIDE`` (not nested)."""
    original = getattr(TorMembers, name)

    def wrapper(self: TorMembers, *args: object, **kwargs: object) -> object:
        start = time.process_time()
        try:
            return original(self, *args, **kwargs)
        finally:
            INSIDE[0] += time.process_time() - start

    setattr(TorMembers, name, wrapper)


def line(members: int, tor: bool) -> LineModel:
    raw = with_members(load_line("demo"), members).model_dump()
    raw["parameters"]["ensemble"]["tor_members"] = tor
    return LineModel(LineConfig.model_validate(raw))


def cpu_per_passage(model_line: LineModel, traffic: list, tracks: list[str]) -> float:  # type: ignore[type-arg]
    """CPU seconds per passage of the handler over ``traffic``, spreads read after each."""
    handler = TwinHandler(TwinModel(model_line), HandlerSettings())
    start = time.process_time()
    for passage, dispenses in traffic:
        for body in dispenses:
            handler.handle_raw("dispense", body)
        handler.handle_raw("passage", passage_event(passage).model_dump_json().encode())
        handler.current_fields(passage.track)  # both spreads (the daemon's once per batch)
    return (time.process_time() - start) / len(traffic)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--passages", type=int, default=300)
    parser.add_argument("--members", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    traffic = demo_traffic(args.passages)
    lines = {tor: line(args.members, tor) for tor in (False, True)}
    tracks = sorted(lines[True].geometry)
    cpu_per_passage(lines[True], traffic[:20], tracks)  # warm the JIT and the contact cache
    cpu_per_passage(lines[False], traffic[:20], tracks)
    figures: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.rounds):
        for tor in (False, True):
            figures[tor].append(cpu_per_passage(lines[tor], traffic, tracks))
    for name in ("advance", "deposit", "spread", "mu", "held", "restore", "settle_rows"):
        timed(name)
    INSIDE[0] = 0.0
    inside = []
    for _ in range(args.rounds):
        INSIDE[0] = 0.0
        cpu_per_passage(lines[True], traffic, tracks)
        inside.append(INSIDE[0] / len(traffic))
    off, on = min(figures[False]), min(figures[True])
    print(f"members' top of rail, demo line, {args.members} members, {args.passages} passages, "
          f"{args.rounds} alternating rounds, load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"  CPU per passage (best round): top of rail off {1000 * off:.2f} ms, on {1000 * on:.2f} ms, "
          f"added {1000 * (on - off):.2f} ms")
    print("  every round (ms): off " + ", ".join(f"{1000 * x:.2f}" for x in figures[False])
          + "; on " + ", ".join(f"{1000 * x:.2f}" for x in figures[True]))
    print("  CPU inside the members' top-of-rail code per passage (ms): "
          + ", ".join(f"{1000 * x:.2f}" for x in inside)
          + " (the spread after every passage; the daemon reads it once per batch)")


if __name__ == "__main__":
    main()
