"""The optimiser's answer (``schemas.optimise.OptimiseResult``) from the search's record.

Per lubricator: today's and the proposed settings, the change that turns one into the other,
grease per day and reservoir life (level at the horizon start / grease per day) for both.
Per target: the share met with both and at every lubricator's most; why an infeasible one
cannot be met. Totals, and the front: the evaluated sets not beaten on both grease per day
(less) and coverage (more).
"""

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from schemas.lubricator import Lubricator, LubricatorChange
from schemas.optimise import (
    CurveOutcome,
    FrontPoint,
    HorizonSummary,
    InfeasibleTarget,
    LubricatorProposal,
    LubricatorSettingPublic,
    OptimiseResult,
    OptimiseTargets,
    OptimiseTotals,
)
from services.tools.optimise.evaluate import Evaluation
from services.tools.optimise.runner import Fingerprint, fingerprint
from services.tools.optimise.targets import Target
from twin.line_model import LineModel


@dataclass(frozen=True)
class Horizon:
    """The traffic of the search: where it came from, its span (ns), passages, days."""

    source: Literal["hours", "day"]
    start_ns: int
    end_ns: int
    passages: int
    days: float


@dataclass(frozen=True)
class SearchRecord:
    """What the search found, for the answer."""

    line: LineModel
    seq: int
    horizon: Horizon
    targets_config: OptimiseTargets
    targets: Sequence[Target]
    feasible: set[str]
    required: dict[str, float]
    adhesion_min_mu: float
    today: dict[str, Lubricator]
    today_eval: Evaluation
    proposed: dict[str, Lubricator]
    proposed_eval: Evaluation
    bound: dict[str, Lubricator]
    bound_eval: Evaluation
    searched: set[str]
    capped: set[str]  # lubricators whose most was lowered to what their reservoir allows
    reservoir_g: dict[str, float]
    refill_days: dict[str, float]
    memo: dict[Fingerprint, tuple[dict[str, Lubricator], Evaluation]]
    runs: int
    rounds: int


def describe(lub: Lubricator | LubricatorSettingPublic) -> str:
    """A setting in words: ``off``, ``2x3`` (pulses x every N trains), ``5 g/wheel every 2``."""
    if not lub.enabled:
        return "off"
    c = lub.controller
    if c.type == "pulses":
        return f"{c.pulses}x{c.every_n_trains}"
    return f"{c.dose_g:g} g/wheel every {c.every_n_trains}"


def change_between(today: Lubricator, proposed: Lubricator) -> LubricatorChange | None:
    """The change that turns today's settings into the proposal (None: the same)."""
    if today.enabled == proposed.enabled and today.controller == proposed.controller:
        return None
    if today.controller == proposed.controller:
        return LubricatorChange(enabled=proposed.enabled)
    return LubricatorChange(
        controller=proposed.controller,
        enabled=None if today.enabled == proposed.enabled else proposed.enabled,
    )


def _life_days(level_g: float, per_day: float) -> float | None:
    return None if per_day <= 0.0 else max(0.0, level_g) / per_day


def _coverage(record: SearchRecord, ev: Evaluation) -> float:
    chosen = [t for t in record.targets if t.key in record.feasible]
    size = sum(t.size for t in chosen)
    if size == 0:
        return 1.0
    return min(1.0, sum(ev.fractions[t.key] * t.size for t in chosen) / size)


def _met(record: SearchRecord, ev: Evaluation) -> int:
    return sum(
        1 for t in record.targets
        if t.key in record.feasible and ev.fractions[t.key] >= t.min_fraction
    )


def totals(record: SearchRecord, settings: dict[str, Lubricator], ev: Evaluation) -> OptimiseTotals:
    """A set's figures over the whole line."""
    days = record.horizon.days
    flange = sum(g for k, g in ev.grease_g.items() if settings[k].kind == "flange") / days
    tor = sum(g for k, g in ev.grease_g.items() if settings[k].kind != "flange") / days
    lives = {
        k: _life_days(record.reservoir_g[k], ev.grease_g.get(k, 0.0) / days) for k in settings
    }
    known = [life for life in lives.values() if life is not None]
    return OptimiseTotals(
        grease_g_per_day=flange,
        tor_product_g_per_day=tor,
        targets_met=_met(record, ev),
        targets_feasible=len(record.feasible),
        coverage=_coverage(record, ev),
        adhesion_min_mu=ev.adhesion_min_mu,
        adhesion_margin_mu=ev.adhesion_min_mu - record.adhesion_min_mu,
        min_reservoir_life_days=min(known) if known else None,
        reservoirs_last=all(
            life is None or life >= record.refill_days[k] for k, life in lives.items()
        ),
    )


def _why(record: SearchRecord, target: Target) -> InfeasibleTarget:
    best = record.bound_eval.fractions[target.key]
    need = f"{target.min_fraction:.0%}"
    band = (f"mu <= {target.mu_max:g}" if target.mu_min is None
            else f"mu in [{target.mu_min:g}, {target.mu_max:g}]")
    where = f"curve {target.curve} on track {target.track}" if target.kind == "gauge_face" else (
        f"the stretch of {target.end_m - target.start_m:.0f} m after {target.owner}")
    code = target.blocked
    if code == "no_contact":
        reason = (f"no flange of the line's consists touches the outer rail of {where}: there "
                  "is nothing to lubricate")
    elif code == "no_lubricator":
        reason = (f"no flange lubricator stands upstream of {where} on its outer rail "
                  f"({target.rails[0]}): no grease can reach it; add one")
    else:
        owner = target.owner
        assert owner is not None
        most = describe(record.bound[owner])
        if target.distance_m:
            code = "out_of_reach"
            reason = (f"the nearest lubricator upstream on its outer rail, {owner}, stands "
                      f"{target.distance_m:.0f} m before the curve: even with every lubricator "
                      f"at its most ({owner} {most}) grease keeps {band} on only {best:.0%} of "
                      f"it (target {need})")
        else:
            code = "max_setting_short"
            reason = (f"its lubricator {owner} at the most it may do ({most}) keeps {band} on "
                      f"only {best:.0%} of {where} (target {need}); allow more (optimise."
                      "settings) or add a lubricator")
    if target.owner in record.capped:
        reason += (f"; {target.owner}'s reservoir ({record.reservoir_g[target.owner] / 1000:.3g} "
                   f"kg) allows no more until its refill in "
                   f"{record.refill_days[target.owner]:g} days")
    if target.key in record.required:
        reason += (f"; the proposal keeps it at least at today's "
                   f"{record.required[target.key]:.0%}")
    return InfeasibleTarget(
        target=target.key, kind=target.kind, track=target.track, curve=target.curve, code=code,
        reason=reason, nearest_lubricator=target.owner, distance_m=target.distance_m,
        best_fraction=min(1.0, best),
    )


def _front(record: SearchRecord) -> tuple[list[FrontPoint], list[FrontPoint]]:
    labels = {
        fingerprint(record.bound): "bound", fingerprint(record.today): "today",
        fingerprint(record.proposed): "proposed",
    }
    evaluated = [
        FrontPoint(
            grease_g_per_day=sum(ev.grease_g.values()) / record.horizon.days,
            coverage=_coverage(record, ev), targets_met=_met(record, ev),
            label=labels.get(key, "candidate"),
        )
        for key, (_, ev) in record.memo.items()
    ]
    front: list[FrontPoint] = []
    for point in sorted(evaluated, key=lambda p: (p.grease_g_per_day, -p.coverage)):
        if not front or point.coverage > front[-1].coverage:
            front.append(point)
    return front, evaluated


def build_result(record: SearchRecord, *, elapsed_s: float) -> OptimiseResult:
    """The answer of a search."""
    days = record.horizon.days
    lubricators = []
    for lub_id in sorted(record.today, key=lambda k: (record.today[k].track,
                                                       record.today[k].chainage_m, k)):
        today, proposed = record.today[lub_id], record.proposed[lub_id]
        today_day = record.today_eval.grease_g.get(lub_id, 0.0) / days
        proposed_day = record.proposed_eval.grease_g.get(lub_id, 0.0) / days
        level = record.reservoir_g[lub_id]
        lubricators.append(LubricatorProposal(
            id=lub_id, track=today.track, kind=today.kind, rails=list(today.rails),
            fixed=lub_id not in record.searched,
            today=LubricatorSettingPublic(enabled=today.enabled, controller=today.controller),
            proposed=LubricatorSettingPublic(enabled=proposed.enabled,
                                             controller=proposed.controller),
            change=change_between(today, proposed),
            today_grease_g_per_day=today_day, proposed_grease_g_per_day=proposed_day,
            reservoir_kg=max(0.0, level) / 1000.0,
            today_reservoir_life_days=_life_days(level, today_day),
            proposed_reservoir_life_days=_life_days(level, proposed_day),
            refill_interval_days=record.refill_days[lub_id],
            owns=[t.key for t in record.targets if lub_id in t.owners],
        ))
    curves = [
        CurveOutcome(
            target=t.key, kind=t.kind, track=t.track, curve=t.curve, rails=list(t.rails),
            radius_m=t.radius_m, start_m=t.start_m, end_m=t.end_m, mu_min=t.mu_min,
            mu_max=t.mu_max, min_fraction=t.min_fraction, owner=t.owner, owners=list(t.owners),
            feasible=t.key in record.feasible,
            required_fraction=(None if t.key not in record.required
                               else min(1.0, record.required[t.key])),
            today_fraction=min(1.0, record.today_eval.fractions[t.key]),
            proposed_fraction=min(1.0, record.proposed_eval.fractions[t.key]),
            best_fraction=min(1.0, record.bound_eval.fractions[t.key]),
            today_met=record.today_eval.fractions[t.key] >= t.min_fraction,
            proposed_met=record.proposed_eval.fractions[t.key] >= t.min_fraction,
        )
        for t in record.targets
    ]
    front, evaluated = _front(record)
    h = record.horizon
    return OptimiseResult(
        line=record.line.id, seq=record.seq,
        horizon=HorizonSummary(source=h.source, start_time_ns=h.start_ns, end_time_ns=h.end_ns,
                               passages=h.passages, days=h.days),
        targets=record.targets_config, adhesion_min_mu=record.adhesion_min_mu,
        lubricators=lubricators, curves=curves,
        infeasible=[_why(record, t) for t in record.targets if t.key not in record.feasible],
        today=totals(record, record.today, record.today_eval),
        proposed=totals(record, record.proposed, record.proposed_eval),
        front=front, evaluated=evaluated, runs=record.runs, rounds=record.rounds,
        elapsed_s=elapsed_s,
    )
