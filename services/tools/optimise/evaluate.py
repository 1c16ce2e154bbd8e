"""One evaluation: a whole line's settings run over the horizon through the what-if engine.

Every coupled group of tracks (``coupled_groups``) runs on its own fresh copy of the state
(``WhatIfEngine.run_group``: the one handler, dispenses from the settings), and after each
passage the published fields of its track are scored against the targets on that track: per
target, the samples (segments x passages) inside its band. A target's **fraction** is that
count over (passages on its track x segments measured): the share of its stretch, averaged
over the horizon, that meets it. The top-of-rail field everywhere gives the horizon's lowest
adhesion. A worker process holds one ``Evaluator`` (``init_worker``/``evaluate_in_worker``).
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from schemas.line import LineConfig
from schemas.lubricator import Lubricator
from services.core.handler import HandlerSettings
from services.core.outputs import FieldUpdate
from services.tools.optimise.targets import Target
from services.tools.whatif.engine import WhatIfEngine, WhatIfLimits, coupled_groups
from services.tools.whatif.runs import StateCopy
from twin.events import Passage
from twin.line_model import LineModel

NO_BUDGET = WhatIfLimits(max_passages=10**9, time_budget_s=float("inf"), cache_entries=1)
"""The optimiser bounds its work itself (``problem.MAX_PASSAGES``, rounds)."""


@dataclass(frozen=True)
class Evaluation:
    """What one set of settings did over the horizon.

    ``fractions``: per target key, the share met (0..1); ``grease_g``: per lubricator, what it
    fired (g); ``adhesion_min_mu``: the lowest top-of-rail mu of every published field (-).
    """

    fractions: dict[str, float]
    grease_g: dict[str, float]
    adhesion_min_mu: float


class _Score:
    """Counts of met samples per target, fed the fields after each passage."""

    def __init__(self, targets: Sequence[Target]) -> None:
        self.by_track: dict[str, list[Target]] = {}
        for target in targets:
            self.by_track.setdefault(target.track, []).append(target)
        self.met = {t.key: 0 for t in targets}
        self.passages: dict[str, int] = {}
        self.adhesion_min = float("inf")

    def __call__(self, track: str, fields: Sequence[FieldUpdate]) -> None:
        self.passages[track] = self.passages.get(track, 0) + 1
        rails = {f.rail: f for f in fields if f.track == track}
        for f in rails.values():
            self.adhesion_min = min(self.adhesion_min, float(np.min(f.adhesion_mu)))
        for target in self.by_track.get(track, ()):
            for rail, idx in target.segments:
                update = rails[rail]
                field = update.mu if target.kind == "gauge_face" else update.adhesion_mu
                mu = field[idx].astype(np.float64)
                ok = mu <= target.mu_max
                if target.mu_min is not None:
                    ok &= mu >= target.mu_min
                self.met[target.key] += int(np.count_nonzero(ok))

    def fractions(self, targets: Sequence[Target]) -> dict[str, float]:
        found = {}
        for target in targets:
            samples = self.passages.get(target.track, 0) * target.size
            found[target.key] = self.met[target.key] / samples if samples else 0.0
        return found


class Evaluator:
    """Runs sets of settings over one horizon on copies of one state."""

    def __init__(
        self, line: LineModel, state: StateCopy, passages: Sequence[Passage],
        targets: Sequence[Target], handler_settings: HandlerSettings | None = None,
    ) -> None:
        self.line = line
        self.state = state
        self.passages = tuple(passages)
        self.targets = list(targets)
        self.engine = WhatIfEngine(line, handler_settings, NO_BUDGET)
        self.groups = coupled_groups(self.passages, list(line.geometry))

    def evaluate(self, settings: Mapping[str, Lubricator]) -> Evaluation:
        """Run ``settings`` (every lubricator's) over the horizon; the targets' fractions."""
        score = _Score(self.targets)
        grease: dict[str, float] = {}
        for group in self.groups:
            wanted = set(group)
            passages = tuple(p for p in self.passages if p.track in wanted)
            overrides = {k: s for k, s in settings.items() if s.track in wanted}
            runs = self.engine.run_group(
                self.state, group, passages, overrides, after_passage=score,
            )
            for run in runs.values():
                grease.update(run.results.grease_g)
        return Evaluation(score.fractions(self.targets), grease, score.adhesion_min)


_WORKER: Evaluator | None = None


def init_worker(
    config_json: str, state: StateCopy, passages: tuple[Passage, ...],
    targets: tuple[Target, ...], handler_settings: HandlerSettings | None,
) -> None:
    """Build the worker process's evaluator (and compile the kernels once, from numba's cache)."""
    global _WORKER
    line = LineModel(LineConfig.model_validate_json(config_json))
    _WORKER = Evaluator(line, state, passages, targets, handler_settings)


def evaluate_in_worker(settings: dict[str, Lubricator]) -> Evaluation:
    """Evaluate ``settings`` in this worker process (``init_worker`` first)."""
    assert _WORKER is not None, "init_worker was not called in this process"
    return _WORKER.evaluate(settings)
