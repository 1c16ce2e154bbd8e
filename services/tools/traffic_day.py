"""Traffic days: a realistic service day of passage and dispense events, as a day file.

``lubtwin traffic --config demo --date 2026-12-14 --seed 7 --out day.mcap`` writes one local
service day of the line (SPEC §3 traffic pattern, §5 events) in the day-log format of
``services.log.day_file`` (``write_day_file``): the line config, the start state (an empty twin,
or a given one), then every input in the order it would be sent.

How the day is made, deterministic for a seed (only ``random.Random(seed).random()`` is
drawn, whose sequence Python keeps stable across versions):

- **Timetable**: the traffic pattern's departures (``twin.traffic.passages_for_day``: peaks,
  off-peak and the night pause by time of day, on every run's track and direction, the
  run's consists in turn), each departure moved by a triangular jitter of up to
  ``departure_jitter_s`` (default ±60 s), rounded to the millisecond.
- **Running**: the run time of the speed profile times a factor near 1 (spread
  ``run_time_spread``, bounded to ±3 spreads); the exit time follows. A share
  (``measured_speed_share``) of the trains reports its measured mean speed over the track
  (``mean_speed_m_s``), which the twin uses to scale the profile.
- **Dispenses**: before each passage (in exit order) every lubricator of its track is asked
  what its settings make it do (``twin.controllers.fire_lubricators``, with the counters
  and reservoir of the state so far); a shot is fired while the train passes the
  lubricator — between entry and exit, at the fraction of the run where the lubricator
  stands — names the train, reports ``pulses`` (a pulses controller) or ``mass_g``, and the
  reservoir level after it (``reservoir_kg``, to 0.1 g). The passage is then applied to the
  generator's own twin, so counters and reservoirs move exactly as the replaying twin's will.
- **Sending**: a dispense is sent at its time, a passage at its exit (SPEC §5), so every
  dispense reaches the twin before its train's passage; ``log_time`` is the sending time and
  ``publish_time`` the event time. A file holds inputs only, no outputs.

A train entering before midnight and leaving after it stays in its day's file.
"""

import datetime as dt
import logging
import random
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

from services.bus.keys import LineKeys
from services.core.handler import TwinHandler
from services.core.inputs import passage_event, reported_dispense_event
from services.core.state_codec import restore_handler
from services.log.day_file import write_day_file
from services.log.reader import read_day
from services.log.records import InputRecord, StartSnapshot
from twin.controllers import fire_lubricators
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import TwinError, TwinModel
from twin.traffic import passages_between

log = logging.getLogger(__name__)

NS = 1_000_000_000
MS = 1_000_000
GENERATOR = "lubtwin traffic"


class TrafficError(ValueError):
    """A traffic day that cannot be generated as asked; the message says why."""


@dataclass(frozen=True)
class TrafficSettings:
    """How far a generated day strays from the timetable (seconds, shares)."""

    departure_jitter_s: float = 60.0
    """Largest departure delay or advance (s); triangular around the timetable."""
    run_time_spread: float = 0.03
    """Relative spread (about one standard deviation) of the run time."""
    measured_speed_share: float = 0.25
    """Share of passages that report their measured mean speed."""


@dataclass
class TrafficDay:
    """A generated day: its passages and dispenses, and the inputs in sending order."""

    line: LineModel
    day: dt.date
    seed: int
    snapshot: StartSnapshot
    passages: list[Passage]
    dispenses: list[Dispense]
    inputs: list[InputRecord]
    settings: TrafficSettings = field(default_factory=TrafficSettings)

    @property
    def metadata(self) -> dict[str, str]:
        """What the file's ``lubtwin`` metadata says about its making."""
        s = self.settings
        return {
            "generator": GENERATOR,
            "seed": str(self.seed),
            "departure_jitter_s": repr(s.departure_jitter_s),
            "run_time_spread": repr(s.run_time_spread),
            "measured_speed_share": repr(s.measured_speed_share),
            "passages": str(len(self.passages)),
            "dispenses": str(len(self.dispenses)),
        }


def start_state(line: LineModel, path: Path | None) -> TwinHandler:
    """The twin a day starts from: empty, or the state in ``path``.

    ``path`` is a day file (``.mcap``: the state it starts from) or a handler snapshot
    (``.npz``, e.g. ``snapshot.npz`` of an offline replay: the end of an earlier day).
    """
    if path is None:
        return TwinHandler(TwinModel(line))
    path = Path(path)
    try:
        if path.suffix == ".mcap":
            snapshot = read_day(path).snapshot
            if snapshot is None:
                raise TrafficError(f"{path} holds no start state")
            data = snapshot.data
        else:
            data = path.read_bytes()
        return restore_handler(line, data)
    except (OSError, ValueError, KeyError) as exc:
        raise TrafficError(f"cannot start from the state in {path}: {exc}") from None


def generate_day(
    line: LineModel,
    day: dt.date,
    *,
    seed: int = 0,
    state: TwinHandler | None = None,
    hours: tuple[dt.time, dt.time] | None = None,
    settings: TrafficSettings | None = None,
) -> TrafficDay:
    """Generate one service day of the line (module docstring); ``state`` is not changed.

    ``hours``: only the trains entering in ``[from, to)`` local time of the day.
    """
    settings = settings or TrafficSettings()
    handler = state if state is not None else TwinHandler(TwinModel(line))
    snapshot = StartSnapshot(handler.seq, handler.watermark_ns, handler.snapshot())
    # the generator's own copy: counters and reservoirs advance as the twin's will
    model = TwinModel.restore(line, handler.model.snapshot())
    zone = line.config.traffic.zone
    start = dt.datetime.combine(day, dt.time(0, 0), tzinfo=zone)
    end = start + dt.timedelta(days=1)
    if hours is not None:
        start, end = (dt.datetime.combine(day, h, tzinfo=zone) for h in hours)
        if not start < end:
            raise TrafficError(f"hours {hours[0]}-{hours[1]}: the start must be before the end")
    rng = random.Random(seed)
    passages = sorted(
        (_realised(line, p, rng, settings) for p in passages_between(line, start, end)),
        key=lambda p: (p.exit_time_ns, p.track, p.event_id),
    )
    if passages and handler.watermark_ns > min(p.entry_time_ns for p in passages):
        raise TrafficError(
            f"the start state is at {_local(handler.watermark_ns, zone)}, after the first "
            f"train of {day} enters ({_local(passages[0].entry_time_ns, zone)}): generate a "
            "later day, or start from an earlier state"
        )
    dispenses: list[Dispense] = []
    timed: list[tuple[int, int, int, InputRecord]] = []
    for passage in passages:
        fired = _fire(line, model, passage)
        model.apply_passage(passage, fired)
        dispenses.extend(fired)
        for d in fired:
            timed.append((d.time_ns, 0, len(timed), _dispense_record(line, model, d)))
        payload = passage_event(passage).model_dump_json(exclude_none=True).encode()
        record = InputRecord("passage", LineKeys(line.id).event("passage"), payload,
                             passage.exit_time_ns, passage.exit_time_ns)
        timed.append((passage.exit_time_ns, 1, len(timed), record))
    timed.sort(key=lambda t: t[:3])
    log.info("generated %s on line %s (seed %d): %d passages, %d dispenses",
             day, line.id, seed, len(passages), len(dispenses))
    return TrafficDay(line, day, seed, snapshot, passages, dispenses,
                      [t[3] for t in timed], settings)


def write_traffic_day(traffic: TrafficDay, out: Path) -> Path:
    """Write the day as a day file (``services.log.day_file.write_day_file``); its path."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_day_file(out, traffic.line.config, traffic.inputs, snapshot=traffic.snapshot,
                   day=traffic.day, metadata=traffic.metadata)
    return out


# ----- the pieces --------------------------------------------------------------------------
def _realised(line: LineModel, planned: Passage, rng: random.Random,
              settings: TrafficSettings) -> Passage:
    """A timetabled passage as it ran: jittered departure, run time, maybe measured speed."""
    jitter_s = (rng.random() + rng.random() - 1.0) * settings.departure_jitter_s
    spread = (rng.random() + rng.random() + rng.random() - 1.5) / 0.5  # within ±3
    measured = rng.random() < settings.measured_speed_share
    nominal = line.contact(planned.track, planned.direction, planned.consist).speed
    run_time_s = nominal.run_time_s * (1.0 + settings.run_time_spread * spread)
    entry_ns = planned.entry_time_ns + round(jitter_s * 1000) * MS
    exit_ns = entry_ns + round(run_time_s * 1000) * MS
    speed = round(nominal.length_m / run_time_s, 2) if measured else None
    return replace(planned, entry_time_ns=entry_ns, exit_time_ns=exit_ns, mean_speed_m_s=speed)


def _fire(line: LineModel, model: TwinModel, passage: Passage) -> list[Dispense]:
    try:
        return fire_lubricators(model, passage)
    except TwinError as exc:
        raise TrafficError(f"the traffic pattern of line {line.id} runs a train the line "
                           f"cannot take: {exc}") from None


def _dispense_record(line: LineModel, model: TwinModel, dispense: Dispense) -> InputRecord:
    event = reported_dispense_event(dispense, model.settings[dispense.lubricator])
    payload = event.model_dump_json(exclude_none=True).encode()
    return InputRecord("dispense", LineKeys(line.id).event("dispense"), payload,
                       dispense.time_ns, dispense.time_ns)


def _local(time_ns: int, zone: dt.tzinfo) -> str:
    return dt.datetime.fromtimestamp(time_ns / NS, tz=zone).isoformat(timespec="seconds")


# ----- figures for the report --------------------------------------------------------------
def describe(traffic: TrafficDay) -> list[str]:
    """Short lines about a generated day, for the command's report."""
    zone = traffic.line.config.traffic.zone
    per_track = Counter(p.track for p in traffic.passages)
    measured = sum(p.mean_speed_m_s is not None for p in traffic.passages)
    grease_g = sum(d.mass_g for d in traffic.dispenses)
    lines = [
        f"{len(traffic.passages)} passages ("
        + ", ".join(f"{t} {n}" for t, n in sorted(per_track.items()))
        + f"; {measured} with a measured mean speed), {len(traffic.dispenses)} dispenses "
        f"({grease_g:.1f} g)",
    ]
    if traffic.passages:
        first = min(p.entry_time_ns for p in traffic.passages)
        last = max(p.exit_time_ns for p in traffic.passages)
        lines.append(f"first train enters {_local(first, zone)}, last leaves {_local(last, zone)}")
    return lines
