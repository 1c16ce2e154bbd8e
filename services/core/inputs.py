"""What the handler takes in: bus events, their validation, and their model counterparts.

``parse_event`` turns a payload into an event (``InputError`` says what was wrong);
``check_event`` checks it against the line (``TwinError``). ``passage_of`` and
``dispense_of`` turn bus events into the model's ``Passage``/``Dispense``; ``passage_event``,
``dispense_event`` and ``reported_dispense_event`` go the other way. There is no other
conversion between the two in the project.
"""

import base64
import datetime as dt
import json
from typing import Literal

from pydantic import ValidationError

from schemas.events import (
    MAX_PAYLOAD_BYTES,
    DispenseEvent,
    ErrorReport,
    LubricatorCommand,
    PassageEvent,
    ReportedSettings,
    WeatherEvent,
)
from schemas.lubricator import Lubricator, PulseController
from schemas.measurements import (
    EnergyReading,
    FrictionReading,
    Inspection,
    Measurement,
    MeasurementEvent,
)
from twin.events import Dispense, Passage, Target, Weather
from twin.model import TwinError, TwinModel

InputKind = Literal["passage", "dispense", "command", "report", "weather", "measurement"]
Event = (
    PassageEvent | DispenseEvent | LubricatorCommand | ReportedSettings | WeatherEvent
    | FrictionReading | Inspection | EnergyReading
)
MEASUREMENTS = (FrictionReading, Inspection, EnergyReading)
"""The classes of a measurement (``schemas.measurements``), for ``isinstance``."""

EVENT_MODELS: dict[
    InputKind,
    type[PassageEvent] | type[DispenseEvent] | type[LubricatorCommand] | type[ReportedSettings]
    | type[WeatherEvent] | type[MeasurementEvent],
] = {
    "passage": PassageEvent,
    "dispense": DispenseEvent,
    "command": LubricatorCommand,
    "report": ReportedSettings,  # a unit's reported settings (lubtwin/<line>/device/<id>/reported)
    "weather": WeatherEvent,
    "measurement": MeasurementEvent,  # a friction reading, inspection or energy reading by kind
}

REPORT_ID_PREFIX = "reported:"
"""A report's identity is its command id behind this prefix (apart from the command's own)."""


class InputError(ValueError):
    """A message that is not a valid event; the text says what was wrong and what was expected."""


# ----- parsing -------------------------------------------------------------------------------
def parse_event(kind: InputKind, payload: bytes) -> Event:
    """Validate a JSON payload as an event of ``kind``; ``InputError`` says what was wrong."""
    model = EVENT_MODELS.get(kind)
    if model is None:
        raise InputError(f"unknown kind of event {kind!r}, expected one of {list(EVENT_MODELS)}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise InputError(
            f"payload of {len(payload)} bytes is larger than the {MAX_PAYLOAD_BYTES} accepted"
        )
    try:
        text = payload.decode("utf-8")
        json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"payload is not UTF-8 JSON ({exc}); expected a JSON object") from None
    except RecursionError:
        raise InputError("payload is JSON nested too deeply; expected a flat JSON object") from None
    try:
        event = model.model_validate_json(text)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(object)'}: {e['msg']}" for e in exc.errors()
        )
        raise InputError(f"invalid {kind} event: {problems}") from None
    return event.root if isinstance(event, MeasurementEvent) else event


def check_event_time(
    event_time_ns: int, now_ns: int, max_future_ns: int | None, max_past_ns: int | None
) -> None:
    """Refuse an event time too far from ``now_ns`` (the caller's wall clock, ns UTC).

    One event timed far ahead would move the watermark there for good (every later event
    then counts as late, the day log is named by that year): ``InputError`` names the time,
    the clock and the bound. ``None`` leaves a side unchecked. The core has no clock; the
    daemon passes its own, offline replay and what-if do not call this.
    """
    ahead = event_time_ns - now_ns
    if max_future_ns is not None and ahead > max_future_ns:
        raise InputError(
            f"event time {_utc(event_time_ns)} is {ahead / 1e9:.0f} s ahead of the daemon's "
            f"clock ({_utc(now_ns)}); expected at most {max_future_ns / 1e9:.0f} s ahead "
            "(--max-future-skew)"
        )
    if max_past_ns is not None and -ahead > max_past_ns:
        raise InputError(
            f"event time {_utc(event_time_ns)} is {-ahead / 1e9:.0f} s behind the daemon's "
            f"clock ({_utc(now_ns)}); expected at most {max_past_ns / 1e9:.0f} s behind "
            "(--max-past-age)"
        )


def _utc(time_ns: int) -> str:
    seconds = time_ns // 1_000_000_000
    try:
        return dt.datetime.fromtimestamp(seconds, dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    except (OverflowError, OSError, ValueError):
        return f"{time_ns} ns"


def event_identity(event: Event) -> tuple[str, InputKind]:
    """The id and kind of an event or command."""
    if isinstance(event, PassageEvent):
        return event.event_id, "passage"
    if isinstance(event, DispenseEvent):
        return event.event_id, "dispense"
    if isinstance(event, ReportedSettings):
        return REPORT_ID_PREFIX + event.command_id, "report"
    if isinstance(event, WeatherEvent):
        return event.event_id, "weather"
    if isinstance(event, MEASUREMENTS):
        return event.event_id, "measurement"
    return event.command_id, "command"


def event_json(event: Event) -> bytes:
    """An event as JSON bytes (the payload of an error report about it)."""
    return event.model_dump_json().encode()


def error_report(
    line: str, topic: str, reason: str, payload: bytes, event_id: str | None = None
) -> ErrorReport:
    """An error message with the payload truncated to 1 KiB (base64 if not text)."""
    head = payload[:1024]
    try:
        text, encoding = head.decode("utf-8"), "utf-8"
    except UnicodeDecodeError:
        text, encoding = base64.b64encode(head).decode("ascii"), "base64"
    return ErrorReport(
        line=line, topic=topic, reason=reason, payload=text,
        payload_encoding=encoding,
        event_id=event_id,
    )


# ----- checking against the line ---------------------------------------------------------------
def check_event(model: TwinModel, event: Event) -> None:
    """Raise ``TwinError`` if ``event`` names what ``model``'s line lacks or cannot do."""
    line = model.line
    if isinstance(event, PassageEvent):
        model.passage_contact(passage_of(event))  # unknown track, consist or speed
        return
    if isinstance(event, WeatherEvent):
        check_weather(model, event)
        return
    if isinstance(event, MEASUREMENTS):
        check_measurement(model, event)
        return
    if event.lubricator not in line.lubricators:
        raise TwinError(
            f"unknown lubricator {event.lubricator!r}, expected one of "
            f"{sorted(line.lubricators)[:20]}"
        )
    if isinstance(event, DispenseEvent):
        lub = model.settings[event.lubricator]
        if event.rails is not None and not set(event.rails) <= set(lub.rails):
            raise TwinError(
                f"dispense {event.event_id}: lubricator {lub.id} greases rails "
                f"{list(lub.rails)}, not {list(event.rails)}"
            )
        if event.pulses is not None and not isinstance(lub.controller, PulseController):
            raise TwinError(
                f"dispense {event.event_id}: pulses given, but lubricator {lub.id} has a "
                f"{lub.controller.type} controller; give mass_g"
            )
        if lub.kind == "top_of_rail" and event.target not in (None, "rail"):
            raise TwinError(
                f"dispense {event.event_id}: lubricator {lub.id} is a top_of_rail unit, which "
                f"pumps onto the rail: target must be 'rail' (or left out), got {event.target!r}"
            )


def check_weather(model: TwinModel, event: WeatherEvent) -> None:
    """Raise ``TwinError`` if a weather event names a track or a range the line lacks."""
    geometry = model.line.geometry
    if event.track is None:
        return
    if event.track not in geometry:
        raise TwinError(
            f"weather {event.event_id}: unknown track {event.track!r}, expected one of "
            f"{sorted(geometry)} (or no track: the whole line)"
        )
    length = geometry[event.track].n_segments * geometry[event.track].dx_m
    for name in ("from_m", "to_m"):
        value = getattr(event, name)
        if value is not None and value > length:
            raise TwinError(
                f"weather {event.event_id}: {name} {value} m is beyond the end of track "
                f"{event.track} ({length:g} m); expected 0..{length:g} m"
            )


def check_measurement(model: TwinModel, reading: Measurement) -> None:
    """Raise ``TwinError`` if a reading names a track the line lacks or a place off it.

    Any interface is valid on any rail: a top-of-rail reading where no top-of-rail unit
    greases is a reading of a dry top of rail (its prediction is the dry top-of-rail mu), and
    a gauge-face reading away from every flange greaser one of a dry gauge face.
    """
    geometry = model.line.geometry
    if reading.track not in geometry:
        raise TwinError(
            f"{reading.kind} {reading.event_id}: unknown track {reading.track!r}, expected one "
            f"of {sorted(geometry)[:20]}"
        )
    length = geometry[reading.track].n_segments * geometry[reading.track].dx_m
    for name in ("chainage_m", "from_m", "to_m"):
        value = getattr(reading, name, None)
        if value is not None and value > length:
            raise TwinError(
                f"{reading.kind} {reading.event_id}: {name} {value} m is beyond the end of "
                f"track {reading.track} ({length:g} m); expected 0..{length:g} m"
            )


def weather_tracks(model: TwinModel, event: WeatherEvent) -> list[str]:
    """The tracks a weather event is for: its own, or every track of the line."""
    return [event.track] if event.track is not None else sorted(model.line.geometry)


# ----- bus events -> model events --------------------------------------------------------------
def weather_of(event: WeatherEvent) -> Weather:
    """The model weather of a bus event."""
    return Weather(
        event_id=event.event_id,
        time_ns=event.time_ns,
        rain_mm_h=event.rain_mm_h,
        relative_humidity_pct=event.relative_humidity_pct,
        rail_temperature_c=event.rail_temperature_c,
        track=event.track,
        from_m=event.from_m,
        to_m=event.to_m,
    )


def passage_of(event: PassageEvent) -> Passage:
    """The model passage of a bus event (direction ``forward`` unless given)."""
    return Passage(
        event_id=event.event_id,
        track=event.track,
        consist=event.consist,
        train_id=event.train_id,
        entry_time_ns=event.entry_time_ns,
        exit_time_ns=event.exit_time_ns,
        direction=event.direction or "forward",
        mean_speed_m_s=event.mean_speed_m_s,
    )


def dispensed_mass_g(event: DispenseEvent, lubricator: Lubricator) -> float:
    """Grease of a dispense event (g): its ``mass_g``, or its pulses × pulse volume × density."""
    if event.mass_g is not None:
        return event.mass_g
    controller = lubricator.controller
    if event.pulses is None or not isinstance(controller, PulseController):
        raise TwinError(
            f"dispense {event.event_id}: pulses given, but lubricator {lubricator.id} has a "
            f"{controller.type} controller; give mass_g"
        )
    return controller.mass_g(event.pulses)


def dispense_of(event: DispenseEvent, lubricator: Lubricator) -> Dispense:
    """The model dispense of a bus event, with ``lubricator``'s settings for what it leaves out.

    Target: ``rail`` for a pulse lubricator, else ``wheels``; rails: the lubricator's.
    """
    default_target: Target = "rail" if isinstance(lubricator.controller, PulseController) else "wheels"
    return Dispense(
        event_id=event.event_id,
        lubricator=event.lubricator,
        time_ns=event.time_ns,
        mass_g=dispensed_mass_g(event, lubricator),
        target=event.target or default_target,
        rails=event.rails or lubricator.rails,
        train_id=event.train_id,
        reservoir_kg=event.reservoir_kg,
    )


# ----- model events -> bus events --------------------------------------------------------------
def passage_event(passage: Passage) -> PassageEvent:
    """The bus event of a model passage."""
    return PassageEvent(
        event_id=passage.event_id,
        exit_time_ns=passage.exit_time_ns,
        entry_time_ns=passage.entry_time_ns,
        track=passage.track,
        direction=passage.direction,
        train_id=passage.train_id,
        consist=passage.consist,
        mean_speed_m_s=passage.mean_speed_m_s,
    )


def dispense_event(dispense: Dispense) -> DispenseEvent:
    """The bus event of a model dispense: its mass, target and rails as they are."""
    return DispenseEvent(
        event_id=dispense.event_id,
        time_ns=dispense.time_ns,
        lubricator=dispense.lubricator,
        mass_g=dispense.mass_g,
        target=dispense.target,
        rails=dispense.rails or None,  # type: ignore[arg-type]
        train_id=dispense.train_id,
        reservoir_kg=dispense.reservoir_kg,
    )


def reported_dispense_event(dispense: Dispense, lubricator: Lubricator) -> DispenseEvent:
    """The event a lubricator itself sends for a model dispense (as a traffic day records it).

    A whole pulse shot is reported as its pulses, anything else as ``mass_g``; no rails (the
    lubricator's own are meant).
    """
    controller = lubricator.controller
    amount: dict[str, float | int] = (
        {"pulses": controller.pulses} if isinstance(controller, PulseController)
        and dispense.mass_g == controller.shot_mass_g else {"mass_g": dispense.mass_g}
    )
    return DispenseEvent(
        event_id=dispense.event_id,
        time_ns=dispense.time_ns,
        lubricator=dispense.lubricator,
        target=dispense.target,
        train_id=dispense.train_id,
        reservoir_kg=dispense.reservoir_kg,
        **amount,  # type: ignore[arg-type]
    )
