"""What a calibration predicts: the readings, replayed through the one handler with parameters theta.

``Problem.predict(values)`` is the twin's prediction of every reading under the line config
with those parameter values: per day file, a fresh ``TwinHandler`` on that config, started
from the file's start state (``services.tools.replay.day.start_handler``), is fed the file's
inputs in their order with the day's readings merged in (each before the first input whose
event time is later). The handler places a reading in event time on its track and takes its
prediction from the state as of that time (``twin.observation``), exactly as the daemon
does for a reading that arrives on the bus: calibration and the live twin agree by
construction. A function of ``values`` alone: the same bits in any process.

A day file's own recorded readings (``events/measurement`` in a daemon's log) are not fed;
the readings are those of the readings file.

**Restricted to what the readings need.** Inputs of a day after its last reading's event time
cannot change any prediction (a reading meets the state as of its time), so they are not fed.
Tracks are not split: a train's wheels carry grease from one track to the next
(``parameters.wheels.memory``; the demo's trains circulate over T1 and T2). Without wheel
memory the tracks' states are independent, but the handler's event-time windows (reorder,
dispense wait, dedupe) run on the line's one watermark, which every track's events move: a
run of one track's events could place a late event otherwise than the daemon did, so even
then every track is fed.

**Days.** A reading belongs to the last day file whose first input is not later than it
(within ``MAX_AFTER_DAY_S`` of that file's last input); each day starts from its own recorded
start state, which the fitted parameters do not change (a day file recorded by a live twin
starts from that twin's state: start campaigns from a day whose state the readings do not
depend on much, or from an empty twin as the bundled day does). Every day runs on one config:
``--config``, else the first file's.
"""

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from schemas.line import LineConfig
from schemas.measurements import FrictionReading
from services.core.handler import HandlerSettings
from services.core.inputs import Event, InputError, parse_event
from services.log.reader import DayLog
from services.tools.calibrate.fit import CalibrationError
from services.tools.calibrate.space import with_values
from services.tools.replay.day import open_day, start_handler
from services.tools.replay.offline import INPUT_KINDS
from twin.line_model import LineModel

FloatArray = npt.NDArray[np.float64]
NS = 1_000_000_000
RECORDED_READINGS = "measurement"
"""Inputs of this kind in a day file (readings a daemon logged) are not fed: the readings a
calibration fits are those of its readings file (open loop they change no state anyway)."""
NO_HORIZON = HandlerSettings(reading_horizon_s=0.0)
"""The trial runs keep no reading horizon (pre-states for readings later than the roll-back
window): a reading is merged before the first input with a later event time, so no input
before it in the run is later than it and it is always placed inside the window. The
horizon's copies cost about a fifth of a run (measured on the all-day campaign)."""
MAX_AFTER_DAY_S = 86_400.0
"""A reading up to this long after a day file's last input still belongs to it (s)."""

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ProblemSpec:
    """What a worker process needs to build the problem (picklable)."""

    days: tuple[Path, ...]
    config: LineConfig
    readings: tuple[FrictionReading, ...]


@dataclass
class _Day:
    log: DayLog
    inputs: list[Event | int]
    """The day's inputs in file order up to its last reading, readings (as indices) merged in:
    each before the first input with a later event time."""


def assign_days(
    days: Sequence[DayLog], readings: Sequence[FrictionReading],
) -> list[list[int]]:
    """Per day (in the order given), the indices of its readings (module docs, Days)."""
    spans = []
    for day in days:
        times = [record.event_time_ns for record in day.inputs()]
        if not times:
            raise CalibrationError(f"day file {day.path} holds no inputs to replay")
        spans.append((min(times), max(times)))
    owned: list[list[int]] = [[] for _ in days]
    for index, reading in enumerate(readings):
        candidates = [k for k, (first, _) in enumerate(spans) if first <= reading.time_ns]
        if not candidates:
            raise CalibrationError(
                f"reading {reading.event_id} at {_iso(reading.time_ns)} is before every day "
                f"file (the first starts at {_iso(min(s[0] for s in spans))}); give the day "
                "file it was taken on"
            )
        k = max(candidates, key=lambda c: spans[c][0])
        if reading.time_ns > spans[k][1] + MAX_AFTER_DAY_S * NS:
            raise CalibrationError(
                f"reading {reading.event_id} at {_iso(reading.time_ns)} is more than a day after "
                f"the last input of {days[k].path} ({_iso(spans[k][1])}); give the day file it "
                "was taken on"
            )
        owned[k].append(index)
    return owned


def _iso(time_ns: int) -> str:
    import datetime as dt

    return dt.datetime.fromtimestamp(time_ns / NS, tz=dt.UTC).isoformat(timespec="seconds")


class _FittedLine(LineModel):
    """A line under trial parameters that shares the base line's cache of contact conditions.

    Contact conditions (``twin.contact.estimate_contact``: q_max, the tread's work, contact
    areas) depend on the geometry, the consists and ``parameters.contact`` plus the top of
    rail's rolling-radius difference and creep coefficient, none of which a calibration fits
    (``space.FITTABLE``): every trial point would compute the same arrays again.
    """

    def __init__(self, config: LineConfig, shared: "LineModel") -> None:
        super().__init__(config)
        self._contacts = shared._contacts


def open_loop(config: LineConfig) -> LineConfig:
    """``config`` with any ensemble off: readings then correct nothing while the fit runs.

    A calibration compares the open-loop model with the readings; with assimilation on, each
    reading would pull the state towards itself and the fit would credit the parameters with
    the correction (``parameters.ensemble``, issue 13 item 4, where the line has it).
    """
    ensemble = getattr(config.parameters, "ensemble", None)
    if ensemble is None or not getattr(ensemble, "members", 0):
        return config
    data = config.parameters.model_dump()
    data["ensemble"]["members"] = 0
    parameters = type(config.parameters).model_validate(data)
    return config.model_copy(update={"parameters": parameters})


class Problem:
    """The readings and the days they were taken on, ready to predict (module docs)."""

    def __init__(self, spec: ProblemSpec) -> None:
        spec = ProblemSpec(spec.days, open_loop(spec.config), spec.readings)
        self.spec = spec
        self.readings = spec.readings
        logs = [open_day(path) for path in spec.days]
        owned = assign_days(logs, spec.readings)
        self.days = [self._day(day, indices) for day, indices in zip(logs, owned, strict=True) if indices]
        self.base_line = LineModel(spec.config)
        self.index = {reading.event_id: k for k, reading in enumerate(self.readings)}

    def _day(self, day: DayLog, indices: list[int]) -> _Day:
        readings = sorted(indices, key=lambda i: (self.readings[i].time_ns, i))
        end_ns = max(self.readings[i].time_ns for i in readings)
        merged: list[Event | int] = []
        pending = list(readings)
        for record in day.inputs():
            if record.event_time_ns > end_ns:
                continue
            while pending and self.readings[pending[0]].time_ns < record.event_time_ns:
                merged.append(pending.pop(0))
            if record.kind not in INPUT_KINDS or record.kind == RECORDED_READINGS:
                continue
            try:
                merged.append(parse_event(record.kind, record.payload))
            except InputError:
                continue  # the handler refuses it in a replay too: it changes nothing
        merged.extend(pending)
        return _Day(day, merged)

    def predict(self, values: Mapping[str, float]) -> FloatArray:
        """The prediction of every reading (in order) with these parameter values.

        Each reading is handled as the measurement event it is; its prediction is that of
        the newest residual the handler gives for it (a roll-back that re-applies a reading
        gives it again, re-computed). ``CalibrationError`` if the handler refuses a reading.
        """
        line = _FittedLine(with_values(self.spec.config, values), self.base_line)
        predicted = np.full(len(self.readings), np.nan)
        for day in self.days:
            handler = start_handler(day.log, line, NO_HORIZON)
            for item in day.inputs:
                if isinstance(item, int):
                    reading = self.readings[item]
                    out = handler.handle(reading)
                    if not out.accepted:
                        reason = out.errors[0].reason if out.errors else "a duplicate id"
                        raise CalibrationError(
                            f"the twin refuses reading {reading.event_id}: {reason}"
                        )
                else:
                    out = handler.handle(item)
                for residual in out.residuals:  # new, or re-computed by a roll-back
                    predicted[self.index[residual.event_id]] = residual.predicted
        missing = np.flatnonzero(np.isnan(predicted))
        if len(missing):
            raise CalibrationError(
                f"reading {self.readings[int(missing[0])].event_id} got no prediction from the twin"
            )
        return predicted
