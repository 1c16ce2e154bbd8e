"""Requests and responses of the REST API (SPEC §5): state, lubricators, what-if queries.

Families after the full-stack FastAPI template: ``...Change``/``...Update``/``...Override``
are what a client sends, ``...Public`` what the API returns. Every number carries its unit in
its name or description and a bound where one exists. Requests are strict about shape:
unknown fields are errors, NaN and infinities are refused. Times are integer nanoseconds
since the Unix epoch, UTC, as on the bus (``schemas.events``).
"""

import datetime as dt
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from schemas.alarms import AlarmThresholds
from schemas.events import EVENT_ID
from schemas.lubricator import Controller, LubricatorChange, RailSide
from schemas.measurements import Residual
from schemas.optimise import OptimiseResult, OptimiseTargets
from schemas.summary import (
    CurveSummary,
    GreaseBalanceReport,
    LubricatorHealthReport,
    LubricatorSettingsReport,
    ZoneBalanceReport,
    ZoneSummary,
)

API_VERSION = "v1"
MAX_HORIZON_HOURS = 336.0
"""Longest what-if horizon in hours of traffic (two weeks)."""
MAX_HORIZON_TRAINS = 100_000
"""Most trains a what-if request may name; the server's own limit is usually lower."""
MAX_EXPLICIT_PASSAGES = 10_000
"""Most explicit passages in one what-if request."""


class ApiRequest(BaseModel):
    """Base of request bodies: no unknown fields, finite floats, immutable."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class ApiResponse(BaseModel):
    """Base of response bodies."""

    model_config = ConfigDict(extra="forbid")


# ----- errors ---------------------------------------------------------------------------


class FieldError(ApiResponse):
    """One invalid part of a request."""

    loc: list[str | int] = Field(description="Where: e.g. ['body', 'horizon', 'trains'].")
    message: str = Field(description="What was wrong and what was expected.")
    type: str = Field(description="Machine-readable kind of the problem.")


class ErrorDetail(ApiResponse):
    """What went wrong."""

    status: int = Field(ge=400, le=599, description="The HTTP status code.")
    code: str = Field(description="Machine-readable error kind, e.g. 'validation_error'.")
    message: str = Field(description="What was wrong and what was expected.")
    fields: list[FieldError] = Field(default_factory=list, description="Invalid fields, if any.")


class ErrorBody(ApiResponse):
    """Body of every error response."""

    error: ErrorDetail


# ----- service ----------------------------------------------------------------------------


class HealthPublic(ApiResponse):
    """Liveness: the process answers."""

    status: Literal["ok"] = "ok"


class ReadyPublic(ApiResponse):
    """Readiness: JIT warmed up and the twin state loaded (or reachable over Zenoh)."""

    ready: bool
    reason: str | None = Field(None, description="Why not ready, if not.")
    mode: Literal["in-process", "zenoh", "memory"]
    lines: list[str]


class VersionPublic(ApiResponse):
    """Build and version information."""

    name: str
    version: str
    api_version: str
    mode: Literal["in-process", "zenoh", "memory"]
    build_commit: str | None = Field(None, description="From LUBTWIN_BUILD_COMMIT, if set.")
    python: str
    numba: str
    numpy: str
    fastapi: str
    zenoh: str
    lines: list[str]


# ----- lines and state --------------------------------------------------------------------


class CurveInfo(ApiResponse):
    """A curve of a track (geometry only)."""

    id: str
    start_m: float = Field(description="Start of the entry transition (m).")
    end_m: float = Field(description="End of the exit transition (m).")
    radius_m: float = Field(description="Radius of the circular part (m).")
    outer_rail: RailSide


QUANTITY_UNITS: dict[str, str] = {
    "mu": "-",
    "lubricant": "mg/segment",
    "chainage": "m",
    "event_time": "ns UTC",
}
"""The units a page shows next to the quantities of a line (``LinePublic.units``)."""


class TrackPublic(ApiResponse):
    """A track of a line.

    Chainage runs from 0 at the track's start and increases in its running direction. A track
    that is ``reverse_of`` another (the second track of a double-track line) is that track's
    alignment run the other way: its chainage x lies at ``length_m - x`` of the other's,
    its curves turn the other way (the outer rail swaps sides), its gradients change sign.
    """

    id: str
    reverse_of: str | None = Field(
        None,
        description="The track whose alignment this one runs the other way (its geometry is "
        "derived, mirrored); null for a track with its own geometry.",
    )
    reference_track: str = Field(
        description="The track whose chainage this one's maps to: reverse_of, else itself.",
    )
    chainage_direction: Literal["same", "opposite"] = Field(
        description="This track's chainage against the reference track's: `same` "
        "(x_ref = x) or `opposite` (x_ref = length_m - x, for a reverse_of track), x in m.",
    )
    length_m: float = Field(description="Track length (m).")
    segment_length_m: float = Field(description="Segment length dx (m).")
    n_segments: int = Field(ge=1)
    curves: list[CurveInfo]
    lubricators: list[str] = Field(description="Ids of the lubricators on this track.")


class LinePublic(ApiResponse):
    """A served line and where its state stands."""

    id: str
    name: str
    time_zone: str = Field(description="IANA time zone; a service day is a local day.")
    consists: list[str]
    tracks: list[TrackPublic]
    seq: int = Field(ge=0, description="Sequence number of the current state.")
    event_time_ns: int = Field(ge=0, description="Watermark: latest event time seen (ns UTC).")
    mu_lub: float = Field(
        gt=0.0, le=1.0,
        description="Friction coefficient of a fully lubricated flange contact (-): mu's floor.",
    )
    mu_dry: float = Field(
        gt=0.0, le=1.0, description="Friction coefficient of a dry flange contact (-): mu's ceiling.",
    )
    tor_mu_fm: float | None = Field(
        None, gt=0.0, le=1.0,
        description="Top-of-rail mu a friction modifier holds (-): adhesion_mu's floor.",
    )
    tor_mu_dry: float | None = Field(
        None, gt=0.0, le=1.0, description="Top-of-rail mu of a dry rail (-): adhesion_mu's ceiling.",
    )
    alarms: AlarmThresholds | None = Field(
        None, description="The line's alarm thresholds: the traction and braking minimum mu "
        "the live page draws on the adhesion plot (schemas.alarms).",
    )
    units: dict[str, str] = Field(
        default_factory=lambda: dict(QUANTITY_UNITS),
        description="Unit of each quantity the line's responses and stream carry.",
    )


class CurveSummaryPublic(CurveSummary):
    """A curve over its outer rail, as the state summary holds it (units in the names)."""

    model_config = ConfigDict(extra="forbid")


class ZoneSummaryPublic(ZoneSummary):
    """A lubricator's zone on one rail, as the state summary holds it (units in the names)."""

    model_config = ConfigDict(extra="forbid")


class LastEventPublic(ApiResponse):
    """The newest applied event and the state's sequence number."""

    line: str
    seq: int = Field(ge=0)
    event_time_ns: int = Field(ge=0, description="Watermark (ns UTC).")
    last_event_id: str | None


class FieldPublic(ApiResponse):
    """A rail's fields over a chainage range, in track chainage order.

    Values are rounded to 1e-6; ``format=binary`` gives the exact float32 values.
    """

    line: str
    track: str
    rail: RailSide
    seq: int = Field(ge=0, description="Sequence number of the state the values belong to.")
    event_time_ns: int = Field(ge=0, description="Event time of that state (ns UTC).")
    first_chainage_m: float = Field(ge=0.0, description="Start of the first segment (m).")
    segment_length_m: float = Field(gt=0.0, description="Segment length (m).")
    count: int = Field(ge=0, description="Number of segments.")
    mu: list[float] | None = Field(None, description="Published friction coefficient (-).")
    lubricant_mg: list[float] | None = Field(
        None, description="Lubricant on the gauge face (mg/segment)."
    )
    adhesion_mu: list[float] | None = Field(
        None, description="Top-of-rail friction coefficient (-): the adhesion a tread meets in "
        "traction and braking; the tread touches the whole range.",
    )
    mu_p10: list[float] | None = Field(
        None, description="With the assimilation ensemble on: the 10th percentile of its "
        "members' gauge-face mu (-); absent with it off (docs/model.md, section 10).",
    )
    mu_p50: list[float] | None = Field(None, description="The members' median mu (-).")
    mu_p90: list[float] | None = Field(None, description="The members' 90th percentile of mu (-).")
    adhesion_mu_p10: list[float] | None = Field(
        None, description="With the ensemble's members' top of rail on: the 10th percentile of "
        "their top-of-rail mu (-); absent with it off (docs/model.md, section 10).",
    )
    adhesion_mu_p50: list[float] | None = Field(
        None, description="The members' median top-of-rail mu (-)."
    )
    adhesion_mu_p90: list[float] | None = Field(
        None, description="The members' 90th percentile of top-of-rail mu (-)."
    )
    contact_spans: list[tuple[int, int]] = Field(
        description="Where a flange touches the rail within this range: [first, end) indices "
        "into these values (end exclusive), as in the bus field's FieldMeta. Outside them mu "
        "is what a flange would meet; no wheel of the line's consists touches there.",
    )


# ----- lubricators ------------------------------------------------------------------------


class LubricatorUpdate(LubricatorChange):
    """PATCH body: a desired change of the live lubricator, sent through the command path.

    The command is stored at the twin's current event time (its watermark) and sent to the
    unit; it takes effect when the unit's gateway reports it applied it. Fields apply to the
    newest desired setting (or, with none pending, the reported one).
    """

    command_id: str | None = Field(
        None, pattern=EVENT_ID,
        description="Unique id of the command (default: generated); a repeat is refused (409).",
    )


class LubricatorOverride(LubricatorChange):
    """A what-if override of one lubricator (the live lubricator is not changed)."""


class LubricatorPublic(ApiResponse):
    """A lubricator: where it is, what it is set to do, and its health."""

    id: str
    track: str
    chainage_m: float = Field(ge=0.0, description="Position on its track (m).")
    rails: list[RailSide]
    applicator_length_m: float = Field(gt=0.0, description="Rail applicator length (m).")
    controller: Controller = Field(description="The controller the model runs (reported).")
    enabled: bool = Field(description="Whether it fires (reported).")
    dose_g: float = Field(
        ge=0.0, description="Grease per flange wheel (per_wheel) or per shot (pulses) (g).",
    )
    health: LubricatorHealthReport
    settings: LubricatorSettingsReport = Field(
        description="Desired and reported settings; unconfirmed when the unit has not "
        "reported a desired setting within the daemon's confirm timeout.",
    )


class LubricatorUpdated(ApiResponse):
    """The command was stored and sent to the unit as desired; the lubricator as it is now.

    The model keeps running the reported settings until the unit reports this command.
    """

    accepted: Literal[True] = True
    status: Literal["desired"] = Field(
        "desired", description="Pending: sent to the unit, in effect once it reports it.",
    )
    command_id: str
    seq: int = Field(ge=0, description="Sequence number of the state after the command.")
    lubricator: LubricatorPublic


# ----- what-if ----------------------------------------------------------------------------


class TrainsHorizon(ApiRequest):
    """The next ``trains`` passages of the line's traffic pattern (all tracks, by exit)."""

    type: Literal["trains"]
    trains: int = Field(ge=1, le=MAX_HORIZON_TRAINS, description="Number of passages.")


class HoursHorizon(ApiRequest):
    """Every passage of the line's traffic pattern entering in the next ``hours``."""

    type: Literal["hours"]
    hours: float = Field(gt=0.0, le=MAX_HORIZON_HOURS, description="Hours of traffic (h).")


class PassageSpec(ApiRequest):
    """One explicit passage, timed from the horizon start."""

    track: str = Field(min_length=1, max_length=64, description="Track id.")
    consist: str = Field(min_length=1, max_length=64, description="Consist id.")
    direction: Literal["forward", "reverse"] | None = Field(
        None, description="Against (reverse) or with the running direction (default).",
    )
    exit_offset_s: float = Field(
        ge=0.0, le=MAX_HORIZON_HOURS * 3600.0,
        description="Exit time after the horizon start (s); passages are applied by exit time.",
    )
    mean_speed_m_s: float | None = Field(
        None, gt=0.0, le=150.0, description="Mean speed (m/s); default the speed profile's.",
    )


class PassagesHorizon(ApiRequest):
    """An explicit list of passages."""

    type: Literal["passages"]
    passages: list[PassageSpec] = Field(min_length=1, max_length=MAX_EXPLICIT_PASSAGES)


Horizon = Annotated[TrainsHorizon | HoursHorizon | PassagesHorizon, Field(discriminator="type")]


class WhatIfRequest(ApiRequest):
    """A what-if dosing query: a horizon of traffic and overrides per lubricator.

    It runs on a copy of the current state; the baseline is what the twin predicts with the
    lubricators' current settings, the scenario the same with the overrides.
    """

    horizon: Horizon
    overrides: dict[str, LubricatorOverride] = Field(
        default_factory=dict, max_length=500,
        description="Lubricator id, or a shell-style pattern of ids (`T1-*`, `T?-C4-1`), to the "
        "change of its settings; matched as in a replay's override file: a key naming no "
        "lubricator, or a lubricator two keys name, is refused (422).",
    )
    tracks: list[str] | None = Field(
        None, min_length=1, max_length=64,
        description="Tracks to simulate and report (default all).",
    )
    include_fields: bool = Field(False, description="Add the mu field of every rail at the end.")


class CurveFigures(ApiResponse):
    """A curve's outer rail over the horizon (baseline or scenario)."""

    lubricated_length_m: float = Field(ge=0.0, description="At the end of the horizon (m).")
    lubricated_length_mean_m: float = Field(
        ge=0.0, description="Mean over the passages of the horizon, after each (m).",
    )
    mu_min: float = Field(description="Published mu at the end, minimum over the curve (-).")
    mu_mean: float = Field(description="Published mu at the end, mean over the curve (-).")
    mu_max: float = Field(description="Published mu at the end, maximum over the curve (-).")
    mu_mean_horizon: float = Field(
        description="Mean published mu over the curve and the passages of the horizon (-).",
    )
    mu_mean_p10: float | None = Field(
        None, description="With the assimilation ensemble on: the 10th percentile over its "
        "members of their mean mu over the curve at the end (-): the twin's uncertainty of "
        "mu_mean given its parameters' spread (docs/model.md, section 10). Absent with it off.",
    )
    mu_mean_p90: float | None = Field(
        None, description="The members' 90th percentile of the curve's mean mu at the end (-).",
    )
    tor_mu_mean_p10: float | None = Field(
        None, description="With the ensemble's members' top of rail on: the 10th percentile "
        "over its members of their mean top-of-rail mu over the curve, both rails, at the end "
        "(-; docs/model.md, section 10). Absent with it off.",
    )
    tor_mu_mean_p90: float | None = Field(
        None, description="The members' 90th percentile of the curve's mean top-of-rail mu (-).",
    )
    tor_mu_min: float = Field(
        ge=0.0, le=2.0, description="Lowest top-of-rail mu over the curve, both rails, at the "
        "end of the horizon (-): the adhesion left for traction and braking.",
    )
    tor_mu_mean: float = Field(
        ge=0.0, le=2.0,
        description="Mean top-of-rail mu over the curve, both rails, at the end (-).",
    )
    grease_g: float = Field(
        ge=0.0, description="Grease dispensed by the flange greasers in it (gauge face; g).",
    )
    tor_grease_g: float = Field(
        ge=0.0, description="Product dispensed by the top-of-rail units in it (g).",
    )
    consumed_g: float = Field(ge=0.0, description="Grease consumed by friction on it (g).")
    on_rail_g: float = Field(ge=0.0, description="Grease on its outer rail at the end (g).")
    energy_j: float = Field(ge=0.0, description="Friction energy on its outer rail (J).")
    dry_energy_j: float = Field(ge=0.0, description="The same if the rail were dry (J).")
    energy_saving_j: float = Field(description="dry_energy_j - energy_j (J).")
    wear_ug: float = Field(ge=0.0, description="Wear of thesis eq. 22 (µg).")
    wear_index_n_mm2: float = Field(
        ge=0.0, description="Mean T-gamma/A wear index over the horizon's flange contacts (N/mm²).",
    )
    wear_regime: str = Field(description="Regime of that index: none, mild, severe, catastrophic.")
    dry_wear_regime: str = Field(description="Regime if the rail were dry.")
    tor_energy_j: float = Field(
        ge=0.0, description="The top of rail's friction energy, over the curve, both rails (J).",
    )
    tor_dry_energy_j: float = Field(
        ge=0.0, description="The same on a dry top of rail (mu_dry; J).",
    )
    tor_energy_saving_j: float = Field(description="tor_dry_energy_j - tor_energy_j (J).")


class CurveWhatIf(ApiResponse):
    """One curve, baseline and scenario side by side."""

    curve: str
    track: str
    outer_rail: RailSide
    radius_m: float
    start_m: float
    end_m: float
    lubricators: list[str] = Field(description="Lubricators standing in the curve.")
    changed: bool = Field(
        description="The scenario's figures of this curve differ from the baseline's (false "
        "where an override leaves it as it is, e.g. upstream of the changed lubricator, or an "
        "override equal to the current settings).",
    )
    baseline: CurveFigures
    scenario: CurveFigures


class LubricatorFigures(ApiResponse):
    """A lubricator over the horizon (baseline or scenario)."""

    controller: Controller
    enabled: bool
    grease_g: float = Field(ge=0.0, description="Grease dispensed (g).")
    shots: int = Field(ge=0, description="Dispenses fired.")
    reservoir_kg: float = Field(ge=0.0, description="Reservoir level at the end (kg).")
    zone_lubricated_length_m: float = Field(
        ge=0.0, description="Lubricated length of its zones at the end (m).",
    )
    zone_energy_saving_j: float = Field(description="Energy saved against dry in its zones (J).")


class LubricatorWhatIf(ApiResponse):
    """One lubricator, baseline and scenario side by side."""

    id: str
    track: str
    overridden: bool = Field(description="An override names it (by its id or a pattern).")
    changed: bool = Field(
        description="Its scenario settings differ from its current ones (an override equal "
        "to the current settings is no change).",
    )
    baseline: LubricatorFigures
    scenario: LubricatorFigures


class TotalsFigures(ApiResponse):
    """Every reported track over the horizon (baseline or scenario)."""

    grease_g: float = Field(ge=0.0, description="Grease dispensed by the flange greasers (g).")
    tor_grease_g: float = Field(
        ge=0.0, description="Product dispensed by the top-of-rail units (g).",
    )
    tor_balance: GreaseBalanceReport | None = Field(
        default=None,
        description="The top of rail's balance over the horizon (g), as ``balance`` is the "
        "gauge face's.",
    )
    tor_zone_balances: list[ZoneBalanceReport] = Field(
        default_factory=list,
        description="The same per top-of-rail zone of the reported tracks (g).",
    )
    consumed_g: float = Field(ge=0.0, description="Grease consumed by friction (g).")
    energy_j: float = Field(ge=0.0, description="Friction energy, every rail (J).")
    dry_energy_j: float = Field(ge=0.0, description="The same if every rail were dry (J).")
    energy_saving_j: float = Field(description="dry_energy_j - energy_j (J).")
    tor_energy_j: float = Field(
        ge=0.0, description="The top of rail's friction energy, every tread on every rail (J).",
    )
    tor_dry_energy_j: float = Field(
        ge=0.0, description="The same on a dry top of rail (mu_dry; J).",
    )
    tor_energy_saving_j: float = Field(description="tor_dry_energy_j - tor_energy_j (J).")
    balance: GreaseBalanceReport = Field(
        description="Grease balance of the reported tracks over the horizon (g): opening + "
        "dispensed = consumed + on rails + on_wheels (net carried off the tracks on the "
        "trains' wheels) + lost by cause (docs/model.md).",
    )
    zone_balances: list[ZoneBalanceReport] = Field(
        default_factory=list,
        description="The same per zone of the reported tracks (g): opening + dispensed + "
        "carried_in = consumed + on_rail + lost + carried_out (docs/model.md).",
    )


class WhatIfTotals(ApiResponse):
    """Totals side by side."""

    baseline: TotalsFigures
    scenario: TotalsFigures


class FieldWhatIf(ApiResponse):
    """A rail's published mu at the end of the horizon (rounded to 1e-6)."""

    track: str
    rail: RailSide
    first_chainage_m: float
    segment_length_m: float
    baseline_mu: list[float]
    scenario_mu: list[float]
    baseline_adhesion_mu: list[float] = Field(description="Top-of-rail mu at the end (-).")
    scenario_adhesion_mu: list[float] = Field(description="Top-of-rail mu at the end (-).")
    contact_spans: list[tuple[int, int]] = Field(
        description="Where a flange touches the rail: [first, end) segment indices (end "
        "exclusive), as in the bus field's FieldMeta.",
    )


class HorizonPublic(ApiResponse):
    """The traffic the what-if ran."""

    type: Literal["trains", "hours", "passages"]
    start_time_ns: int = Field(
        ge=0, description="Start (ns UTC): the watermark, or the next service day's start.",
    )
    start_source: Literal["watermark", "next_service_day"]
    end_time_ns: int = Field(ge=0, description="Exit time of the last passage (ns UTC).")
    passages: int = Field(ge=0, description="Passages on the reported tracks.")
    per_track: dict[str, int] = Field(description="Passages per reported track.")


class WhatIfResponse(ApiResponse):
    """Baseline and scenario side by side, per curve, per lubricator and in total."""

    line: str
    seq: int = Field(
        ge=0,
        description="Sequence number of the state the what-if copied; under a stream of events "
        "a copy is reused for a few seconds, so it may lag the live state.",
    )
    horizon: HorizonPublic
    tracks: list[str] = Field(description="Tracks simulated and reported.")
    rerun_tracks: list[str] = Field(
        description="Tracks the scenario was run on (an override changes them); the others "
        "reuse the baseline.",
    )
    baseline_cached: bool = Field(description="The baseline came from the cache.")
    elapsed_ms: float = Field(ge=0.0, description="Server time spent (ms).")
    curves: list[CurveWhatIf]
    lubricators: list[LubricatorWhatIf]
    totals: WhatIfTotals
    fields: list[FieldWhatIf] | None = None


MAX_RESIDUALS_LIMIT = 1000
"""Most residuals one ``GET /v1/lines/{line}/residuals`` lists (the daemon's answer bound,
``schemas.measurements.MAX_RESIDUALS_ANSWER``)."""


class CurveResidualsPublic(ApiResponse):
    """The residual aggregates of one curve (or ``tangent``), interface and quantity.

    ``bias`` is the mean and ``rms`` the root mean square of ``measured - predicted`` over
    the residuals the twin keeps, in the unit of ``quantity`` (mu: -, film_g_per_m: g/m,
    lubricant_seen: 1 seen / 0 not); ``last_*`` is the newest reading in event time.
    """

    track: str
    curve: str = Field(description="Curve id, or 'tangent' off every curve.")
    interface: Literal["gauge_face", "top_of_rail"]
    quantity: Literal["mu", "film_g_per_m", "lubricant_seen"]
    count: int = Field(ge=0)
    bias: float
    rms: float = Field(ge=0.0)
    last_time_ns: int = Field(description="Event time of the newest reading (ns UTC).")
    last_measured: float
    last_predicted: float


class ResidualsPublic(ApiResponse):
    """Field readings against the twin: per-curve aggregates and the newest residuals."""

    line: str
    seq: int = Field(ge=0, description="Sequence number of the state described.")
    kept: int = Field(ge=0, description="Residuals the twin keeps, of every track.")
    curves: list[CurveResidualsPublic] = Field(
        description="Aggregates per track, curve, interface and quantity (filtered by track, "
        "curve and interface; they are not kept per rail)."
    )
    residuals: list[Residual] = Field(
        max_length=MAX_RESIDUALS_LIMIT,
        description="The newest residuals that pass the filters, newest first in event time.",
    )


# ----- optimisation jobs ------------------------------------------------------------------

MAX_OPTIMISE_HOURS = 336.0
"""Longest optimisation horizon a request may name (h); the server's own limit is lower."""
DAY_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
"""A recorded day's name: a file name of the server's day directory without ``.mcap``."""
JOB_ID = r"^[0-9a-f]{32}$"
"""An optimisation job's id (as POST returned it)."""


class OptimiseHoursHorizon(ApiRequest):
    """Every passage of the line's traffic pattern entering in the next ``hours``."""

    type: Literal["hours"]
    hours: float = Field(gt=0.0, le=MAX_OPTIMISE_HOURS, description="Hours of traffic (h).")


class OptimiseDayHorizon(ApiRequest):
    """The passages of a recorded traffic day the server holds (``configs/days/<day>.mcap``)."""

    type: Literal["day"]
    day: str = Field(
        pattern=DAY_NAME,
        description="Name of the recorded day: a file of the server's day directory without "
        "`.mcap`, e.g. `demo-2026-12-14`.",
    )


OptimiseHorizon = Annotated[
    OptimiseHoursHorizon | OptimiseDayHorizon, Field(discriminator="type")
]


class OptimiseRequest(ApiRequest):
    """POST body of an optimisation: its horizon of traffic and optional target overrides."""

    horizon: OptimiseHorizon
    targets: OptimiseTargets | None = Field(
        None,
        description="Targets for this job only: each key given (flange, curves, top_of_rail, "
        "adhesion_min_mu, refill_interval_days, settings, lubricators) replaces the line "
        "config's `optimise:` key of that name; the others stay the line's.",
    )


class AppliedSetting(ApiResponse):
    """What applying a proposal did for one lubricator."""

    lubricator: str
    outcome: Literal["sent", "unchanged"] = Field(
        description="sent: a command with the proposed settings went to the unit as desired; "
        "unchanged: its newest desired (else reported) settings are the proposal already.",
    )
    controller: Controller = Field(description="The proposed controller settings.")
    enabled: bool = Field(description="The proposed on/off.")
    command_id: str | None = Field(None, description="The command's id (sent only).")
    seq: int | None = Field(
        None, ge=0, description="Sequence number of the state after the command (sent only).",
    )


class OptimiseApplied(ApiResponse):
    """The proposal of a job sent to the units as desired settings, per lubricator.

    Each command goes through the daemon's command path like a PATCH of the lubricator: it is
    stored and sent to the unit, and takes effect when the unit reports it applied it.
    """

    job: str = Field(pattern=JOB_ID)
    line: str
    applied_at: dt.datetime = Field(description="When it was applied (UTC).")
    sent: int = Field(ge=0, description="Commands sent.")
    lubricators: list[AppliedSetting]


class OptimiseJobPublic(ApiResponse):
    """An optimisation job: where it stands and, once done, its proposal."""

    id: str = Field(pattern=JOB_ID, description="The job's id.")
    line: str
    status: Literal["queued", "running", "done", "failed", "cancelled"] = Field(
        description="queued (waiting for the line's running job), running, done (result "
        "below), failed (error says why), cancelled.",
    )
    progress: float = Field(ge=0.0, le=1.0, description="Fraction of the search done (-).")
    message: str = Field(description="What the job is doing, or how it ended.")
    queue_position: int | None = Field(
        None, ge=1, description="Place in the line's queue while queued (1: next).",
    )
    cancel_requested: bool = Field(description="A cancel was asked for (DELETE).")
    created_at: dt.datetime = Field(description="When it was submitted (UTC).")
    started_at: dt.datetime | None = Field(None, description="When it started running (UTC).")
    finished_at: dt.datetime | None = Field(None, description="When it ended (UTC).")
    request: OptimiseRequest = Field(description="What was asked.")
    error: str | None = Field(None, description="Why it failed (status failed).")
    result: OptimiseResult | None = Field(None, description="The proposal (status done).")
    applied: OptimiseApplied | None = Field(
        None, description="What applying the proposal sent, once it was applied.",
    )
