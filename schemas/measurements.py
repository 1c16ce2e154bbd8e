"""Field measurements on the bus and the twin's residuals against them (issue 13, items 1-2).

One topic, ``lubtwin/<line>/events/measurement``, carries three kinds of reading, told apart
by ``kind`` (a pydantic discriminated union, ``MeasurementEvent``):

- ``friction``: a measured friction coefficient of the gauge face or the top of rail with its
  standard deviation (a hand tribometer, a pendulum, an on-board estimate);
- ``inspection``: what an inspector saw of the lubricant film: seen or not, a film class
  (``FILM_CLASSES``) or a film in g/m;
- ``energy``: the on-board energy of one train over a section, the inputs of the thesis'
  decomposition (seed 001 eq. 13-17) that yields the rest power ``P_rest``.

A reading is at a point (``chainage_m``) or over a span (``from_m`` < ``to_m``), never both.
Inputs are strict like every bus message (``schemas.events.Message``): no coercion, finite
floats, no unknown fields, bounded strings, ids of ``EVENT_ID``'s alphabet.

``Residual`` is what the twin publishes on ``lubtwin/<line>/residuals`` for every friction
reading and inspection: measured minus predicted, where the prediction is the twin's state as
of the reading's event time (``twin.observation``, docs/model.md "Measurements and residuals").
"""

from typing import Annotated, Literal, Self

from pydantic import BaseModel, Field, RootModel, model_validator

from schemas.events import EVENT_ID, MAX_TIME_NS, Message
from schemas.lubricator import RailSide

Interface = Literal["gauge_face", "top_of_rail"]
"""Which contact a reading is of: the gauge face (the flange's, ``model.mu_field``) or the
top of rail (the tread's, ``model.adhesion_field``)."""
Instrument = Literal["hand_tribometer", "onboard_estimate", "pendulum", "other"]
"""How a friction reading was taken; ``other`` with the instrument named in ``note``. A closed
list (not free text) so residuals can be grouped by instrument."""
FilmClass = Literal["dry", "trace", "thin", "normal", "heavy"]
"""An inspector's film class; ``FILM_CLASSES`` says what each means in g/m."""

MAX_CHAINAGE_M = 1_000_000.0
"""Largest chainage accepted (m); the line check then holds it to the track's length."""

FILM_CLASSES: dict[str, tuple[float, float]] = {
    "dry": (0.0, 0.0001),
    "trace": (0.0001, 0.002),
    "thin": (0.002, 0.01),
    "normal": (0.01, 0.08),
    "heavy": (0.08, 0.3),
}
"""Film class -> its band of lubricant on the rail, [low, high) g/m. Assumption, no standard
defines them: the bands are set against the twin's own friction law (seed 000 eq. (1),
``c_per_mg`` = 0.5 m/mg by default): "dry" (below 0.1 mg/m) leaves mu within 5 % of the way
from ``mu_dry`` to ``mu_lub``, "trace" is the steep part of the law (mu falls most of the
way), "thin" ends where mu is within 1 % of ``mu_lub`` (10 mg/m), "normal" reaches the law's
saturation (76.8 mg/m with the defaults) and "heavy" is beyond it (over-lubrication, waste).
The top band ends at 0.3 g/m only to give it a centre and a width; a heavier film is still
"heavy"."""

VISIBLE_G_PER_M = FILM_CLASSES["dry"][1]
"""Film (g/m) from which an inspector sees lubricant (``lubricant_seen``); assumption: the
upper edge of the "dry" class."""


class _Placed(Message):
    """A reading's place: a chainage, or a chainage span ``from_m`` < ``to_m`` (m)."""

    chainage_m: float | None = Field(
        None, ge=0.0, le=MAX_CHAINAGE_M, description="Chainage of a point reading (m).",
    )
    from_m: float | None = Field(
        None, ge=0.0, le=MAX_CHAINAGE_M, description="Start of a span reading (m).",
    )
    to_m: float | None = Field(
        None, ge=0.0, le=MAX_CHAINAGE_M, description="End of a span reading (m).",
    )

    @model_validator(mode="after")
    def _point_or_span(self) -> Self:
        span = (self.from_m, self.to_m)
        if self.chainage_m is not None:
            if span != (None, None):
                raise ValueError(
                    "give either chainage_m (a point) or from_m and to_m (a span), not both"
                )
            return self
        if self.from_m is None or self.to_m is None:
            raise ValueError(
                "give chainage_m (a point) or both from_m and to_m (a span) of the reading (m)"
            )
        if not self.from_m < self.to_m:
            raise ValueError(f"from_m ({self.from_m}) must be below to_m ({self.to_m})")
        return self


class FrictionReading(_Placed):
    """A measured friction coefficient of a rail's gauge face or top of rail."""

    kind: Literal["friction"] = Field(description="Discriminator: a friction reading.")
    event_id: str = Field(pattern=EVENT_ID, description="Unique id of this reading.")
    time_ns: int = Field(ge=0, le=MAX_TIME_NS, description="Time of the reading, ns since epoch UTC.")
    track: str = Field(min_length=1, max_length=64, description="Track id of the line.")
    rail: RailSide = Field(description="Rail measured, left or right in the running direction.")
    interface: Interface = Field(description="gauge_face or top_of_rail.")
    mu: float = Field(gt=0.0, le=1.5, description="Measured friction coefficient (-).")
    sigma: float = Field(gt=0.0, le=1.0, description="Standard deviation of mu (-).")
    instrument: Instrument = Field(description="How mu was measured.")
    campaign: str | None = Field(
        None, min_length=1, max_length=128, description="Field campaign it belongs to.",
    )
    note: str | None = Field(None, max_length=512, description="Free text (e.g. the instrument).")


class Inspection(_Placed):
    """What an inspector saw of the lubricant film: exactly one of seen, a class or g/m."""

    kind: Literal["inspection"] = Field(description="Discriminator: an inspection.")
    event_id: str = Field(pattern=EVENT_ID, description="Unique id of this inspection.")
    time_ns: int = Field(ge=0, le=MAX_TIME_NS, description="Time of the inspection, ns UTC.")
    track: str = Field(min_length=1, max_length=64, description="Track id of the line.")
    rail: RailSide = Field(description="Rail inspected, left or right in the running direction.")
    interface: Interface = Field(description="gauge_face or top_of_rail.")
    lubricant_seen: bool | None = Field(None, description="Lubricant seen on the rail or not.")
    film_class: FilmClass | None = Field(
        None, description="Film class (FILM_CLASSES: its g/m band, an assumption).",
    )
    film_g_per_m: float | None = Field(
        None, ge=0.0, le=100.0, description="Film measured (g of lubricant per m of rail).",
    )
    sigma_g_per_m: float | None = Field(
        None, gt=0.0, le=100.0, description="Standard deviation of film_g_per_m (g/m).",
    )
    instrument: str | None = Field(
        None, min_length=1, max_length=128, description="How it was judged (e.g. visual, wipe).",
    )
    inspector: str | None = Field(None, min_length=1, max_length=128, description="Who inspected.")
    campaign: str | None = Field(None, min_length=1, max_length=128, description="Field campaign.")
    note: str | None = Field(None, max_length=512, description="Free text.")

    @model_validator(mode="after")
    def _one_finding(self) -> Self:
        given = [n for n in ("lubricant_seen", "film_class", "film_g_per_m")
                 if getattr(self, n) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of lubricant_seen (bool), film_class "
                f"({'/'.join(FILM_CLASSES)}) or film_g_per_m (g/m); got "
                f"{given or 'none'}"
            )
        if self.sigma_g_per_m is not None and self.film_g_per_m is None:
            raise ValueError("sigma_g_per_m is the uncertainty of film_g_per_m: give that too")
        return self


class EnergyReading(Message):
    """On-board energy of one train over a section (seed 001 eq. 13-17).

    The inputs of the thesis' decomposition of traction power into inertia, gradient,
    aerodynamic drag and a rest (``P_rest``, the wheel-rail losses the lubrication changes).
    Give exactly one of ``current_a`` (with ``catenary_voltage_v``: P = U I) or ``power_w``.
    """

    kind: Literal["energy"] = Field(description="Discriminator: an energy reading.")
    event_id: str = Field(pattern=EVENT_ID, description="Unique id of this reading.")
    time_ns: int = Field(ge=0, le=MAX_TIME_NS, description="Time of the reading, ns UTC.")
    track: str = Field(min_length=1, max_length=64, description="Track id of the line.")
    train_id: str = Field(pattern=EVENT_ID, description="Id of the train run measured.")
    from_m: float = Field(ge=0.0, le=MAX_CHAINAGE_M, description="Start of the section (m).")
    to_m: float = Field(ge=0.0, le=MAX_CHAINAGE_M, description="End of the section (m).")
    mass_kg: float = Field(gt=0.0, le=5_000_000.0, description="Train mass (kg).")
    mean_speed_m_s: float = Field(gt=0.0, le=150.0, description="Mean speed over the section (m/s).")
    acceleration_m_s2: float = Field(
        0.0, ge=-5.0, le=5.0, description="Mean acceleration over the section (m/s²).",
    )
    gradient: float = Field(ge=-0.1, le=0.1, description="Mean gradient, rise per metre (-).")
    frontal_area_m2: float = Field(gt=0.0, le=50.0, description="Frontal area of the train (m²).")
    catenary_voltage_v: float = Field(gt=0.0, le=50_000.0, description="Catenary voltage (V).")
    current_a: float | None = Field(
        None, ge=-20_000.0, le=20_000.0, description="Traction current drawn (A).",
    )
    power_w: float | None = Field(
        None, ge=-20_000_000.0, le=20_000_000.0, description="Traction power drawn (W).",
    )
    p_rest_sigma_w: float | None = Field(
        None, gt=0.0, le=20_000_000.0, description="Standard deviation of P_rest (W).",
    )
    campaign: str | None = Field(None, min_length=1, max_length=128, description="Field campaign.")
    note: str | None = Field(None, max_length=512, description="Free text.")

    @model_validator(mode="after")
    def _section_and_power(self) -> Self:
        if not self.from_m < self.to_m:
            raise ValueError(f"from_m ({self.from_m}) must be below to_m ({self.to_m})")
        if (self.current_a is None) == (self.power_w is None):
            raise ValueError("give exactly one of current_a (A) or power_w (W)")
        return self


Measurement = FrictionReading | Inspection | EnergyReading
"""Any reading of the measurement topic."""


class MeasurementEvent(RootModel[Annotated[Measurement, Field(discriminator="kind")]]):
    """The payload of ``lubtwin/<line>/events/measurement``: one reading, by its ``kind``."""


Quantity = Literal["mu", "film_g_per_m", "lubricant_seen"]
"""What a residual compares: a friction coefficient (-), a film (g/m), or seen (1) / not (0)."""


class Residual(BaseModel):
    """A reading against the twin's prediction at its event time and place.

    Published on ``lubtwin/<line>/residuals``. ``residual = measured - predicted`` and
    ``normalised = residual / sigma`` in the unit of ``quantity``; ``seq`` is the handler's
    sequence number when it was (re)computed: a roll-back that re-computes it publishes it
    again with a higher ``seq``, and the newer replaces the older.
    """

    line: str
    event_id: str
    time_ns: int  # event time of the reading (ns UTC)
    track: str
    rail: RailSide
    chainage_m: float | None = None  # a point reading (m)
    from_m: float | None = None  # a span reading (m)
    to_m: float | None = None
    interface: Interface
    curve: str = Field(description="Curve id holding the reading (a span: its middle), or 'tangent'.")
    quantity: Quantity
    measured: float
    sigma: float
    predicted: float
    residual: float
    normalised: float
    seq: int = Field(ge=0)
    as_of: Literal["event_time", "arrival"] = Field(
        "event_time",
        description="The state predicted from: as of the reading's event time, or (a reading "
        "older than the reading horizon, services.core.reading_horizon) the newest at arrival.",
    )
    age_s: float | None = Field(
        None, ge=0.0,
        description="For as_of 'arrival': how far the reading's time lay behind the watermark "
        "when it came (s).",
    )


class CurveResiduals(BaseModel):
    """Aggregates of the kept residuals of one curve (or the tangent track) and interface.

    ``bias`` is the mean residual, ``rms`` the root mean square residual, both in the unit
    of ``quantity``; ``last_*`` is the newest reading in event time.
    """

    count: int = Field(ge=0)
    bias: float
    rms: float
    last_time_ns: int
    last_measured: float
    last_predicted: float


class EnergyAttributionReport(BaseModel):
    """An energy reading's ``P_rest`` and where the twin says it goes (W unless stated).

    ``twin.energy_attribution.attribute_energy`` at the state as of the reading's event time,
    for the consist and direction of its train's passage on the track. No baseline of the
    train is known to the twin, so there is no predicted ``P_rest`` and no residual: only
    the twin's contact power at its fields (``contact_w``), against a dry run
    (``predicted_change_w``), and the split of ``P_rest`` over the section's curves.
    """

    line: str
    event_id: str
    time_ns: int
    track: str
    train_id: str
    from_m: float
    to_m: float
    p_rest_w: float
    sigma_w: float
    contact_w: float
    dry_contact_w: float
    predicted_change_w: float
    per_curve_w: dict[str, float]
    shares: dict[str, float]
    seq: int = Field(ge=0)


MAX_RESIDUALS_ANSWER = 1000
"""Most residuals one ``state/residuals`` answer lists (the newest)."""


class ResidualsState(BaseModel):
    """The answer of ``lubtwin/<line>/state/residuals``: the newest residuals and aggregates.

    Query parameters (optional): ``track=<id>`` (only that track's), ``limit=<n>`` (at most
    ``MAX_RESIDUALS_ANSWER``, the default).
    """

    line: str
    seq: int = Field(ge=0, description="Sequence number of the state described.")
    kept: int = Field(ge=0, description="Residuals the twin keeps (of every track).")
    residuals: list[Residual] = Field(
        max_length=MAX_RESIDUALS_ANSWER, description="The newest residuals, newest first.",
    )
    aggregates: dict[str, dict[str, dict[str, CurveResiduals]]] = Field(
        description="Per track, curve and '<interface>/<quantity>': as in the summary.",
    )
    energy: list[EnergyAttributionReport] = Field(
        default_factory=list, max_length=MAX_RESIDUALS_ANSWER,
        description="The newest energy readings' attributions (of the track), newest first.",
    )
