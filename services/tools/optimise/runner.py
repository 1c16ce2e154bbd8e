"""Rounds of evaluations: in this process (one job) or in worker processes (several).

A round is a short list of sets of settings; each is run once (``Evaluator``) and remembered
by its fingerprint, so a set asked again costs nothing. Which sets a round holds never depends
on the number of jobs, and every run is deterministic, so the search gives the same result on
one core or two. Workers are spawned (never forked: the API process holds a Zenoh session,
NOTES "Zenoh").
"""

import multiprocessing
from collections.abc import Mapping, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor

from schemas.lubricator import Lubricator
from services.core.handler import HandlerSettings
from services.tools.optimise.evaluate import Evaluation, Evaluator, evaluate_in_worker, init_worker
from services.tools.optimise.problem import OptimiseError
from services.tools.optimise.targets import Target
from services.tools.whatif.errors import WhatIfError
from services.tools.whatif.runs import StateCopy
from twin.events import Passage
from twin.line_model import LineModel

Settings = Mapping[str, Lubricator]
Fingerprint = tuple[tuple[str, str], ...]


def fingerprint(settings: Settings) -> Fingerprint:
    """A hashable form of a whole line's settings (sorted ids, exact JSON of each)."""
    return tuple((k, settings[k].model_dump_json()) for k in sorted(settings))


class Runner:
    """Evaluates rounds of settings, remembering every result (``memo``, in order of first run)."""

    def __init__(
        self, line: LineModel, state: StateCopy, passages: Sequence[Passage],
        targets: Sequence[Target], handler_settings: HandlerSettings | None, jobs: int,
    ) -> None:
        self.jobs = jobs
        self.memo: dict[Fingerprint, tuple[dict[str, Lubricator], Evaluation]] = {}
        self.runs = 0
        self._local: Evaluator | None = None
        self._pool: Executor | None = None
        if jobs <= 1:
            self._local = Evaluator(line, state, passages, targets, handler_settings)
        else:
            self._pool = ProcessPoolExecutor(
                max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                initializer=init_worker,
                initargs=(line.config.model_dump_json(), state, tuple(passages), tuple(targets),
                          handler_settings),
            )

    def evaluate(self, rounds: Sequence[Settings]) -> list[Evaluation]:
        """The evaluation of each set of settings (new ones run, in parallel with jobs > 1)."""
        keys = [fingerprint(s) for s in rounds]
        new: dict[Fingerprint, dict[str, Lubricator]] = {}
        for key, settings in zip(keys, rounds, strict=True):
            if key not in self.memo and key not in new:
                new[key] = dict(settings)
        if new:
            todo = list(new.items())
            try:
                if self._pool is not None:
                    results = list(self._pool.map(evaluate_in_worker, [s for _, s in todo]))
                else:
                    assert self._local is not None
                    results = [self._local.evaluate(s) for _, s in todo]
            except WhatIfError as exc:  # a horizon the engine refuses: the problem's fault
                raise OptimiseError(f"a what-if run of the search failed: {exc.message}") from None
            for (key, settings), result in zip(todo, results, strict=True):
                self.memo[key] = (settings, result)
            self.runs += len(todo)
        return [self.memo[key][1] for key in keys]

    def close(self) -> None:
        """Stop the worker processes (pending work is dropped)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
