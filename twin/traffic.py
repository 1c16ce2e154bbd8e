"""The traffic pattern as a generator of passages (SPEC §3).

A service day is a local day in the line's time zone. In each headway period every run sends
a train every ``headway_min`` minutes from the period start (plus the run's offset); consists
alternate in the order the run lists them. A passage enters at its departure time and exits
after the run time of its speed profile; passages come out sorted by exit time, the order
the twin applies them in.
"""

import datetime as dt
from dataclasses import dataclass

from twin.events import Passage
from twin.line_model import LineModel

NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class _Departure:
    entry_ns: int
    track: str
    direction: str
    consist: str
    run: int
    number: int


def passages_between(line: LineModel, start: dt.datetime, end: dt.datetime) -> list[Passage]:
    """Passages entering their track in ``[start, end)`` (aware datetimes), by exit time."""
    if start.tzinfo is None or end.tzinfo is None:
        raise ValueError("start and end must be timezone-aware datetimes")
    pattern = line.config.traffic
    zone = pattern.zone
    departures: list[_Departure] = []
    day = start.astimezone(zone).date() - dt.timedelta(days=1)
    last_day = end.astimezone(zone).date()
    while day <= last_day:
        for run_index, run in enumerate(pattern.runs):
            number = 0
            for period in sorted(pattern.periods, key=lambda p: p.start):
                t = dt.datetime.combine(day, period.start, tzinfo=zone)
                t += dt.timedelta(minutes=run.offset_min)
                period_end = dt.datetime.combine(day, period.end, tzinfo=zone)
                while t < period_end:
                    if start <= t < end:
                        consist = run.consists[number % len(run.consists)]
                        entry_ns = int(t.timestamp()) * NS_PER_S + t.microsecond * 1000
                        departures.append(
                            _Departure(entry_ns, run.track, run.direction, consist, run_index, number)
                        )
                    number += 1
                    t += dt.timedelta(minutes=period.headway_min)
        day += dt.timedelta(days=1)
    passages = []
    for dep in departures:
        contact = line.contact(dep.track, dep.direction, dep.consist)  # type: ignore[arg-type]
        exit_ns = dep.entry_ns + int(round(contact.speed.run_time_s * NS_PER_S))
        stamp = dt.datetime.fromtimestamp(dep.entry_ns / NS_PER_S, tz=zone).strftime("%Y%m%dT%H%M%S")
        train = f"{dep.track}-{dep.run}-{stamp}"
        passages.append(
            Passage(
                event_id=f"{line.id}/passage/{train}",
                track=dep.track,
                consist=dep.consist,
                train_id=train,
                entry_time_ns=dep.entry_ns,
                exit_time_ns=exit_ns,
                direction=dep.direction,  # type: ignore[arg-type]
            )
        )
    passages.sort(key=lambda p: (p.exit_time_ns, p.track, p.event_id))
    return passages


def passages_for_day(line: LineModel, date: dt.date) -> list[Passage]:
    """Every passage of one local service day of the line."""
    zone = line.config.traffic.zone
    start = dt.datetime.combine(date, dt.time(0, 0), tzinfo=zone)
    return passages_between(line, start, start + dt.timedelta(days=1))


def passages_for_hours(line: LineModel, start: dt.datetime, hours: float) -> list[Passage]:
    """Passages entering in the ``hours`` after ``start`` (aware datetime)."""
    return passages_between(line, start, start + dt.timedelta(hours=hours))
