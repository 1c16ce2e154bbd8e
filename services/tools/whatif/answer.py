"""The answer of a what-if: baseline and scenario side by side (``schemas.api.WhatIfResponse``).

Per curve over its outer rail (``twin.results.curve_end``, ``curve_run``) with the horizon's
means of the published field; per lubricator over its zones; totals (``run_totals``). Bounds
the response models hold (non-negative grease, means within their extremes) are kept where
rounding could cross them.
"""

from collections.abc import Mapping

import numpy as np

from schemas.api import (
    CurveFigures,
    CurveWhatIf,
    FieldWhatIf,
    HorizonPublic,
    LubricatorFigures,
    LubricatorWhatIf,
    TotalsFigures,
    WhatIfRequest,
    WhatIfResponse,
    WhatIfTotals,
)
from schemas.summary import GreaseBalanceReport, ZoneBalanceReport
from services.tools.whatif.plan import Plan
from services.tools.whatif.runs import FloatArray, HorizonRun, StateCopy
from twin.geometry import RAILS, CurveSpan
from twin.line_model import LineModel
from twin.results import curve_end, curve_run, lubricator_interfaces, run_totals
from twin.summary import friction_span, lubricated_length_m


def whatif_response(
    line: LineModel,
    curve_lubricators: Mapping[tuple[str, str], list[str]],
    state: StateCopy,
    request: WhatIfRequest,
    plan: Plan,
    tracks: list[str],
    rerun: list[str],
    baseline: dict[str, HorizonRun],
    scenario: dict[str, HorizonRun],
    cached: bool,
    *,
    overridden: set[str],
    changed_settings: set[str],
) -> WhatIfResponse:
    """The response: per curve, per lubricator and in total, baseline beside scenario.

    ``rerun``: the tracks the scenario ran on (the others reuse the baseline); ``cached``:
    whether the baseline came from the cache; ``overridden``: the lubricators an override
    names (by id or pattern); ``changed_settings``: those whose scenario settings differ from
    the current ones. A curve is ``changed`` where its scenario figures differ from its
    baseline figures. ``elapsed_ms`` is left 0 for the caller.
    """
    curves = []
    for track in tracks:
        for curve in line.curves(track):
            lubs = curve_lubricators[(track, curve.id)]
            before = curve_figures(line, baseline[track], track, curve, lubs)
            after = curve_figures(line, scenario[track], track, curve, lubs)
            curves.append(CurveWhatIf(
                curve=curve.id,
                track=track,
                outer_rail=curve.outer_rail,
                radius_m=curve.radius_m,
                start_m=curve.start_m,
                end_m=curve.end_m,
                lubricators=lubs,
                changed=after != before,
                baseline=before,
                scenario=after,
            ))
    lubricators = [
        LubricatorWhatIf(
            id=lub_id,
            track=track,
            overridden=lub_id in overridden,
            changed=lub_id in changed_settings,
            baseline=lubricator_figures(line, baseline[track], lub_id),
            scenario=lubricator_figures(line, scenario[track], lub_id),
        )
        for track in tracks
        for lub_id in sorted(baseline[track].settings)
    ]
    fields = None
    if request.include_fields:
        fields = [
            FieldWhatIf(
                track=track,
                rail=rail,
                first_chainage_m=0.0,
                segment_length_m=line.dx_m,
                baseline_mu=np.round(baseline[track].end_mu[rail], 6).tolist(),
                scenario_mu=np.round(scenario[track].end_mu[rail], 6).tolist(),
                baseline_adhesion_mu=np.round(baseline[track].end_adhesion_mu[rail], 6).tolist(),
                scenario_adhesion_mu=np.round(scenario[track].end_adhesion_mu[rail], 6).tolist(),
                contact_spans=list(line.contact_spans(track, rail)),
            )
            for track in tracks
            for rail in RAILS
        ]
    per_track = {track: baseline[track].passages for track in tracks}
    return WhatIfResponse(
        line=line.id,
        seq=state.seq,
        horizon=HorizonPublic(
            type=plan.kind,
            start_time_ns=plan.start_ns,
            start_source=plan.start_source,
            end_time_ns=plan.end_ns,
            passages=sum(per_track.values()),
            per_track=per_track,
        ),
        tracks=tracks,
        rerun_tracks=rerun,
        baseline_cached=cached,
        elapsed_ms=0.0,
        curves=curves,
        lubricators=lubricators,
        totals=WhatIfTotals(
            baseline=totals_figures(line, [baseline[t] for t in tracks]),
            scenario=totals_figures(line, [scenario[t] for t in tracks]),
        ),
        fields=fields,
    )


def tor_span(
    line: LineModel, adhesion: Mapping[str, FloatArray], curve: CurveSpan
) -> tuple[float, float]:
    """(min, mean) top-of-rail mu over a curve on both rails (-), as ``CurveSummary`` has them."""
    dry = line.params.top_of_rail.mu_dry
    spans = [friction_span(adhesion[r], curve.first_segment, curve.end_segment, dry)
             for r in RAILS]
    return min(s[0] for s in spans), float(np.mean([s[1] for s in spans]))


def member_spread(run: HorizonRun, curve: CurveSpan) -> tuple[float, float] | None:
    """p10 and p90 over the ensemble's members of their mean mu over a curve's outer rail.

    None without an ensemble. Percentiles as ``numpy.quantile`` (its default method).
    """
    if run.end_member_mu is None or not run.end_member_mu[curve.outer_rail].shape[0]:
        return None
    means = run.end_member_mu[curve.outer_rail][:, curve.first_segment : curve.end_segment]
    p10, p90 = np.quantile(means.mean(axis=1), (0.1, 0.9))
    return float(p10), float(p90)


def member_tor_spread(run: HorizonRun, curve: CurveSpan) -> tuple[float, float] | None:
    """p10 and p90 over the members of their mean top-of-rail mu over a curve, both rails.

    Each member's mean as ``tor_span``'s (the mean of the two rails' means); None without
    members' top of rail. Percentiles as ``numpy.quantile`` (its default method).
    """
    found = run.end_member_tor_mu
    if found is None or not found[RAILS[0]].shape[0]:
        return None
    lo, hi = curve.first_segment, curve.end_segment
    if hi <= lo:
        return None
    means = np.mean([found[r][:, lo:hi].mean(axis=1) for r in RAILS], axis=0)
    p10, p90 = np.quantile(means, (0.1, 0.9))
    return float(p10), float(p90)


def curve_figures(
    line: LineModel, run: HorizonRun, track: str, curve: CurveSpan, lubricators: list[str]
) -> CurveFigures:
    """A curve's outer rail over the horizon: end state, horizon means and sums."""
    lo, hi, rail = curve.first_segment, curve.end_segment, curve.outer_rail
    params, dx = line.params.transport, line.dx_m
    end = curve_end(curve, run.end_mu[rail], run.end_rail_mg[rail], params, dx)
    sums = run.results.tracks[track]
    if sums.passages:
        mu_mean_horizon, length_mean = sums.published_means(rail, lo, hi, dx)
    else:
        mu_mean_horizon, length_mean = end.mu_mean, end.lubricated_length_m
    figures = curve_run(run.results, track, curve, lubricators, lubricator_interfaces(line))
    tor_min, tor_mean = tor_span(line, run.end_adhesion_mu, curve)
    spread = member_spread(run, curve)
    tor_spread = member_tor_spread(run, curve)
    # a mean of equal values can round past them: keep it within the bounds it lies in
    return CurveFigures(
        lubricated_length_m=end.lubricated_length_m,
        lubricated_length_mean_m=length_mean,
        mu_min=end.mu_min,
        mu_mean=min(end.mu_max, max(end.mu_min, end.mu_mean)),
        mu_max=end.mu_max,
        mu_mean_horizon=min(params.mu_dry, max(params.mu_lub, mu_mean_horizon)),
        mu_mean_p10=None if spread is None else spread[0],
        mu_mean_p90=None if spread is None else spread[1],
        tor_mu_min=tor_min,
        tor_mu_mean=max(tor_min, tor_mean),
        tor_mu_mean_p10=None if tor_spread is None else tor_spread[0],
        tor_mu_mean_p90=None if tor_spread is None else tor_spread[1],
        grease_g=figures.grease_g,
        tor_grease_g=figures.tor_grease_g,
        consumed_g=max(0.0, figures.consumed_g),
        on_rail_g=max(0.0, end.on_rail_g),
        energy_j=figures.energy_j,
        dry_energy_j=figures.dry_energy_j,
        energy_saving_j=figures.energy_saving_j,
        wear_ug=figures.wear_ug,
        wear_index_n_mm2=figures.wear_index_n_mm2,
        wear_regime=figures.wear_regime,
        dry_wear_regime=figures.dry_wear_regime,
        tor_energy_j=figures.tor_energy_j,
        tor_dry_energy_j=figures.tor_dry_energy_j,
        tor_energy_saving_j=figures.tor_energy_saving_j,
    )


def lubricator_figures(line: LineModel, run: HorizonRun, lub_id: str) -> LubricatorFigures:
    """A lubricator over the horizon: settings, grease, reservoir and its zones' figures."""
    settings = run.settings[lub_id]
    sums = run.results.tracks[settings.track]
    params, dx = line.params.transport, line.dx_m
    length, saving = 0.0, 0.0
    for rail in settings.rails:
        for zone in line.zones[(settings.track, rail)]:
            if zone.lubricator != lub_id:
                continue
            lo, hi = zone.first_segment, zone.end_segment
            length += lubricated_length_m(run.end_mu[rail], params, dx, lo, hi)
            saving += float(
                sums.dry_energy_j[rail][lo:hi].sum() - sums.energy_j[rail][lo:hi].sum()
            )
    return LubricatorFigures(
        controller=settings.controller,
        enabled=settings.enabled,
        grease_g=run.results.grease_g[lub_id],
        shots=run.results.shots[lub_id],
        reservoir_kg=max(0.0, run.reservoir_kg[lub_id]),
        zone_lubricated_length_m=length,
        zone_energy_saving_j=saving,
    )


def totals_figures(line: LineModel, runs: list[HorizonRun]) -> TotalsFigures:
    """Every track run, together: the gauge face's grease and the top of rail's product."""
    totals = run_totals([run.results for run in runs], lubricator_interfaces(line))
    balance = runs[0].balance
    for run in runs[1:]:
        balance = balance.plus(run.balance)
    tor_balances = [run.tor_balance for run in runs if run.tor_balance is not None]
    tor = tor_balances[0] if tor_balances else None
    for other in tor_balances[1:]:
        tor = other if tor is None else tor.plus(other)
    return TotalsFigures(
        balance=GreaseBalanceReport.model_validate(balance.to_dict()),
        zone_balances=[
            ZoneBalanceReport.model_validate(zone.to_dict()) for run in runs for zone in run.zones
        ],
        grease_g=totals.grease_g,
        tor_grease_g=totals.tor_grease_g,
        tor_balance=None if tor is None else GreaseBalanceReport.model_validate(tor.to_dict()),
        tor_zone_balances=[
            ZoneBalanceReport.model_validate(zone.to_dict())
            for run in runs for zone in run.tor_zones
        ],
        consumed_g=max(0.0, totals.consumed_g),
        energy_j=totals.energy_j,
        dry_energy_j=totals.dry_energy_j,
        energy_saving_j=totals.energy_saving_j,
        tor_energy_j=totals.tor_energy_j,
        tor_dry_energy_j=totals.tor_dry_energy_j,
        tor_energy_saving_j=totals.tor_energy_saving_j,
    )
