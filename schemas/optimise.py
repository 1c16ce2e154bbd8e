"""The dosing optimiser (issue 14): the targets a line sets, its progress and its result.

Targets (``OptimiseTargets``, the ``optimise:`` block of a line config, every key optional):

- **gauge face**, by radius class (``FlangeTarget``): on the outer rail of every curve with a
  radius below ``radius_below_m``, the published flange mu at most ``mu_max`` over at least
  ``min_fraction`` of the rail where flanges touch it. Default one class: mu <= 0.2 on >= 80 %
  of curves below 1000 m. 0.2 is the upper end of the lubricated gauge-face band "below about
  0.1-0.2" (SPEC §6, EN 15427 practice; the line's ``flange_mu_high`` alarm uses it too);
  1000 m is seed 000's placement radius (SPEC §3); 80 % is an assumption (the transitions'
  first metres and the metres before a unit standing inside its curve stay dry).
- **top of rail** (``TopOfRailTarget``): where a friction-modifier unit acts — from the unit
  to ``reach_m`` downstream on each rail it treats — the top-of-rail mu inside
  [``mu_min``, ``mu_max``] = [0.30, 0.40] (SPEC §6 "Friction bands": FM target 0.30-0.40,
  L.B. Foster; below about 0.30 traction and braking suffer) over ``min_fraction`` of it.
  ``reach_m`` 210 m: Medellín's "effective lubrication distance" of the HLK unit (SPEC §6);
  ``min_fraction`` 0.8 is an assumption.
- **adhesion**: the top-of-rail mu everywhere, all the horizon, at least the traction minimum
  (``adhesion_min_mu``; default the line's ``alarms.traction_mu``, 0.15, which
  ``schemas.alarms`` cites: SPEC §6, Rail Traction low-adhesion manual).
- **reservoir**: each lubricator's reservoir lasts until its next planned refill
  (``refill_interval_days``; 14 days, an assumption: a fortnightly maintenance visit).
- **settings** each controller allows (``SettingsRange``): pulses and every-N-trains ranges,
  a per-wheel dose range and step, whether it may be switched off. Defaults (assumptions):
  1..6 pulses, every 1..10 trains, 0.5..10 g in 0.5 g steps, off allowed.

Result (``OptimiseResult``): per lubricator today's and the proposed settings and what they
cost; per target curve the coverage with both; totals, the front of grease per day against
coverage, and the targets that cannot be met with why. Fractions are 0..1; grease in g
(per day: over the horizon's days); mu dimensionless.
"""

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from schemas.common import ConfigModel
from schemas.lubricator import Controller, LubricatorChange, LubricatorKind, RailSide

# ----- targets (line config) --------------------------------------------------------------


class FlangeTarget(ConfigModel):
    """A radius class: gauge-face mu on the outer rail of its curves (module docs)."""

    radius_below_m: float = Field(
        1000.0, gt=0.0, le=100_000.0,
        description="Curves of radius below this (m) take this target (the smallest class "
        "whose radius_below_m is above the curve's radius).",
    )
    mu_max: float = Field(
        0.2, gt=0.0, le=1.0,
        description="Highest published flange mu (-) that counts as lubricated: 0.2 (SPEC §6, "
        "EN 15427 practice).",
    )
    min_fraction: float = Field(
        0.8, ge=0.0, le=1.0,
        description="Share (0..1) of the curve's outer rail in flange contact, averaged over "
        "the horizon's passages, that must be at or below mu_max. Assumption: 0.8.",
    )


class TopOfRailTarget(ConfigModel):
    """The friction-modifier band where a top-of-rail unit acts (module docs)."""

    mu_min: float = Field(
        0.30, ge=0.0, le=1.0, description="Lowest top-of-rail mu of the band (-): SPEC §6.",
    )
    mu_max: float = Field(
        0.40, gt=0.0, le=1.0, description="Highest top-of-rail mu of the band (-): SPEC §6.",
    )
    min_fraction: float = Field(
        0.8, ge=0.0, le=1.0,
        description="Share (0..1) of the stretch, averaged over the passages, inside the band. "
        "Assumption: 0.8.",
    )
    reach_m: float = Field(
        210.0, gt=0.0, le=10_000.0,
        description="Length of the stretch from the unit downstream (m): Medellín's effective "
        "lubrication distance, about 210 m (seed 001 §6.1, SPEC §6).",
    )


class SettingsRange(ConfigModel):
    """The settings the search may give a controller (assumptions; module docs)."""

    pulses_min: int = Field(1, ge=1, le=50, description="Fewest pulses per shot (pulses).")
    pulses_max: int = Field(6, ge=1, le=50, description="Most pulses per shot (pulses).")
    every_min: int = Field(1, ge=1, le=1000, description="Shortest interval (trains).")
    every_max: int = Field(10, ge=1, le=1000, description="Longest interval (trains).")
    dose_min_g: float = Field(
        0.5, gt=0.0, le=100.0, description="Smallest dose per wheel (g; per_wheel).",
    )
    dose_max_g: float = Field(10.0, gt=0.0, le=100.0, description="Largest dose per wheel (g).")
    dose_step_g: float = Field(0.5, gt=0.0, le=100.0, description="Dose step (g).")
    allow_off: bool = Field(True, description="The search may switch the lubricator off.")


class LubricatorTargets(ConfigModel):
    """One lubricator's own refill interval, allowed settings, or ``fixed`` (kept as it is)."""

    refill_interval_days: float | None = Field(
        None, gt=0.0, le=3650.0, description="Days to its next planned refill (default the line's).",
    )
    settings: SettingsRange | None = Field(None, description="Allowed settings (default the line's).")
    fixed: bool = Field(False, description="Keep today's settings; the search does not change it.")


class CurveTarget(ConfigModel):
    """A curve's own gauge-face target, replacing its radius class's; ``skip`` drops it."""

    mu_max: float | None = Field(None, gt=0.0, le=1.0, description="Highest flange mu (-).")
    min_fraction: float | None = Field(None, ge=0.0, le=1.0, description="Share (0..1).")
    skip: bool = Field(False, description="No gauge-face target on this curve.")


class OptimiseTargets(ConfigModel):
    """The ``optimise:`` block of a line config: what the dosing optimiser must achieve."""

    flange: tuple[FlangeTarget, ...] = Field(
        (FlangeTarget(),), max_length=16,
        description="Gauge-face targets by radius class; a curve takes the smallest class "
        "whose radius_below_m is above its radius; curves in no class have none.",
    )
    curves: dict[str, CurveTarget] = Field(
        default_factory=dict, max_length=1000,
        description="Per curve, keyed '<track>/<curve id>': its own target (or skip).",
    )
    top_of_rail: TopOfRailTarget = TopOfRailTarget()
    adhesion_min_mu: float | None = Field(
        None, ge=0.0, le=1.0,
        description="Lowest top-of-rail mu (-) anywhere over the horizon; default the line's "
        "alarms.traction_mu (0.15: SPEC §6).",
    )
    refill_interval_days: float = Field(
        14.0, gt=0.0, le=3650.0,
        description="Days to each lubricator's next planned refill: its reservoir must last "
        "them. Assumption: a fortnightly visit.",
    )
    settings: SettingsRange = SettingsRange()
    lubricators: dict[str, LubricatorTargets] = Field(
        default_factory=dict, max_length=1000, description="Per lubricator id: its own targets.",
    )

    def flange_target(self, track: str, curve: str, radius_m: float) -> FlangeTarget | None:
        """The gauge-face target of a curve (its own, else its radius class), or None."""
        own = self.curves.get(f"{track}/{curve}")
        if own is not None and own.skip:
            return None
        classes = sorted(self.flange, key=lambda c: c.radius_below_m)
        chosen = next((c for c in classes if radius_m < c.radius_below_m), None)
        if own is None:
            return chosen
        base = chosen if chosen is not None else FlangeTarget()
        return FlangeTarget(
            radius_below_m=base.radius_below_m,
            mu_max=own.mu_max if own.mu_max is not None else base.mu_max,
            min_fraction=own.min_fraction if own.min_fraction is not None else base.min_fraction,
        )

    def settings_of(self, lub_id: str) -> SettingsRange:
        """The settings a lubricator may take."""
        own = self.lubricators.get(lub_id)
        return own.settings if own is not None and own.settings is not None else self.settings

    def refill_days_of(self, lub_id: str) -> float:
        """Days to a lubricator's next refill."""
        own = self.lubricators.get(lub_id)
        if own is not None and own.refill_interval_days is not None:
            return own.refill_interval_days
        return self.refill_interval_days

    def is_fixed(self, lub_id: str) -> bool:
        """Whether the search keeps a lubricator as it is."""
        own = self.lubricators.get(lub_id)
        return own is not None and own.fixed


# ----- progress and result ----------------------------------------------------------------


class OptimiseModel(BaseModel):
    """Base of the optimiser's outputs."""

    model_config = ConfigDict(extra="forbid")


OptimiseStage = Literal["start", "bounds", "bisect", "repair", "descend", "done"]


class OptimiseProgress(OptimiseModel):
    """Where a running optimisation stands (after each round of what-if runs)."""

    stage: OptimiseStage
    round: int = Field(ge=0, description="Rounds of the search done so far.")
    runs_done: int = Field(ge=0, description="What-if runs (whole horizons) evaluated.")
    runs_planned: int = Field(ge=0, description="Estimate of the runs the search takes.")
    message: str = ""


class LubricatorSettingPublic(OptimiseModel):
    """A lubricator's settings: on or off, and its controller."""

    enabled: bool
    controller: Controller


class LubricatorProposal(OptimiseModel):
    """One lubricator: today's settings beside the proposal, and what each costs."""

    id: str
    track: str
    kind: LubricatorKind
    rails: list[RailSide]
    fixed: bool = Field(description="Kept as it is by the targets (fixed: true).")
    today: LubricatorSettingPublic
    proposed: LubricatorSettingPublic
    change: LubricatorChange | None = Field(
        description="The change to apply (an override, or a desired setting); null: unchanged.",
    )
    today_grease_g_per_day: float = Field(ge=0.0, description="Grease (product) per day (g).")
    proposed_grease_g_per_day: float = Field(ge=0.0, description="The same, proposed (g).")
    reservoir_kg: float = Field(ge=0.0, description="Reservoir level at the horizon start (kg).")
    today_reservoir_life_days: float | None = Field(
        None, ge=0.0, description="Days the reservoir lasts at today's rate; null: never empties.",
    )
    proposed_reservoir_life_days: float | None = Field(
        None, ge=0.0, description="The same, proposed.",
    )
    refill_interval_days: float = Field(gt=0.0, description="Days to its next planned refill.")
    owns: list[str] = Field(
        description="Targets ('<track>/<curve>' or '<track>/<unit>/top_of_rail') the search "
        "sized it for: it stands in the curve, or is the nearest upstream of a curve with none.",
    )


TargetKind = Literal["gauge_face", "top_of_rail"]


class CurveOutcome(OptimiseModel):
    """One target: a curve's gauge face, or the stretch a top-of-rail unit acts on."""

    target: str = Field(description="'<track>/<curve>' or '<track>/<unit>/top_of_rail'.")
    kind: TargetKind
    track: str
    curve: str | None = Field(description="The curve (gauge face), or the unit's curve if any.")
    rails: list[RailSide]
    radius_m: float | None = None
    start_m: float = Field(ge=0.0, description="Start of the measured stretch (m, track order).")
    end_m: float = Field(ge=0.0, description="End of the measured stretch (m, exclusive).")
    mu_min: float | None = Field(None, description="Band floor (-) (top of rail only).")
    mu_max: float = Field(description="Highest mu that counts (-).")
    min_fraction: float = Field(ge=0.0, le=1.0, description="Required share (0..1).")
    owner: str | None = Field(
        description="The first lubricator standing in the curve, else the nearest upstream on "
        "its rail (the top-of-rail unit itself).",
    )
    owners: list[str] = Field(
        default_factory=list,
        description="Every lubricator the search sizes for it: those standing in the curve, "
        "else the nearest upstream.",
    )
    feasible: bool = Field(description="Met with every lubricator at its most (the bound run).")
    required_fraction: float | None = Field(
        None, ge=0.0, le=1.0,
        description="The share the search held it to: min_fraction if feasible, else what "
        "today's settings give it (never made worse); null: not held (blocked).",
    )
    today_fraction: float = Field(ge=0.0, le=1.0, description="Share met with today's settings.")
    proposed_fraction: float = Field(ge=0.0, le=1.0, description="Share met, proposed.")
    best_fraction: float = Field(ge=0.0, le=1.0, description="Share met at every lubricator's most.")
    today_met: bool
    proposed_met: bool


InfeasibleCode = Literal["no_lubricator", "out_of_reach", "max_setting_short", "no_contact"]


class InfeasibleTarget(OptimiseModel):
    """A target no allowed setting meets, and why."""

    target: str
    kind: TargetKind
    track: str
    curve: str | None
    code: InfeasibleCode = Field(
        description="no_lubricator: none upstream on its rail; out_of_reach: the nearest stands "
        "before the curve and its grease does not carry far enough even at its most; "
        "max_setting_short: it stands in the curve but its most is not enough; no_contact: no "
        "flange touches the curve's outer rail.",
    )
    reason: str = Field(description="The why, in words, with the figures.")
    nearest_lubricator: str | None = None
    distance_m: float | None = Field(
        None, description="From the nearest upstream lubricator to the curve start (m).",
    )
    best_fraction: float = Field(ge=0.0, le=1.0, description="Share met at every lubricator's most.")


class OptimiseTotals(OptimiseModel):
    """A whole line's settings over the horizon (today's or proposed)."""

    grease_g_per_day: float = Field(ge=0.0, description="Flange grease per day, all units (g).")
    tor_product_g_per_day: float = Field(ge=0.0, description="Top-of-rail product per day (g).")
    targets_met: int = Field(ge=0, description="Feasible targets met.")
    targets_feasible: int = Field(ge=0, description="Feasible targets.")
    coverage: float = Field(
        ge=0.0, le=1.0,
        description="Length-weighted share of the feasible targets' stretches met, over the "
        "horizon (0..1).",
    )
    adhesion_min_mu: float = Field(description="Lowest top-of-rail mu over the horizon (-).")
    adhesion_margin_mu: float = Field(
        description="adhesion_min_mu minus the adhesion minimum (-); negative: below it.",
    )
    min_reservoir_life_days: float | None = Field(
        None, description="The shortest reservoir life of the line's units (days); null: none empties.",
    )
    reservoirs_last: bool = Field(description="Every reservoir lasts to its next refill.")


class FrontPoint(OptimiseModel):
    """One evaluated set of settings: grease per day against coverage (the front's points)."""

    grease_g_per_day: float = Field(ge=0.0, description="Flange grease + top-of-rail product (g/day).")
    coverage: float = Field(ge=0.0, le=1.0, description="As OptimiseTotals.coverage.")
    targets_met: int = Field(ge=0)
    label: str = Field(description="today, bound (every unit at its most), proposed, or candidate.")


class HorizonSummary(OptimiseModel):
    """The traffic the optimisation ran."""

    source: Literal["hours", "day"]
    start_time_ns: int = Field(ge=0)
    end_time_ns: int = Field(ge=0)
    passages: int = Field(ge=0)
    days: float = Field(gt=0.0, description="Length in days, the divisor of every per-day figure.")


class OptimiseResult(OptimiseModel):
    """The proposal: settings per lubricator, their effect beside today's, the front."""

    line: str
    seq: int = Field(ge=0, description="Sequence number of the state the search started from.")
    horizon: HorizonSummary
    targets: OptimiseTargets
    adhesion_min_mu: float = Field(description="The adhesion minimum the search held (-).")
    lubricators: list[LubricatorProposal]
    curves: list[CurveOutcome]
    infeasible: list[InfeasibleTarget]
    today: OptimiseTotals
    proposed: OptimiseTotals
    front: list[FrontPoint] = Field(
        description="The non-dominated evaluated settings, by grease per day (less grease, "
        "more coverage), today's and the proposal marked.",
    )
    evaluated: list[FrontPoint] = Field(description="Every evaluated set of settings.")
    runs: int = Field(ge=0, description="What-if runs (whole horizons) evaluated.")
    rounds: int = Field(ge=0, description="Rounds of the search.")
    elapsed_s: float = Field(ge=0.0, description="Wall time of the search (s).")
