"""Messages on the bus: input events, commands and the twin's outputs (SPEC §5).

Inputs are parsed strictly: wrong types are not coerced, NaN and infinities are refused,
unknown fields are errors. Times are integer nanoseconds since the Unix epoch, UTC.
"""

from typing import Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.lubricator import Controller, RailSide

EVENT_ID = r"^[A-Za-z0-9_.:/@+-]{1,160}$"
MAX_TIME_NS = 2**62
"""Latest accepted time (ns): year 2116; also keeps times far from int64 overflow."""
MAX_PAYLOAD_BYTES = 16_384
"""Largest accepted input message (bytes)."""
MAX_CONTACT_SPANS = 100_000
"""Most contact spans one field sample may list (at least one segment of gap between two)."""


class Message(BaseModel):
    """Base of every bus message: strict, immutable, no unknown fields, finite floats."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, strict=True, allow_inf_nan=False, validate_default=True
    )


class PassageEvent(Message):
    """A train that has left the track (sent at its exit; SPEC §5).

    Topic ``lubtwin/<line>/events/passage``.
    """

    event_id: str = Field(pattern=EVENT_ID, description="Unique id of this event.")
    exit_time_ns: int = Field(ge=0, le=MAX_TIME_NS, description="Exit time, ns since epoch UTC.")
    entry_time_ns: int = Field(ge=0, le=MAX_TIME_NS, description="Entry time, ns since epoch UTC.")
    track: str = Field(min_length=1, max_length=64, description="Track id of the line.")
    direction: Literal["forward", "reverse"] | None = Field(
        None, description="Travel against (reverse) or with the running direction (default).",
    )
    train_id: str = Field(pattern=EVENT_ID, description="Id of the train run.")
    consist: str = Field(min_length=1, max_length=64, description="Consist id of the line.")
    mean_speed_m_s: float | None = Field(
        None, gt=0.0, le=150.0, description="Measured mean speed over the track (m/s).",
    )

    @model_validator(mode="after")
    def _entry_before_exit(self) -> Self:
        if not self.entry_time_ns <= self.exit_time_ns:
            raise ValueError(
                f"entry_time_ns ({self.entry_time_ns}) must not be after exit_time_ns "
                f"({self.exit_time_ns})"
            )
        if self.exit_time_ns - self.entry_time_ns > 86_400 * 10**9:
            raise ValueError("a passage longer than one day (exit - entry) is not a passage")
        return self


class DispenseEvent(Message):
    """A lubricator shot, as the lubricator reports it (SPEC §5).

    Topic ``lubtwin/<line>/events/dispense``. Give ``mass_g`` or ``pulses`` (converted with
    the lubricator's pulse volume and grease density).
    """

    event_id: str = Field(pattern=EVENT_ID, description="Unique id of this event.")
    time_ns: int = Field(ge=0, le=MAX_TIME_NS, description="Time of the shot, ns since epoch UTC.")
    lubricator: str = Field(min_length=1, max_length=64, description="Lubricator id.")
    mass_g: float | None = Field(None, ge=0.0, le=10_000.0, description="Grease dispensed (g).")
    pulses: int | None = Field(None, ge=0, le=1000, description="Pump pulses dispensed.")
    target: Literal["wheels", "rail"] | None = Field(
        None, description="Onto the wheel flanges or the rail; default from the controller type.",
    )
    rails: tuple[RailSide, ...] | None = Field(
        None, min_length=1, max_length=2, description="Rails greased; default the lubricator's.",
    )
    train_id: str | None = Field(
        None, pattern=EVENT_ID, description="The train it greased, if fired for one.",
    )
    reservoir_kg: float | None = Field(
        None, ge=0.0, le=1000.0, description="Reservoir level reported after the shot (kg).",
    )

    @model_validator(mode="after")
    def _mass_or_pulses(self) -> Self:
        if (self.mass_g is None) == (self.pulses is None):
            raise ValueError("give exactly one of mass_g (g) or pulses")
        return self


class WeatherEvent(Message):
    """The weather from ``time_ns`` on, for the whole line or a chainage range of a track.

    Topic ``lubtwin/<line>/events/weather``. In force until the next weather event for the
    same stretch: rain washes lubricant off the rail and wets the flange contact while it is
    above 0; humidity and rail temperature are recorded (docs/model.md, Losses and weather).
    """

    event_id: str = Field(pattern=EVENT_ID, description="Unique id of this event.")
    time_ns: int = Field(
        ge=0, le=MAX_TIME_NS, description="Time from which it holds, ns since epoch UTC.",
    )
    rain_mm_h: float = Field(ge=0.0, le=300.0, description="Rain intensity (mm/h); 0: dry.")
    relative_humidity_pct: float | None = Field(
        None, ge=0.0, le=100.0, description="Relative humidity of the air (%).",
    )
    rail_temperature_c: float | None = Field(
        None, ge=-60.0, le=90.0, description="Rail temperature (°C).",
    )
    track: str | None = Field(
        None, min_length=1, max_length=64,
        description="Track id of the line; none: every track of the line.",
    )
    from_m: float | None = Field(
        None, ge=0.0, le=1_000_000.0, description="Start of the chainage range on the track (m).",
    )
    to_m: float | None = Field(
        None, ge=0.0, le=1_000_000.0, description="End of the chainage range on the track (m).",
    )

    @model_validator(mode="after")
    def _range_on_a_track(self) -> Self:
        if (self.from_m is not None or self.to_m is not None) and self.track is None:
            raise ValueError("a chainage range (from_m, to_m) needs the track it is on")
        if self.from_m is not None and self.to_m is not None and not self.from_m < self.to_m:
            raise ValueError(f"from_m ({self.from_m}) must be below to_m ({self.to_m})")
        return self


class LubricatorCommand(Message):
    """An authorised change of a lubricator's settings; stored and applied in order.

    Sent as a query to ``lubtwin/<line>/command/lubricator`` with this as payload.
    """

    command_id: str = Field(pattern=EVENT_ID, description="Unique id of this command.")
    time_ns: int = Field(ge=0, le=MAX_TIME_NS, description="Time of the command, ns UTC.")
    lubricator: str = Field(min_length=1, max_length=64, description="Lubricator id.")
    controller: Controller | None = Field(None, description="New controller settings.")
    enabled: bool | None = Field(None, description="Switch the lubricator on or off.")

    @model_validator(mode="before")
    @classmethod
    def _no_key(cls, data: Any) -> Any:
        # Journals and day logs written before signed commands hold ``"api_key": null``:
        # read them unchanged. A key in a command is refused: it would cross the bus.
        if isinstance(data, dict) and "api_key" in data:
            if data["api_key"] is not None:
                raise ValueError(
                    "a command carries no api_key: the key never crosses the bus; send the "
                    "command signed (a SignedCommand with kid, signed_ns, nonce and mac)"
                )
            data = {k: v for k, v in data.items() if k != "api_key"}
        return data

    @model_validator(mode="after")
    def _changes_something(self) -> Self:
        if self.controller is None and self.enabled is None:
            raise ValueError("a command must change controller or enabled")
        return self


KEY_ID = r"^[A-Za-z0-9_.-]{1,64}$"
"""A command key's id (``kid``): letters, digits, ``_ . -``."""


class SignedCommand(Message):
    """What travels on ``lubtwin/<line>/command/lubricator``: a command and its HMAC.

    ``mac`` is HMAC-SHA256 (RFC 2104, FIPS 198-1) under the key ``kid`` over the line, the
    sender's wall-clock ``signed_ns``, the ``nonce`` and the ``command`` JSON text
    (``services.bus.auth.command_mac``); the key itself never travels.
    """

    command: str = Field(max_length=MAX_PAYLOAD_BYTES, description="The LubricatorCommand JSON.")
    kid: str = Field(pattern=KEY_ID, description="Id of the key that signed it.")
    signed_ns: int = Field(ge=0, le=MAX_TIME_NS, description="Wall-clock time of signing, ns UTC.")
    nonce: str = Field(pattern=r"^[0-9a-f]{32}$", description="128 random bits, hex: used once.")
    mac: str = Field(pattern=r"^[0-9a-f]{64}$", description="HMAC-SHA256, hex.")


class DesiredSettings(Message):
    """Southbound: the settings the twin wants a unit to apply, after an accepted command.

    Published by the daemon on ``lubtwin/<line>/device/<lubricator>/settings``. Desired, not
    yet in effect: the twin keeps using the unit's reported settings until its gateway
    answers with a ``ReportedSettings`` naming this ``command_id``.
    """

    command_id: str = Field(pattern=EVENT_ID, description="The command this setting comes from.")
    lubricator: str = Field(min_length=1, max_length=64, description="Lubricator id.")
    controller: Controller = Field(description="The whole controller the unit is to run.")
    enabled: bool = Field(description="Whether the unit is to fire at all.")
    time_ns: int = Field(ge=0, le=MAX_TIME_NS, description="Event time of the command, ns UTC.")


class ReportedSettings(Message):
    """Northbound: the settings a unit applied, as its gateway reports them.

    Published by the gateway on ``lubtwin/<line>/device/<lubricator>/reported``; an input of
    the daemon like an event (validated, journaled, acked with kind ``report``, logged,
    replayed). Only a report changes the settings the model uses.
    """

    command_id: str = Field(pattern=EVENT_ID, description="The desired setting it applied.")
    lubricator: str = Field(min_length=1, max_length=64, description="Lubricator id.")
    controller: Controller = Field(description="The controller the unit now runs.")
    enabled: bool = Field(description="Whether the unit now fires.")
    time_ns: int = Field(
        ge=0, le=MAX_TIME_NS, description="Event time the unit applied it, ns since epoch UTC.",
    )


class FieldMeta(BaseModel):
    """JSON attachment of a field sample; the payload is little-endian float32 values.

    Topics ``lubtwin/<line>/friction/<track>/<rail>`` (gauge-face mu, -),
    ``lubtwin/<line>/lubricant/<track>/<rail>`` (gauge-face lubricant, mg per segment) and
    ``lubtwin/<line>/adhesion/<track>/<rail>`` (top-of-rail mu, -: the adhesion of the tread).
    """

    line: str
    track: str
    rail: RailSide
    quantity: Literal["mu", "lubricant_mg", "adhesion_mu", "mu_spread", "adhesion_spread"] = Field(
        description="mu: gauge-face friction coefficient (-); lubricant_mg: grease on the "
        "gauge face (mg per segment); adhesion_mu: top-of-rail friction coefficient (-); "
        "mu_spread (topic friction_spread/<track>/<rail>, with the assimilation ensemble on): "
        "p10, p50 and p90 of the ensemble members' gauge-face mu (-), three arrays of one "
        "value per segment one after the other (count = 3 x segments); adhesion_spread (topic "
        "adhesion_spread/<track>/<rail>, with the members' top of rail on): the same of their "
        "top-of-rail mu (-)."
    )
    first_chainage_m: float = Field(description="Chainage of the first segment's start (m).")
    segment_length_m: float = Field(gt=0.0, description="Segment length (m).")
    count: int = Field(ge=0, description="Number of float32 values in the payload.")
    seq: int = Field(ge=0, description="Sequence number of the state this field belongs to.")
    event_time_ns: int = Field(description="Event time of that state (ns UTC).")
    encoding: Literal["float32-le"] = "float32-le"
    contact_spans: tuple[tuple[int, int], ...] | None = Field(
        None,
        max_length=MAX_CONTACT_SPANS,
        description="Where the field's contact takes place on this rail. For mu and "
        "lubricant_mg where a flange touches it; for adhesion_mu the tread, in contact "
        "wherever a train runs: the whole payload. Segment ranges [first, end) of this "
        "payload (0-based, end exclusive; chainage = first_chainage_m + index x "
        "segment_length_m), sorted, disjoint and not touching. Outside them no wheel of the "
        "line's consists has flange contact, so mu there is what a flange would meet, not a "
        "contact that takes place. [] = no contact on this rail; absent (null) only in "
        "records written before contact spans existed.",
    )

    @model_validator(mode="after")
    def _spans_in_payload(self) -> Self:
        if self.contact_spans is None:
            return self
        end = 0
        for k, (first, stop) in enumerate(self.contact_spans):
            if not (end <= first < stop <= self.count) or (k > 0 and first == end):
                raise ValueError(
                    f"contact_spans[{k}] = [{first}, {stop}) must be a non-empty range within "
                    f"[0, count = {self.count}) that starts after the previous span ends "
                    f"({end}) with a gap: sorted, disjoint, not touching"
                )
            end = stop
        return self


class Ack(BaseModel):
    """Sent on ``lubtwin/<line>/acks`` once an accepted event or command is stored."""

    event_id: str
    kind: Literal["passage", "dispense", "command", "report", "weather", "measurement"]
    seq: int = Field(ge=0, description="Sequence number of the state after it.")
    duplicate: bool = False


class ErrorReport(BaseModel):
    """Sent on ``lubtwin/<line>/errors`` for every rejected message."""

    line: str
    topic: str
    reason: str = Field(description="What was wrong and what was expected.")
    payload: str = Field(description="The offending payload, truncated (text or base64).")
    payload_encoding: Literal["utf-8", "base64"] = "utf-8"
    event_id: str | None = None
