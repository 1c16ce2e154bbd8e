"""The what-if engine: baseline and scenario runs of a horizon on copies of the live state.

Tracks that share a train in the horizon (trains circulate, ``twin.traffic``) are coupled
through its wheels: they form a group (``coupled_groups``) that runs jointly on one restored
copy (``restore_handler``), its passages in exit-time order, each preceded by the dispenses
the lubricators' settings give it, and its results are split per track. A group's baseline
is cached per (state, horizon); the scenario re-runs every track of a group one of whose
lubricators an override changes. (Wheel lubricant a train holds in the state couples
nothing: every copy restores the same state.) Bounds: ``WhatIfLimits``. The answer:
``services.tools.whatif.answer``.
"""

import datetime as dt
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import ValidationError

from schemas.api import Horizon, WhatIfRequest, WhatIfResponse
from schemas.lubricator import Lubricator
from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.core.outputs import FieldUpdate
from services.core.state_codec import StateError, restore_handler
from services.tools.replay.overrides import PatternError, match_lubricators
from services.tools.whatif.answer import whatif_response
from services.tools.whatif.errors import WhatIfError, WhatIfTimeout
from services.tools.whatif.plan import Plan, horizon_start, plan_horizon
from services.tools.whatif.runs import HorizonRun, StateCopy
from twin.controllers import controller_dispenses
from twin.events import Passage
from twin.geometry import RAILS
from twin.line_model import LineModel
from twin.lubricator_change import SettingsChangeError, apply_change
from twin.results import CurveAreas, RunResults, curve_lubricators, passage_top_of_rail
from twin.summary import track_balance, zone_balances

TOR = "top_of_rail"

log = logging.getLogger(__name__)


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


def coupled_groups(passages: Sequence[Passage], tracks: Sequence[str]) -> list[tuple[str, ...]]:
    """``tracks`` grouped so that no train of ``passages`` runs on two groups (each in order).

    Tracks sharing a train are coupled through its wheels (union of tracks per train).
    """
    group_of = {track: {track} for track in tracks}
    first_track: dict[str, str] = {}
    for passage in passages:
        if passage.track not in group_of:
            continue
        other = first_track.setdefault(passage.train_id, passage.track)
        if group_of[other] is not group_of[passage.track]:
            merged = group_of[other] | group_of[passage.track]
            for track in merged:
                group_of[track] = merged
    groups: list[tuple[str, ...]] = []
    for track in tracks:
        group = tuple(t for t in tracks if t in group_of[track])
        if group not in groups:
            groups.append(group)
    return groups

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
        # an override equal to the current settings changes nothing: not re-run, not "changed"
        changed_settings = {k: s for k, s in scenario_settings.items() if s != current[k]}
        groups = coupled_groups(plan.passages, tracks)
        changed_tracks = {s.track for s in changed_settings.values()}
        rerun_groups = [g for g in groups if changed_tracks & set(g)]
        rerun = [t for t in tracks if any(t in g for g in rerun_groups)]
        baseline: dict[str, HorizonRun] = {}
        cached = True
        for group in groups:
            key = (state.seq, state.watermark_ns, plan.passages, group)
            runs = self._baselines.get(key)
            if runs is None:
                cached = False
                runs = self.run_group(state, group, plan.on_tracks(group), {}, deadline)
                self._baselines.put(key, runs)
            baseline.update(runs)
        scenario = dict(baseline)
        for group in rerun_groups:
            changed = {k: s for k, s in changed_settings.items() if s.track in group}
            scenario.update(self.run_group(state, group, plan.on_tracks(group), changed, deadline))
        response = whatif_response(
            self.line, self._curve_lubricators, state, request, plan, tracks, rerun,
            baseline, scenario, cached,
            overridden=set(scenario_settings), changed_settings=set(changed_settings),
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
        """One track run alone on a fresh copy of ``state`` (exact only for an uncoupled track)."""
        return self.run_group(state, (track,), passages, overrides, deadline)[track]

    def run_group(
        self,
        state: StateCopy,
        group: Sequence[str],
        passages: Sequence[Passage],
        overrides: Mapping[str, Lubricator],
        deadline: float | None = None,
        *,
        after_passage: Callable[[str, Sequence[FieldUpdate]], None] | None = None,
    ) -> dict[str, HorizonRun]:
        """Drive a fresh copy of ``state`` through a group's passages; each track's figures.

        ``passages`` (on the group's tracks, in exit-time order) run jointly, as the live twin
        would take them; each is preceded by the dispenses its lubricators' settings (with
        ``overrides``) give it. ``after_passage(track, fields)``, if given, sees the published
        fields after each passage (the dosing optimiser's coverage, ``services.tools.optimise``).
        """
        handler = self._restore(state)
        model = handler.model
        start = {track: track_balance(model, track) for track in group}
        start_zones = {track: zone_balances(model, track) for track in group}
        tor_start = {track: track_balance(model, track, TOR) for track in group}
        tor_start_zones = {track: zone_balances(model, track, TOR) for track in group}
        model.settings.update(overrides)
        mu_mid = self.line.params.transport.mu_mid
        on_track = {
            track: [lub_id for lub_id, lub in model.settings.items() if lub.track == track]
            for track in group
        }
        results = {
            track: RunResults.empty(self.line, [track], on_track[track]) for track in group
        }
        lost_before = {track: model.losses_mg([track]) for track in group}
        for k, passage in enumerate(passages):
            if deadline is not None and k % 8 == 0 and time.monotonic() > deadline:
                raise WhatIfTimeout(
                    f"the what-if ran out of its time budget of {self.limits.time_budget_s:g} s "
                    f"after {k} of {len(passages)} passages on tracks {list(group)}; ask for a "
                    "shorter horizon or retry when the server is less busy",
                    ("horizon",),
                )
            track = passage.track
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
                results[track].add_dispense(dispense.lubricator, dispense.mass_g)
            out = handler.handle(arrival)
            if not out.accepted:
                reason = out.errors[0].reason if out.errors else "a duplicate event id"
                raise WhatIfError(f"passage {passage.event_id} was refused: {reason}", ("horizon",))
            sums = results[track].tracks[track]
            applied = handler.last_results[track]
            sums.add_passage(
                applied, self._areas.of(model.passage_contact(passage), track),
                passage_top_of_rail(model, applied),
            )
            for update in out.fields:  # the published fields after the passage (float32)
                if update.track == track:
                    sums.add_published_field(update.rail, update.mu, mu_mid)
            if after_passage is not None:
                after_passage(track, out.fields)
        for track in group:
            results[track].add_losses_between(lost_before[track], model.losses_mg([track]))
        return {
            track: HorizonRun(
                results[track],
                end_mu={rail: model.mu_field(track, rail) for rail in RAILS},
                end_rail_mg={rail: np.array(model.rail_mg(track, rail)) for rail in RAILS},
                end_adhesion_mu={rail: model.adhesion_field(track, rail) for rail in RAILS},
                end_member_mu=None if model.ensemble is None else {
                    rail: model.ensemble.mu(track, rail, model.wet(track)) for rail in RAILS
                },
                end_member_tor_mu=(
                    None if model.ensemble is None or model.ensemble.tor is None
                    else {rail: model.ensemble.tor_mu(track, rail) for rail in RAILS}
                ),
                reservoir_kg={lub: model.reservoir_g[lub] / 1000.0 for lub in on_track[track]},
                settings={lub: model.settings[lub] for lub in on_track[track]},
                balance=track_balance(model, track).since(start[track], wheels_net=True),
                zones=[
                    zone.since(before)
                    for zone, before in zip(zone_balances(model, track), start_zones[track],
                                            strict=True)
                ],
                tor_balance=track_balance(model, track, TOR).since(
                    tor_start[track], wheels_net=True
                ),
                tor_zones=[
                    zone.since(before)
                    for zone, before in zip(zone_balances(model, track, TOR),
                                            tor_start_zones[track], strict=True)
                ],
            )
            for track in group
        }

    def _restore(self, state: StateCopy) -> TwinHandler:
        try:
            return restore_handler(self.line, state.snapshot, self.handler_settings)
        except StateError as exc:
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
        """The scenario's settings of every lubricator an override names (id or pattern).

        Keys match as in a replay's override file (``match_lubricators``): a key naming no
        lubricator, or a lubricator two keys name, is an error at that key.
        """
        try:
            chosen = match_lubricators(self.line, request.overrides)
        except PatternError as exc:
            raise WhatIfError(f"overrides.{exc.key}: {exc.message}", ("overrides", exc.key)) from None
        settings = {}
        for lub_id, (key, change) in chosen.items():
            try:
                settings[lub_id] = apply_change(current[lub_id], change, ("overrides", key))
            except SettingsChangeError as exc:
                raise WhatIfError(exc.message, exc.loc) from None
        return settings
