"""What-if dosing queries: the one handler, driven by planned traffic on a copy of the state.

SPEC §5 "One handler, three drivers": a what-if restores a copy of the live state from its
exact snapshot (``TwinHandler.restore``) and feeds that copy's ``TwinHandler`` the
``PassageEvent``s of a horizon, each preceded by the ``DispenseEvent``s the lubricators'
settings give it (``twin.controllers.controller_dispenses``) — the same events, in the same
order, a live twin would receive if the lubricators did what they are set to do. The live
twin is never touched.

- **Baseline**: the lubricators' current settings. **Scenario**: the same with the request's
  overrides applied to ``model.settings`` of the copy.
- **Horizon start**: the twin's watermark (event time of the newest event). An empty twin
  (watermark 0) starts at the next service day of the line: local midnight, in the line's
  time zone, of the day after today (wall clock).
- **Horizons**: the next N passages of the line's traffic pattern (all tracks, by exit time),
  every passage entering in the next H hours, or an explicit list of passages timed from the
  start. Event and train ids get a ``whatif`` prefix so they never meet the live ids.
- **Tracks are independent**: a track's events change only its rails and its lubricators, so
  every track runs on its own copy, with only its passages. The scenario re-runs only the
  tracks where an override changes a lubricator's settings and reuses the baseline for the
  others. The baseline of a track is cached per (state sequence number, horizon).
  (The one coupling between tracks is the watermark: a dispense left pending in the live
  state expires on the first event of its own track after its wait, instead of on the first
  event of any track. Generated traffic leaves nothing pending.)
- **Bounds**: at most ``max_passages`` passages per request (refused before any work) and a
  time budget checked between passages.

Per curve (over its outer rail; SPEC §3, §4, ``twin.summary``): lubricated length and
min/mean/max published mu at the end of the horizon and their means over its passages;
grease dispensed by the lubricators standing in the curve; grease consumed; friction energy
and the saving against dry; wear and the horizon's mean T-gamma/A wear index
``sum E / sum dx A`` over every flange contact of every passage, with its regime.
"""

import datetime as dt
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from schemas.api import (
    CurveFigures,
    CurveWhatIf,
    FieldWhatIf,
    Horizon,
    HorizonPublic,
    HoursHorizon,
    LubricatorFigures,
    LubricatorWhatIf,
    PassagesHorizon,
    TotalsFigures,
    TrainsHorizon,
    WhatIfRequest,
    WhatIfResponse,
    WhatIfTotals,
)
from schemas.events import MAX_TIME_NS
from schemas.lubricator import Lubricator
from services.bus.codec import dispense_event, passage_event
from services.core.handler import HandlerSettings, TwinHandler
from twin.controllers import controller_dispenses
from twin.events import Passage
from twin.geometry import RAILS, CurveSpan
from twin.line_model import LineModel
from twin.lubricator_change import SettingsChangeError, apply_change
from twin.model import TwinError
from twin.results import CurveAreas, RunResults, curve_end, curve_lubricators, curve_run, run_totals
from twin.summary import lubricated_length_m
from twin.traffic import passages_between

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
Loc = tuple[str | int, ...]
NS = 1_000_000_000
MAX_SEARCH_DAYS = 400
"""Days of traffic pattern searched for the trains of a ``trains`` horizon."""
ID_PREFIX = "whatif"
StartSource = Literal["watermark", "next_service_day"]


class WhatIfError(ValueError):
    """A what-if that cannot run as asked; the message says what was wrong and expected.

    ``loc`` names the part of the request at fault (e.g. ``("overrides", "L3", "pulses")``).
    """

    code = "invalid_whatif"

    def __init__(self, message: str, loc: Loc = ()) -> None:
        super().__init__(message)
        self.message = message
        self.loc = loc


class WhatIfTooLarge(WhatIfError):
    """The horizon holds more passages than one request may run."""

    code = "horizon_too_large"


class WhatIfTimeout(WhatIfError):
    """The what-if ran out of its time budget."""

    code = "whatif_timeout"


# ----- horizons --------------------------------------------------------------------------


@dataclass(frozen=True)
class Plan:
    """The passages of a horizon, by exit time, with where it starts."""

    kind: Literal["trains", "hours", "passages"]
    start_ns: int
    start_source: StartSource
    passages: tuple[Passage, ...]

    def on_track(self, track: str) -> tuple[Passage, ...]:
        """The passages of one track, in order."""
        return tuple(p for p in self.passages if p.track == track)

    @property
    def end_ns(self) -> int:
        """Exit time of the last passage (the start if there is none) (ns)."""
        return max((p.exit_time_ns for p in self.passages), default=self.start_ns)


def horizon_start(
    line: LineModel, watermark_ns: int, now: Callable[[], dt.datetime]
) -> tuple[int, StartSource]:
    """Where a horizon starts (ns UTC), and why.

    The watermark; for an empty twin the next service day of the line: local midnight after
    today, ``now`` giving the aware wall-clock time.
    """
    if watermark_ns > 0:
        return watermark_ns, "watermark"
    zone = line.config.traffic.zone
    tomorrow = now().astimezone(zone).date() + dt.timedelta(days=1)
    start = dt.datetime.combine(tomorrow, dt.time(0, 0), tzinfo=zone)
    return int(start.timestamp()) * NS, "next_service_day"


def _utc(time_ns: int) -> dt.datetime:
    """An aware UTC datetime at ``time_ns``, floored to the microsecond."""
    epoch = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
    return epoch + dt.timedelta(microseconds=time_ns // 1000)


def _tagged(passage: Passage) -> Passage:
    """A planned passage with ids that cannot meet the live twin's."""
    return replace(
        passage,
        event_id=f"{ID_PREFIX}/{passage.event_id}",
        train_id=f"{ID_PREFIX}-{passage.train_id}",
    )


def _pattern_passages(
    line: LineModel, start: dt.datetime, end: dt.datetime, start_ns: int, tracks: set[str]
) -> list[Passage]:
    return [
        p for p in passages_between(line, start, end)
        if p.entry_time_ns >= start_ns and p.track in tracks
    ]


def plan_horizon(
    line: LineModel,
    horizon: Horizon,
    start_ns: int,
    start_source: StartSource,
    tracks: Sequence[str],
    *,
    max_passages: int,
) -> Plan:
    """The passages of ``horizon`` on ``tracks`` from ``start_ns``, by exit time.

    ``WhatIfTooLarge`` past ``max_passages``; ``WhatIfError`` for a passage the line cannot run.
    """
    wanted = set(tracks)
    start = _utc(start_ns)
    order = _passage_order
    if isinstance(horizon, TrainsHorizon):
        if horizon.trains > max_passages:
            raise WhatIfTooLarge(
                f"a horizon of {horizon.trains} trains is more than the {max_passages} passages "
                "one what-if may run; ask for fewer trains",
                ("horizon", "trains"),
            )
        found: list[Passage] = []
        end, days = start, 0
        while len(found) < horizon.trains:
            if days >= MAX_SEARCH_DAYS:
                raise WhatIfError(
                    f"the traffic pattern of line {line.id} gives only {len(found)} passages "
                    f"on tracks {sorted(wanted)} in {MAX_SEARCH_DAYS} days; ask for fewer trains",
                    ("horizon", "trains"),
                )
            found += _pattern_passages(line, end, end + dt.timedelta(days=1), start_ns, wanted)
            end += dt.timedelta(days=1)
            days += 1
        # a train entering in the next day may still exit before the N-th (run times < 1 day)
        found += _pattern_passages(line, end, end + dt.timedelta(days=1), start_ns, wanted)
        found.sort(key=order)
        passages = found[: horizon.trains]
    elif isinstance(horizon, HoursHorizon):
        end = start + dt.timedelta(hours=horizon.hours)
        passages = sorted(_pattern_passages(line, start, end, start_ns, wanted), key=order)
        if len(passages) > max_passages:
            raise WhatIfTooLarge(
                f"{horizon.hours:g} hours of traffic hold {len(passages)} passages on tracks "
                f"{sorted(wanted)}, more than the {max_passages} one what-if may run; ask for "
                "fewer hours (or fewer tracks)",
                ("horizon", "hours"),
            )
    else:
        passages = _explicit(line, horizon, start_ns, wanted, max_passages)
    if passages and passages[-1].exit_time_ns > MAX_TIME_NS:
        raise WhatIfError(
            f"the horizon runs past the latest event time the twin accepts ({MAX_TIME_NS} ns, "
            "year 2116); ask for a shorter one",
            ("horizon",),
        )
    return Plan(horizon.type, start_ns, start_source, tuple(_tagged(p) for p in passages))


def _passage_order(p: Passage) -> tuple[int, str, str]:
    return (p.exit_time_ns, p.track, p.event_id)


def _explicit(
    line: LineModel, horizon: PassagesHorizon, start_ns: int, tracks: set[str], max_passages: int
) -> list[Passage]:
    if len(horizon.passages) > max_passages:
        raise WhatIfTooLarge(
            f"{len(horizon.passages)} passages are more than the {max_passages} one what-if may "
            "run; send fewer",
            ("horizon", "passages"),
        )
    consists = {c.id for c in line.config.consists}
    passages = []
    for k, spec in enumerate(horizon.passages):
        loc: Loc = ("horizon", "passages", k)
        if spec.track not in line.geometry:
            raise WhatIfError(
                f"passage {k}: unknown track {spec.track!r}, expected one of "
                f"{sorted(line.geometry)}", (*loc, "track"),
            )
        if spec.consist not in consists:
            raise WhatIfError(
                f"passage {k}: unknown consist {spec.consist!r}, expected one of "
                f"{sorted(consists)}", (*loc, "consist"),
            )
        direction = spec.direction or "forward"
        nominal = line.contact(spec.track, direction, spec.consist).speed
        run_time_s = nominal.run_time_s
        if spec.mean_speed_m_s is not None:
            scale = spec.mean_speed_m_s / nominal.mean_speed_m_s
            if not 0.05 <= scale <= 3.0:
                raise WhatIfError(
                    f"passage {k}: mean speed {spec.mean_speed_m_s} m/s is not within 0.05..3 "
                    f"times the profile's {nominal.mean_speed_m_s:.2f} m/s",
                    (*loc, "mean_speed_m_s"),
                )
            run_time_s /= scale
        exit_ns = start_ns + int(round(spec.exit_offset_s * NS))
        passage = Passage(
            event_id=f"{line.id}/passage/{k:05d}-{spec.track}",
            track=spec.track,
            consist=spec.consist,
            train_id=f"{k:05d}-{spec.track}",
            entry_time_ns=max(0, exit_ns - int(round(run_time_s * NS))),
            exit_time_ns=exit_ns,
            direction=direction,
            mean_speed_m_s=spec.mean_speed_m_s,
        )
        if passage.track in tracks:
            passages.append(passage)
    return sorted(passages, key=_passage_order)


# ----- running a track -----------------------------------------------------------------


@dataclass(frozen=True)
class StateCopy:
    """The live state a what-if starts from: its exact snapshot and where it stands."""

    seq: int
    watermark_ns: int
    snapshot: bytes


@dataclass
class HorizonRun:
    """What one track did over a horizon: the run's sums and the state at its end.

    End fields per rail in track chainage order: published mu (-), lubricant (mg);
    reservoir levels in kg; the lubricators' settings the run used.
    """

    results: RunResults
    end_mu: dict[str, FloatArray]
    end_rail_mg: dict[str, FloatArray]
    reservoir_kg: dict[str, float]
    settings: dict[str, Lubricator]

    @property
    def passages(self) -> int:
        """Passages run."""
        return sum(t.passages for t in self.results.tracks.values())


@dataclass(frozen=True)
class WhatIfLimits:
    """How much work one what-if may do."""

    max_passages: int = 5000
    time_budget_s: float = 20.0
    cache_entries: int = 32


@dataclass
class _Lru:
    """A small thread-safe LRU cache."""

    size: int
    items: OrderedDict[Any, Any] = field(default_factory=OrderedDict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def get(self, key: Any) -> Any:
        with self.lock:
            if key not in self.items:
                return None
            self.items.move_to_end(key)
            return self.items[key]

    def put(self, key: Any, value: Any) -> None:
        with self.lock:
            self.items[key] = value
            self.items.move_to_end(key)
            while len(self.items) > self.size:
                self.items.popitem(last=False)


def _wall_clock() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class WhatIfEngine:
    """What-if queries on one line; thread-safe (each run works on its own copies)."""

    def __init__(
        self,
        line: LineModel,
        handler_settings: HandlerSettings | None = None,
        limits: WhatIfLimits | None = None,
        *,
        now: Callable[[], dt.datetime] = _wall_clock,
    ) -> None:
        self.line = line
        self.handler_settings = handler_settings or HandlerSettings()
        self.limits = limits or WhatIfLimits()
        self.now = now
        self._baselines = _Lru(self.limits.cache_entries)
        self._plans = _Lru(self.limits.cache_entries)
        self._settings = _Lru(4)
        self._areas = CurveAreas(line)
        self._curve_lubricators = curve_lubricators(line)

    # ----- entry point -----------------------------------------------------------------
    def run(
        self, state: StateCopy, request: WhatIfRequest, *, deadline: float | None = None
    ) -> WhatIfResponse:
        """Baseline and scenario of ``request`` on ``state``; the live twin is not touched.

        ``deadline`` (``time.monotonic()``) defaults to now plus the time budget.
        """
        started = time.perf_counter()
        if deadline is None:
            deadline = time.monotonic() + self.limits.time_budget_s
        tracks = self._tracks(request.tracks)
        plan = self.plan(request.horizon, state.watermark_ns, tracks)
        current = self.current_settings(state)
        scenario_settings = self._overridden(current, request)
        rerun = [
            t for t in tracks
            if any(s.track == t and s != current[k] for k, s in scenario_settings.items())
        ]
        baseline: dict[str, HorizonRun] = {}
        cached = True
        for track in tracks:
            key = (state.seq, state.watermark_ns, plan.passages, track)
            run = self._baselines.get(key)
            if run is None:
                cached = False
                run = self.run_track(state, track, plan.on_track(track), {}, deadline)
                self._baselines.put(key, run)
            baseline[track] = run
        scenario = dict(baseline)
        for track in rerun:
            changed = {
                k: s for k, s in scenario_settings.items() if s.track == track and s != current[k]
            }
            scenario[track] = self.run_track(state, track, plan.on_track(track), changed, deadline)
        response = self._response(
            state, request, plan, tracks, rerun, baseline, scenario, cached
        )
        response.elapsed_ms = (time.perf_counter() - started) * 1000.0
        return response

    def plan(self, horizon: Horizon, watermark_ns: int, tracks: Sequence[str]) -> Plan:
        """The horizon's passages on ``tracks`` from the twin's watermark (cached)."""
        start_ns, source = horizon_start(self.line, watermark_ns, self.now)
        key = (horizon.model_dump_json(), start_ns, tuple(tracks))
        plan: Plan | None = self._plans.get(key)
        if plan is None:
            plan = plan_horizon(
                self.line, horizon, start_ns, source, tracks,
                max_passages=self.limits.max_passages,
            )
            self._plans.put(key, plan)
        return plan

    def current_settings(self, state: StateCopy) -> dict[str, Lubricator]:
        """The lubricators' settings in ``state`` (cached per state)."""
        key = (state.seq, state.watermark_ns)
        settings: dict[str, Lubricator] | None = self._settings.get(key)
        if settings is None:
            settings = dict(self._restore(state).model.settings)
            self._settings.put(key, settings)
        return settings

    # ----- the run ---------------------------------------------------------------------
    def run_track(
        self,
        state: StateCopy,
        track: str,
        passages: Sequence[Passage],
        overrides: Mapping[str, Lubricator],
        deadline: float | None = None,
    ) -> HorizonRun:
        """Drive a fresh copy of ``state`` through one track's passages; the figures.

        Each passage is preceded by the dispenses its lubricators' settings (with
        ``overrides``) give it, as a live twin would receive them.
        """
        handler = self._restore(state)
        model = handler.model
        model.settings.update(overrides)
        mu_mid = self.line.params.transport.mu_mid
        on_track = [lub_id for lub_id, lub in model.settings.items() if lub.track == track]
        results = RunResults.empty(self.line, [track], on_track)
        sums = results.tracks[track]
        for k, passage in enumerate(passages):
            if deadline is not None and k % 8 == 0 and time.monotonic() > deadline:
                raise WhatIfTimeout(
                    f"the what-if ran out of its time budget of {self.limits.time_budget_s:g} s "
                    f"after {k} of {len(passages)} passages on track {track}; ask for a shorter "
                    "horizon or retry when the server is less busy",
                    ("horizon",),
                )
            try:
                dispenses = [(d, dispense_event(d)) for d in controller_dispenses(model, passage)]
                arrival = passage_event(passage)
            except ValidationError as exc:  # the planner checks; never trust it blindly
                raise WhatIfError(f"passage {passage.event_id}: {exc}", ("horizon",)) from None
            for dispense, event in dispenses:
                if not handler.handle(event).accepted:
                    raise WhatIfError(
                        f"dispense {dispense.event_id} was refused by the twin", ("horizon",)
                    )
                results.add_dispense(dispense.lubricator, dispense.mass_g)
            out = handler.handle(arrival)
            if not out.accepted:
                reason = out.errors[0].reason if out.errors else "a duplicate event id"
                raise WhatIfError(f"passage {passage.event_id} was refused: {reason}", ("horizon",))
            sums.add_passage(
                handler.last_results[track], self._areas.of(model.passage_contact(passage), track)
            )
            for update in out.fields:  # the published fields after the passage (float32)
                if update.track == track:
                    sums.add_published_field(update.rail, update.mu, mu_mid)
        return HorizonRun(
            results,
            end_mu={rail: model.mu_field(track, rail) for rail in RAILS},
            end_rail_mg={rail: np.array(model.rail_mg(track, rail)) for rail in RAILS},
            reservoir_kg={lub_id: model.reservoir_g[lub_id] / 1000.0 for lub_id in on_track},
            settings={lub_id: model.settings[lub_id] for lub_id in on_track},
        )

    def _restore(self, state: StateCopy) -> TwinHandler:
        try:
            return TwinHandler.restore(self.line, state.snapshot, self.handler_settings)
        except TwinError as exc:
            raise WhatIfError(f"the twin state does not fit line {self.line.id}: {exc}") from None

    # ----- request checks --------------------------------------------------------------
    def _tracks(self, tracks: list[str] | None) -> list[str]:
        if tracks is None:
            return list(self.line.geometry)
        for k, track in enumerate(tracks):
            if track not in self.line.geometry:
                raise WhatIfError(
                    f"unknown track {track!r}, expected one of {sorted(self.line.geometry)}",
                    ("tracks", k),
                )
        return list(dict.fromkeys(tracks))

    def _overridden(
        self, current: dict[str, Lubricator], request: WhatIfRequest
    ) -> dict[str, Lubricator]:
        settings = {}
        for lub_id, change in request.overrides.items():
            if lub_id not in current:
                known = sorted(current)
                raise WhatIfError(
                    f"unknown lubricator {lub_id!r}, expected one of {known[:30]}"
                    + (f" ({len(known)} in all)" if len(known) > 30 else ""),
                    ("overrides", lub_id),
                )
            try:
                settings[lub_id] = apply_change(current[lub_id], change, ("overrides", lub_id))
            except SettingsChangeError as exc:
                raise WhatIfError(exc.message, exc.loc) from None
        return settings

    # ----- the answer ------------------------------------------------------------------
    def _response(
        self,
        state: StateCopy,
        request: WhatIfRequest,
        plan: Plan,
        tracks: list[str],
        rerun: list[str],
        baseline: dict[str, HorizonRun],
        scenario: dict[str, HorizonRun],
        cached: bool,
    ) -> WhatIfResponse:
        curves = []
        for track in tracks:
            for curve in self.line.curves(track):
                lubs = self._curve_lubricators[(track, curve.id)]
                curves.append(CurveWhatIf(
                    curve=curve.id,
                    track=track,
                    outer_rail=curve.outer_rail,
                    radius_m=curve.radius_m,
                    start_m=curve.start_m,
                    end_m=curve.end_m,
                    lubricators=lubs,
                    changed=track in rerun,
                    baseline=self._curve_figures(baseline[track], track, curve, lubs),
                    scenario=self._curve_figures(scenario[track], track, curve, lubs),
                ))
        overridden = set(request.overrides)
        lubricators = [
            LubricatorWhatIf(
                id=lub_id,
                track=track,
                overridden=lub_id in overridden,
                baseline=self._lubricator_figures(baseline[track], lub_id),
                scenario=self._lubricator_figures(scenario[track], lub_id),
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
                    segment_length_m=self.line.dx_m,
                    baseline_mu=np.round(baseline[track].end_mu[rail], 6).tolist(),
                    scenario_mu=np.round(scenario[track].end_mu[rail], 6).tolist(),
                )
                for track in tracks
                for rail in RAILS
            ]
        per_track = {track: baseline[track].passages for track in tracks}
        return WhatIfResponse(
            line=self.line.id,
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
                baseline=self._totals([baseline[t] for t in tracks]),
                scenario=self._totals([scenario[t] for t in tracks]),
            ),
            fields=fields,
        )

    def _curve_figures(
        self, run: HorizonRun, track: str, curve: CurveSpan, lubricators: list[str]
    ) -> CurveFigures:
        lo, hi, rail = curve.first_segment, curve.end_segment, curve.outer_rail
        params, dx = self.line.params.transport, self.line.dx_m
        end = curve_end(curve, run.end_mu[rail], run.end_rail_mg[rail], params, dx)
        sums = run.results.tracks[track]
        if sums.passages:
            mu_mean_horizon, length_mean = sums.published_means(rail, lo, hi, dx)
        else:
            mu_mean_horizon, length_mean = end.mu_mean, end.lubricated_length_m
        figures = curve_run(run.results, track, curve, lubricators)
        # a mean of equal values can round past them: keep it within the bounds it lies in
        return CurveFigures(
            lubricated_length_m=end.lubricated_length_m,
            lubricated_length_mean_m=length_mean,
            mu_min=end.mu_min,
            mu_mean=min(end.mu_max, max(end.mu_min, end.mu_mean)),
            mu_max=end.mu_max,
            mu_mean_horizon=min(params.mu_dry, max(params.mu_lub, mu_mean_horizon)),
            grease_g=figures.grease_g,
            consumed_g=max(0.0, figures.consumed_g),
            on_rail_g=max(0.0, end.on_rail_g),
            energy_j=figures.energy_j,
            dry_energy_j=figures.dry_energy_j,
            energy_saving_j=figures.energy_saving_j,
            wear_ug=figures.wear_ug,
            wear_index_n_mm2=figures.wear_index_n_mm2,
            wear_regime=figures.wear_regime,
            dry_wear_regime=figures.dry_wear_regime,
        )

    def _lubricator_figures(self, run: HorizonRun, lub_id: str) -> LubricatorFigures:
        settings = run.settings[lub_id]
        sums = run.results.tracks[settings.track]
        params, dx = self.line.params.transport, self.line.dx_m
        length, saving = 0.0, 0.0
        for rail in settings.rails:
            for zone in self.line.zones[(settings.track, rail)]:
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

    @staticmethod
    def _totals(runs: list[HorizonRun]) -> TotalsFigures:
        totals = run_totals([run.results for run in runs])
        return TotalsFigures(
            grease_g=totals.grease_g,
            consumed_g=max(0.0, totals.consumed_g),
            energy_j=totals.energy_j,
            dry_energy_j=totals.dry_energy_j,
            energy_saving_j=totals.energy_saving_j,
        )
