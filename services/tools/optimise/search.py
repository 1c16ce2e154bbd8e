"""The search: least grease per day that meets every feasible target (docs/model.md).

Lubricators interact only through grease carried downstream on a rail, so each target is
sized by the lubricator that owns it (``targets``) and the whole line is checked jointly:

1. **bounds** (one round): today's settings, and every lubricator at its most (its top rung,
   kept within what its reservoir gives until the next refill). A target the most does not
   meet is infeasible (more grease never raises mu in the model, so nothing else meets it);
   the others are the feasible targets, held to their share. An infeasible target is held
   to the share today's settings give it (or the bound's, if less): the search never makes
   it worse to save grease.
2. **bisect**: every lubricator that owns a feasible target searches its ladder at once
   (today's setting, run in the bounds round, splits it first), two probes a round (a third
   and two thirds of its interval, every lubricator at its own probe, the rest at their
   lowest rung): a lubricator whose targets are met at a probe keeps the part below it.
3. **repair**: the bisection's result is run as a whole; a feasible target it misses raises
   its owners one rung (or, at their top, the nearest lubricator upstream on its rail), the whole
   is run again, until every feasible target is met.
4. **descend**: one-rung reductions where the targets have room: each round lowers the half
   of the lubricators whose owned targets have the most room over their share together, and
   the one with the most room alone; an acceptable one with less grease is taken; a single
   reduction that fails is not tried again. Stops after three rounds without a reduction, or
   when the rounds run out (``max_rounds``).

Every run is a whole horizon through the what-if engine. A set of settings is **acceptable**
when it holds every target to its share, keeps the adhesion minimum and lets every reservoir
last to its refill (each where the bound run does);
the proposal is the acceptable set with the least grease per day (flange grease plus
top-of-rail product) of every set run, today's included: never more than today's where
today's is acceptable.
"""

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from schemas.api import HoursHorizon
from schemas.lubricator import Lubricator
from schemas.optimise import OptimiseProgress, OptimiseResult, OptimiseStage
from services.core.handler import TwinHandler
from services.core.state_codec import restore_handler
from services.tools.optimise.evaluate import Evaluation
from services.tools.optimise.ladder import grease_per_train, ladder
from services.tools.optimise.problem import OptimiseCancelled, OptimiseError, OptimiseProblem
from services.tools.optimise.result import Horizon, SearchRecord, build_result
from services.tools.optimise.runner import Runner, Settings
from services.tools.optimise.targets import Target, resolve_targets
from services.tools.whatif.engine import WhatIfEngine
from services.tools.whatif.errors import WhatIfError
from services.tools.whatif.runs import StateCopy
from twin.events import Passage
from twin.line_model import LineModel
from twin.model import TwinModel

log = logging.getLogger(__name__)

PROBES = 2
"""Sets of settings per round: the two cores' worth (fixed, so that jobs never change a result)."""

IDLE_ROUNDS = 3
"""Rounds of the descent without a reduction after which it stops."""

MAX_CAP_ROUNDS = 8
"""Bound runs re-run at most after lowering the units whose reservoir does not last."""


@dataclass
class _Search:
    """The search's state over one problem (module docs)."""

    line: LineModel
    targets: list[Target]
    today: dict[str, Lubricator]
    rungs: dict[str, list[Lubricator]]
    top: dict[str, int]
    runner: Runner
    horizon: Horizon
    adhesion_min_mu: float
    reservoir_g: dict[str, float]
    refill_days: dict[str, float]
    progress: Callable[[OptimiseProgress], None] | None
    cancel: threading.Event | None
    max_rounds: int
    rounds: int = 0
    feasible: set[str] = field(default_factory=set)
    required: dict[str, float] = field(default_factory=dict)
    adhesion_reachable: bool = True
    reservoirs_reachable: bool = True
    capped: set[str] = field(default_factory=set)
    bound: Evaluation | None = None

    # ----- plumbing -----------------------------------------------------------------------
    def settings(self, levels: dict[str, int]) -> dict[str, Lubricator]:
        """The whole line's settings with ``levels`` (rung per searched lubricator)."""
        chosen = dict(self.today)
        chosen.update({lub: self.rungs[lub][level] for lub, level in levels.items()})
        return chosen

    def round(self, stage: OptimiseStage, sets: list[Settings], message: str) -> list[Evaluation]:
        """Run one round (cancel checked first, progress reported after)."""
        if self.cancel is not None and self.cancel.is_set():
            raise OptimiseCancelled(f"optimisation of line {self.line.id} cancelled")
        results = self.runner.evaluate(sets)
        self.rounds += 1
        if self.progress is not None:
            self.progress(OptimiseProgress(
                stage=stage, round=self.rounds, runs_done=self.runner.runs,
                runs_planned=max(self.runner.runs, PROBES * self.max_rounds), message=message,
            ))
        return results

    def met(self, ev: Evaluation, target: Target) -> bool:
        """Whether ``ev`` meets ``target``."""
        return ev.fractions[target.key] >= target.min_fraction

    def holds(self, ev: Evaluation, target: Target) -> bool:
        """Whether ``ev`` gives ``target`` the share the search holds it to (``required``)."""
        need = self.required.get(target.key)
        return need is None or ev.fractions[target.key] >= need

    def acceptable(self, ev: Evaluation) -> bool:
        """Every held target held, the adhesion kept and every reservoir lasting to its refill.

        The adhesion and the reservoirs count where the bound run keeps them.
        """
        if self.adhesion_reachable and ev.adhesion_min_mu < self.adhesion_min_mu:
            return False
        if self.reservoirs_reachable and not self.reservoirs_last(ev):
            return False
        return all(self.holds(ev, t) for t in self.targets)

    def reservoirs_last(self, ev: Evaluation) -> bool:
        """Whether every lubricator's grease per day lets its reservoir last to its refill."""
        return all(
            grease / self.horizon.days * self.refill_days[lub] <= self.reservoir_g[lub]
            for lub, grease in ev.grease_g.items()
        )

    def failing(self, ev: Evaluation) -> list[Target]:
        """The held targets ``ev`` misses."""
        return [t for t in self.targets if not self.holds(ev, t)]

    def grease_per_day(self, ev: Evaluation) -> float:
        """Flange grease plus top-of-rail product per day (g)."""
        return sum(ev.grease_g.values()) / self.horizon.days

    # ----- stages -------------------------------------------------------------------------
    def bounds(self) -> dict[str, int]:
        """Today and every lubricator at its most; sets the feasible targets; the top levels."""
        top = dict(self.top)
        today, bound = self.round("bounds", [self.today, self.settings(top)],
                              "today's settings and every lubricator at its most")
        first = dict(top)
        for _ in range(MAX_CAP_ROUNDS):
            capped = self.cap_to_reservoirs(top, bound)
            if capped == top:
                break
            top = capped
            (bound,) = self.round("bounds", [self.settings(top)],
                                  "every lubricator at the most its reservoir allows")
        self.capped = {k for k in top if top[k] < first[k]}
        self.top = top
        self.bound = bound
        self.adhesion_reachable = bound.adhesion_min_mu >= self.adhesion_min_mu
        self.reservoirs_reachable = self.reservoirs_last(bound)
        self.feasible = {
            t.key for t in self.targets if t.blocked is None and self.met(bound, t)
        }
        # an infeasible target is held to what today gives it (never made worse), as far
        # as the bound run reaches
        self.required = {t.key: t.min_fraction for t in self.targets if t.key in self.feasible}
        for t in self.targets:
            if t.key not in self.feasible and t.blocked is None:
                floor = min(today.fractions[t.key], bound.fractions[t.key])
                if floor > 0.0:
                    self.required[t.key] = floor
        return top

    def cap_to_reservoirs(self, top: dict[str, int], bound: Evaluation) -> dict[str, int]:
        """Top rungs lowered until each reservoir lasts to its refill, as far as ``bound`` shows.

        The grease of a lower rung is estimated by the rate (grease per train) from what the
        bound run fired; a lubricator the bound run still shows short goes down one rung at
        least (its reservoir may have run dry in the run, which hides part of its rate).
        """
        capped = dict(top)
        for lub, level in top.items():
            per_day = bound.grease_g.get(lub, 0.0) / self.horizon.days
            budget = self.reservoir_g[lub] / self.refill_days[lub]
            if per_day <= budget or level == 0:
                continue
            rate = grease_per_train(self.rungs[lub][level])
            capped[lub] = level - 1
            while capped[lub] > 0 and rate > 0 and per_day * grease_per_train(
                self.rungs[lub][capped[lub]]) / rate > budget:
                capped[lub] -= 1
        return capped

    def proposal(self) -> tuple[dict[str, Lubricator], Evaluation]:
        """The acceptable set with the least grease per day of every set run (first of equals).

        The bound run is acceptable by construction (its misses are the infeasible targets).
        """
        best: tuple[dict[str, Lubricator], Evaluation] | None = None
        for settings, ev in self.runner.memo.values():
            if self.acceptable(ev) and (
                best is None or self.grease_per_day(ev) < self.grease_per_day(best[1])
            ):
                best = (settings, ev)
        if best is None:
            return self.settings(self.top), self.bound_eval
        return best

    @property
    def bound_eval(self) -> Evaluation:
        """The bound run's evaluation (after ``bounds``)."""
        assert self.bound is not None, "bounds() first"
        return self.bound

    def owned(self, lub: str) -> list[Target]:
        """The held targets ``lub`` owns."""
        return [t for t in self.targets if lub in t.owners and t.key in self.required]

    def bisect(self) -> dict[str, int]:
        """Each owner's lowest rung meeting its targets, all searched at once (module docs)."""
        lo = {lub: 0 for lub in self.top}
        hi = {lub: (self.top[lub] if self.owned(lub) else 0) for lub in self.top}
        today = self.runner.evaluate([self.today])[0]  # run in the bounds round
        for k in lo:  # today's setting, where it is a rung, splits the interval for free
            if lo[k] < hi[k] and self.today[k] in self.rungs[k][: hi[k] + 1]:
                level = self.rungs[k].index(self.today[k])
                if all(self.holds(today, t) for t in self.owned(k)):
                    hi[k] = level
                else:
                    lo[k] = min(hi[k], level + 1)
        while any(lo[k] < hi[k] for k in lo):
            first = {k: lo[k] + (hi[k] - lo[k]) // 3 for k in lo}
            second = {k: lo[k] + (2 * (hi[k] - lo[k])) // 3 for k in lo}
            ev_first, ev_second = self.round(
                "bisect", [self.settings(first), self.settings(second)],
                f"{sum(lo[k] < hi[k] for k in lo)} lubricators still searching",
            )
            for k in lo:
                if lo[k] == hi[k]:
                    continue
                targets = self.owned(k)
                if all(self.holds(ev_first, t) for t in targets):
                    hi[k] = first[k]
                elif all(self.holds(ev_second, t) for t in targets):
                    lo[k], hi[k] = first[k] + 1, second[k]
                else:
                    lo[k] = second[k] + 1
                lo[k] = min(lo[k], hi[k])
        return lo

    def raise_for(self, levels: dict[str, int], targets: list[Target], steps: int) -> dict[str, int]:
        """``levels`` with, for each missed target, its owners raised (else the nearest upstream).

        Each owner below its most is raised by ``steps`` rungs (once, however many of its
        targets are missed); with every owner at its most, the nearest lubricator upstream of
        the target below its most.
        """
        raised = dict(levels)
        done: set[str] = set()
        for target in targets:
            owners = [k for k in target.owners if k in self.top and levels[k] < self.top[k]]
            if not owners:
                owners = [k for k in self.upstream(target) if levels[k] < self.top[k]][:1]
            for lub in owners:
                if lub not in done:
                    raised[lub] = min(self.top[lub], levels[lub] + steps)
                    done.add(lub)
        return raised

    def upstream(self, target: Target) -> list[str]:
        """Searched lubricators that can act on ``target``, nearest first."""
        rail = target.rails[0]
        kind = "flange" if target.kind == "gauge_face" else "top_of_rail"
        segment = self.line.lubricator_segment
        last = int(target.segments[0][1][-1]) if target.size else 0
        found = [
            lub for lub in self.top
            if self.today[lub].track == target.track and rail in self.today[lub].rails
            and self.today[lub].kind == kind and segment(self.today[lub]) <= last
        ]
        found.sort(key=lambda k: (-segment(self.today[k]), k))
        return found

    def repair(self, levels: dict[str, int]) -> dict[str, int]:
        """Raise owners until the whole line meets every feasible target (module docs)."""
        (ev,) = self.round("repair", [self.settings(levels)], "joint check of the bisection")
        while not self.acceptable(ev):
            missed = self.failing(ev)
            one, two = self.raise_for(levels, missed, 1), self.raise_for(levels, missed, 2)
            if one == levels:  # nothing left to raise: every lubricator at its most
                return dict(self.top)
            ev_one, ev_two = self.round(
                "repair", [self.settings(one), self.settings(two)],
                f"{len(missed)} targets missed in the joint check",
            )
            if self.acceptable(ev_one):
                return one
            levels, ev = two, ev_two
        return levels

    def descend(self, levels: dict[str, int]) -> dict[str, int]:
        """One-rung reductions where the targets have room, while rounds are left (module docs).

        Each round tries two sets: the lubricators whose held targets have the most room
        (``margins``), the first half of them lowered together, and the one with the most
        room lowered alone. The acceptable one with less grease is taken; a single reduction
        that fails is not tried again. Stops after ``IDLE_ROUNDS`` rounds without a reduction.
        """
        (current,) = self.runner.evaluate([self.settings(levels)])
        frozen: set[str] = set()
        idle = 0
        while self.rounds < self.max_rounds and idle < IDLE_ROUNDS:
            order = [k for k in self.margins(levels, current) if k not in frozen]
            if not order:
                break
            batches = [order[: max(1, len(order) // 2)], order[:1]]
            if len(batches[0]) == 1:
                batches = batches[:1]
            candidates = []
            for batch in batches:
                lowered = dict(levels)
                for lub in batch:
                    lowered[lub] -= 1
                candidates.append(lowered)
            evs = self.round("descend", [self.settings(c) for c in candidates],
                             f"{len(order)} lubricators with room to lower")
            good = [
                (self.grease_per_day(ev), k) for k, ev in enumerate(evs)
                if self.acceptable(ev) and self.grease_per_day(ev) < self.grease_per_day(current)
            ]
            if good:
                taken = min(good)[1]
                levels, current, idle = candidates[taken], evs[taken], 0
            else:
                frozen.add(order[0])
                idle += 1
        return levels

    def margins(self, levels: dict[str, int], ev: Evaluation) -> list[str]:
        """Lubricators above their lowest rung whose held targets all have room, most first.

        A lubricator's room is the least, over the held targets it owns, of the share ``ev``
        gives minus the share held; one that owns no held target has none (a repair raised it
        for a target downstream).
        """
        room: dict[str, float] = {}
        for lub in self.top:
            owned = self.owned(lub)
            if levels[lub] == 0 or not owned:
                continue
            least = min(ev.fractions[t.key] - self.required[t.key] for t in owned)
            if least > 0.0:
                room[lub] = least
        return sorted(room, key=lambda k: (-room[k], k))


def _start_handler(line: LineModel, state: StateCopy | None) -> TwinHandler:
    if state is None:
        return TwinHandler(TwinModel(line))
    try:
        return restore_handler(line, state.snapshot)
    except ValueError as exc:
        raise OptimiseError(f"the twin state does not fit line {line.id}: {exc}") from None


def _horizon(
    line: LineModel, problem: OptimiseProblem, watermark_ns: int
) -> tuple[tuple[Passage, ...], Horizon]:
    if problem.passages is not None:
        passages = tuple(sorted(problem.passages, key=lambda p: (p.exit_time_ns, p.track,
                                                                 p.event_id)))
        unknown = sorted({p.track for p in passages} - set(line.geometry))
        if unknown:
            raise OptimiseError(
                f"passages on unknown tracks {unknown}; line {line.id} has {sorted(line.geometry)}"
            )
        start = max(0, watermark_ns) or passages[0].entry_time_ns
        days = problem.horizon_days or 1.0
        return passages, Horizon("day", start, passages[-1].exit_time_ns, len(passages), days)
    assert problem.hours is not None
    engine = WhatIfEngine(line)
    try:
        plan = engine.plan(HoursHorizon(type="hours", hours=problem.hours),
                           max(0, watermark_ns), list(line.geometry))
    except WhatIfError as exc:
        raise OptimiseError(f"the horizon of {problem.hours:g} hours: {exc.message}") from None
    if not plan.passages:
        raise OptimiseError(
            f"{problem.hours:g} hours of line {line.id}'s traffic from "
            f"{plan.start_ns} ns hold no passage; ask for a longer horizon"
        )
    days = problem.horizon_days or problem.hours / 24.0
    return plan.passages, Horizon("hours", plan.start_ns, plan.end_ns, len(plan.passages), days)


def optimise(
    problem: OptimiseProblem,
    *,
    jobs: int = 2,
    progress: Callable[[OptimiseProgress], None] | None = None,
    cancel: threading.Event | None = None,
) -> OptimiseResult:
    """The least grease per day that meets every feasible target (module docs).

    ``jobs``: worker processes (1: this process); the result does not depend on it.
    ``progress`` is called after every round; ``cancel`` is checked before every round
    (``OptimiseCancelled``). ``OptimiseError`` for a problem out of bounds.
    """
    started = time.perf_counter()
    problem.check()
    if not 1 <= jobs <= 16:
        raise OptimiseError(f"jobs {jobs}: expected 1..16 worker processes")
    try:
        line = LineModel(problem.config)
    except ValueError as exc:
        raise OptimiseError(f"line {problem.config.id}: {exc}") from None
    handler = _start_handler(line, problem.state)
    state = problem.state or StateCopy(handler.seq, handler.watermark_ns, handler.snapshot())
    targets_config = problem.chosen_targets
    unknown = sorted(set(targets_config.lubricators) - set(line.lubricators))
    if unknown:
        raise OptimiseError(
            f"optimise.lubricators names unknown lubricators {unknown}; line {line.id} has "
            f"{sorted(line.lubricators)[:30]}"
        )
    curve_keys = {f"{t}/{c.id}" for t in line.geometry for c in line.curves(t)}
    unknown = sorted(set(targets_config.curves) - curve_keys)
    if unknown:
        raise OptimiseError(
            f"optimise.curves names unknown curves {unknown}; expected '<track>/<curve id>' "
            f"keys such as {sorted(curve_keys)[:5]}"
        )
    passages, horizon = _horizon(line, problem, state.watermark_ns)
    targets = resolve_targets(line, targets_config)
    today = dict(handler.model.settings)
    searched = sorted(
        (k for k in today if not targets_config.is_fixed(k)),
        key=lambda k: (today[k].track, today[k].chainage_m, k),
    )
    rungs = {k: ladder(today[k], targets_config.settings_of(k)) for k in searched}
    adhesion_min = (targets_config.adhesion_min_mu if targets_config.adhesion_min_mu is not None
                    else problem.config.alarms.traction_mu)
    if progress is not None:
        progress(OptimiseProgress(stage="start", round=0, runs_done=0,
                                  runs_planned=PROBES * problem.max_rounds,
                                  message=f"{len(passages)} passages, {len(searched)} lubricators"))
    runner = Runner(line, state, passages, targets, problem.handler_settings, jobs)
    try:
        search = _Search(
            line=line, targets=targets, today=today, rungs=rungs,
            top={k: len(rungs[k]) - 1 for k in searched}, runner=runner, horizon=horizon,
            adhesion_min_mu=adhesion_min,
            reservoir_g={k: handler.model.reservoir_g[k] for k in today},
            refill_days={k: targets_config.refill_days_of(k) for k in today},
            progress=progress, cancel=cancel, max_rounds=problem.max_rounds,
        )
        search.bounds()
        levels = search.repair(search.bisect())
        search.descend(levels)
        proposed, proposed_eval = search.proposal()
        record = SearchRecord(
            line=line, seq=state.seq, horizon=horizon, targets_config=targets_config,
            targets=targets, feasible=search.feasible, required=search.required,
            adhesion_min_mu=adhesion_min,
            today=today, today_eval=runner.evaluate([today])[0],
            proposed=proposed, proposed_eval=proposed_eval,
            bound=search.settings(search.top), bound_eval=search.bound_eval,
            searched=set(searched), capped=search.capped, reservoir_g=search.reservoir_g,
            refill_days=search.refill_days, memo=runner.memo, runs=runner.runs,
            rounds=search.rounds,
        )
        result = build_result(record, elapsed_s=time.perf_counter() - started)
    finally:
        runner.close()
    if progress is not None:
        progress(OptimiseProgress(stage="done", round=search.rounds, runs_done=runner.runs,
                                  runs_planned=runner.runs, message="done"))
    return result
