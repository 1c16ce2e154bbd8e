"""What a simulation runs: its passages per track and which of them get grease (seed 000 §3).

``trains`` forward passages per track of the first consist of its traffic run (or the one
asked for), entering a fixed reference day's first service period every shortest headway
(plus the run's offset); grease from the controllers on every passage (``all``) or on the
first of each track (``first``).
"""

import datetime as dt
from typing import Literal

from twin.controllers import controller_dispenses
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import TwinModel

Lubricate = Literal["all", "first"]


SCENARIOS: tuple[Lubricate, ...] = ("all", "first")


REFERENCE_DAY = dt.date(2025, 1, 6)
"""Service day the simulated passages run on (a fixed day: outputs are reproducible)."""


NS_PER_S = 1_000_000_000


class SimulationError(ValueError):
    """A simulation that cannot run as asked; the message says what was wrong and expected."""


def consist_for_track(line: LineModel, track: str, consist: str | None = None) -> str:
    """Pick the consist run on ``track``: ``consist``, else the first of its traffic run.

    A track without a traffic run gets the line's first consist.
    """
    known = [c.id for c in line.config.consists]
    if consist is not None:
        if consist not in known:
            raise SimulationError(f"unknown consist {consist!r}: expected one of {known}")
        return consist
    for run in line.config.traffic.runs:
        if run.track == track:
            return run.consists[0]
    return known[0]


def plan_passages(
    line: LineModel, trains: int, consist: str | None = None
) -> dict[str, list[Passage]]:
    """``trains`` forward passages per track, entering every shortest headway (SPEC §3)."""
    if trains < 1:
        raise SimulationError(f"--trains must be at least 1, got {trains}")
    pattern = line.config.traffic
    zone = pattern.zone
    first_period = min(pattern.periods, key=lambda p: p.start)
    start = dt.datetime.combine(REFERENCE_DAY, first_period.start, tzinfo=zone)
    headway = dt.timedelta(minutes=min(p.headway_min for p in pattern.periods))
    plans: dict[str, list[Passage]] = {}
    for track in line.geometry:
        consist_id = consist_for_track(line, track, consist)
        offset_min = next((r.offset_min for r in pattern.runs if r.track == track), 0.0)
        run_time_s = line.contact(track, "forward", consist_id).speed.run_time_s
        passages = []
        for k in range(trains):
            entry = start + dt.timedelta(minutes=offset_min) + k * headway
            entry_ns = int(round(entry.timestamp())) * NS_PER_S
            train = f"{track}-sim-{k + 1:04d}"
            passages.append(
                Passage(
                    event_id=f"{line.id}/simulate/{train}",
                    track=track,
                    consist=consist_id,
                    train_id=train,
                    entry_time_ns=entry_ns,
                    exit_time_ns=entry_ns + int(round(run_time_s * NS_PER_S)),
                    direction="forward",
                )
            )
        plans[track] = passages
    return plans


def scenario_dispenses(
    model: TwinModel, passage: Passage, index_on_track: int, lubricate: Lubricate
) -> list[Dispense]:
    """Dispenses of a passage by the controllers: all passages, or the first of each track."""
    if lubricate == "first" and index_on_track > 0:
        return []
    return controller_dispenses(model, passage)

