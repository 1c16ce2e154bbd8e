"""The summary message a daemon publishes on ``lubtwin/<line>/summary`` (SPEC §3, §5).

Curves and zones are the figures ``twin.summary`` computes into these models (definitions
there; units in the docstrings and names here: field descriptions would change the published
schema). The models are the shape of the message, its JSON Schema generated from them; they
do not depend on the model.
"""

from typing import Literal

from pydantic import BaseModel, Field

from schemas.alarms import AlarmMessage
from schemas.lubricator import Controller
from schemas.measurements import CurveResiduals
from schemas.parameter_estimate import ParameterEstimateReport


class ZoneSummary(BaseModel):
    """A lubricator's zone on one rail after a passage (SPEC §1, §3, §4).

    Chainages in m; masses in mg, except the reservoir level in kg; energies in J.
    """

    lubricator: str
    track: str
    rail: str
    start_m: float  # chainage of the zone's first segment's start (m)
    end_m: float  # chainage of the zone's end (m), exclusive
    applied_mg: float  # entered this rail from this lubricator in the passage (mg)
    consumed_mg: float  # consumed by friction in the zone in the passage (mg)
    on_rail_mg: float  # left on the rail in the zone after the passage (mg)
    lubricated_length_m: float  # published mu < mu_mid in the zone (m)
    energy_j: float  # frictional energy of the passage in the zone, all wheels (J)
    dry_energy_j: float  # the same for a dry passage (J)
    energy_saving_j: float  # dry_energy_j - energy_j (J)
    reservoir_kg: float  # the lubricator's reservoir level (kg)
    low_level: bool  # reservoir below its low-level alert threshold


class CurveSummary(BaseModel):
    """A curve's outer rail after a passage (SPEC §3 "Curves", §4).

    Friction coefficients (-), lengths (m), lubricant (mg), energies (J), wear (µg), wear
    index (N/mm², the area-weighted mean over the passage's flange contacts, module docs).
    """

    curve: str
    track: str
    outer_rail: str
    radius_m: float
    start_m: float
    end_m: float
    mu_min: float  # published field over the outer rail (-)
    mu_mean: float
    mu_max: float
    lubricated_length_m: float
    on_rail_mg: float
    over_lubrication_g: float  # on the outer rail beyond mu within 1 % of mu_lub (g; waste)
    energy_j: float
    dry_energy_j: float
    energy_saving_j: float
    wear_ug: float
    dry_wear_ug: float
    wear_saving_ug: float
    flange_contact_length_m: float  # metres where at least one wheel is in flange contact
    wear_index_n_mm2: float
    wear_regime: str
    dry_wear_index_n_mm2: float
    dry_wear_regime: str
    # the top of rail over both rails of the curve (issue 12; twin.summary module docs)
    tor_mu_mean: float = Field(description="Mean top-of-rail mu, both rails (-).")
    tor_mu_min: float = Field(description="Lowest top-of-rail mu, both rails (-).")
    tor_energy_kj: float = Field(description="The treads' frictional energy, both rails (kJ).")
    tor_saving_pct: float = Field(
        description="Tread energy saved against a dry top of rail (%; 0 without a passage).",
    )
    tor_wear_ug: float = Field(
        description="The treads' wear on both rails, thesis eq. 22 (µg; 0 without a passage).",
    )
    tor_dry_wear_ug: float = Field(description="The same on a dry top of rail (µg).")
    tor_wear_index_n_mm2: float = Field(
        description="The treads' mean wear index E / (dx A), both rails (N/mm²).",
    )
    tor_wear_regime: str = Field(description="Its regime of eq. 22 (none/mild/severe/...).")
    tor_dry_wear_index_n_mm2: float = Field(description="The same on a dry top of rail (N/mm²).")
    tor_dry_wear_regime: str = Field(description="Its regime of eq. 22 on a dry top of rail.")


class ZoneBalanceReport(BaseModel):
    """Where one zone's grease went since the state began (g), docs/model.md.

    opening + dispensed + carried_in = consumed + on_rail + lost (by cause) + carried_out, to
    float64 rounding. A zone is a lubricator's on one rail (``lubricator``) or a rail's
    stretch before its first lubricator (``lubricator`` None); the fleet's wheels are the
    line's one other part (``SummaryMessage.wheel_balance``: ``track`` and ``rail`` empty,
    ``on_rail_g`` what the wheels hold).
    """

    track: str
    rail: str
    lubricator: str | None = Field(description="The zone's lubricator; None: upstream stretch.")
    start_m: float = Field(description="Chainage of the zone's start (m).")
    end_m: float = Field(description="Chainage of the zone's end, exclusive (m).")
    opening_g: float = Field(description="On its segments when its ledger began (g).")
    dispensed_g: float = Field(description="Wheel doses and rail deposits landed on it (g).")
    carried_in_g: float = Field(description="Brought across its boundaries by the wheels (g).")
    consumed_g: float = Field(description="Consumed by friction on it (g).")
    on_rail_g: float = Field(description="On its segments now (g).")
    lost_g: dict[str, float] = Field(description="Lost on it, by cause (g).")
    lost_total_g: float
    carried_out_g: float = Field(description="Taken across its boundaries by the wheels (g).")
    residual_g: float = Field(description="What the balance fails to account for (g).")


class TrackSummaryReport(BaseModel):
    """One track: every curve over its outer rail, every lubricator zone."""

    curves: list[CurveSummary]
    zones: list[ZoneSummary]
    last_passage: str | None = Field(description="Event id of the newest applied passage.")
    balances: list[ZoneBalanceReport] = Field(
        default_factory=list,
        description="Per rail its upstream stretch, then every zone: the grease balance (g).",
    )
    tor_balances: list[ZoneBalanceReport] = Field(
        default_factory=list,
        description="The same of the top of rail: per rail its upstream stretch, then every "
        "top-of-rail unit's zone, the friction modifier's balance (g).",
    )


class LubricatorHealthReport(BaseModel):
    """A lubricator's reservoir and whether its reported shots match its settings."""

    reservoir_kg: float = Field(ge=0.0, description="Reservoir level (kg).")
    reservoir_source: Literal["reported", "modelled"]
    low_level: bool = Field(description="Level below the lubricator's low-level threshold.")
    expected_g: float = Field(ge=0.0, description="Grease its settings give recent trains (g).")
    reported_g: float = Field(ge=0.0, description="Grease it reported for those trains (g).")
    trains: int = Field(ge=0, description="Recent trains compared.")
    status: str = Field(description="ok, disabled, no trains yet, or what differs.")


class SettingsStateReport(BaseModel):
    """A unit's settings as the twin wants them (desired) and as the unit applied them."""

    controller: Controller
    enabled: bool
    command_id: str | None = Field(description="The command it came from (None: the config's).")
    time_ns: int | None = Field(description="Event time of the command or report (ns UTC).")


class LubricatorSettingsReport(BaseModel):
    """Desired and reported settings of a lubricator; the model runs the reported ones."""

    reported: SettingsStateReport
    desired: SettingsStateReport | None = Field(
        description="The newest desired setting not yet reported (None: none pending).",
    )
    pending: int = Field(ge=0, description="Desired settings sent and not yet reported.")
    unconfirmed: bool = Field(
        description="A desired setting waits longer than the confirm timeout (event time).",
    )


class CountersReport(BaseModel):
    """Event counts since the state began."""

    accepted: int
    rejected: int
    duplicates: int
    passages_applied: int
    reapplied: int
    late_dispenses: int
    orphan_dispenses: int
    late_passages: int


class GreaseBalanceReport(BaseModel):
    """Where the grease went since the state began (g), docs/model.md.

    opening + dispensed = consumed + on rails + on wheels + lost (by cause), to float64
    rounding; ``residual_g`` is what it fails to account for.
    """

    opening_g: float
    dispensed_g: float
    consumed_g: float
    on_rails_g: float
    on_wheels_g: float
    lost_g: dict[str, float]
    lost_total_g: float
    residual_g: float


class SummaryMessage(BaseModel):
    """``lubtwin/<line>/summary``: published after every batch of applied events."""

    line: str
    seq: int = Field(ge=0, description="Sequence number of the state described.")
    event_time_ns: int = Field(description="Event time of that state (ns UTC).")
    last_event_id: str | None
    tracks: dict[str, TrackSummaryReport]
    lubricators: dict[str, LubricatorHealthReport]
    settings: dict[str, LubricatorSettingsReport] = Field(
        default_factory=dict, description="Per lubricator: desired and reported settings.",
    )
    counters: CountersReport
    balance: GreaseBalanceReport = Field(
        description="The line's grease balance since the state began (g).",
    )
    wheel_balance: ZoneBalanceReport | None = Field(
        default=None,
        description="The fleet's wheels as a part of the line (g): with every track's zones "
        "it adds up to ``balance``.",
    )
    tor_balance: GreaseBalanceReport | None = Field(
        default=None,
        description="The top of rail's balance (the friction modifier; g): opening + "
        "dispensed = consumed + on rails + on wheels + lost, as ``balance`` is the gauge face's.",
    )
    tor_wheel_balance: ZoneBalanceReport | None = Field(
        default=None,
        description="The wheels' treads as a part of the line (g): with every track's "
        "``tor_balances`` it adds up to ``tor_balance``.",
    )
    alarms: list[AlarmMessage] | None = Field(
        default=None,
        description="The daemon's active alarms (schemas.alarms), by alarm_id; absent where "
        "no alarm monitor runs (offline replay, what-if).",
    )
    parameters: ParameterEstimateReport | None = Field(
        default=None,
        description="With the ensemble on: the members' parameter estimate (per track, the "
        "line's, a config fragment; schemas.parameter_estimate); absent with it off.",
    )
    residuals: dict[str, dict[str, dict[str, CurveResiduals]]] | None = Field(
        default=None,
        description="Residuals of field readings (measured - predicted) per track, per curve "
        "(or 'tangent'), per '<interface>/<quantity>' (e.g. 'gauge_face/mu'): count, bias, "
        "RMS and the newest reading, over the residuals kept; absent before the first one.",
    )
