"""Model runs for a calibration, in parallel over worker processes (``--jobs``).

Each worker builds the problem once (``Problem``: the day files opened, their inputs parsed)
and runs it once at the start values, so its kernels are compiled (or loaded from numba's
cache) before the first batch; then it takes parameter sets and returns predictions. A batch
(the base point and one point per parameter of a Jacobian) is spread over the workers and its
results come back in the batch's order: every prediction is a function of its parameter
values alone, so the fit is the same for any number of workers. ``jobs=1`` runs in this
process. Workers are started with ``spawn`` (a fresh interpreter: no threads or numba state
inherited through ``fork``).
"""

import multiprocessing
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from types import TracebackType

import numpy as np
import numpy.typing as npt

from services.tools.calibrate.problem import Problem, ProblemSpec

FloatArray = npt.NDArray[np.float64]

_PROBLEM: Problem | None = None


def _start_worker(spec: ProblemSpec, warm: Mapping[str, float]) -> None:
    global _PROBLEM
    _PROBLEM = Problem(spec)
    _PROBLEM.predict(warm)  # compile (or load) the kernels once, before the first batch


def _predict(values: Mapping[str, float]) -> FloatArray:
    assert _PROBLEM is not None, "worker started without its problem"
    return _PROBLEM.predict(values)


class Evaluator:
    """Predictions of batches of parameter sets on ``jobs`` processes (module docs)."""

    def __init__(self, spec: ProblemSpec, jobs: int, warm: Mapping[str, float]) -> None:
        self.jobs = jobs
        self.pool: ProcessPoolExecutor | None = None
        self.local: Problem | None = None
        if jobs <= 1:
            self.local = Problem(spec)
        else:
            self.pool = ProcessPoolExecutor(
                max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                initializer=_start_worker, initargs=(spec, dict(warm)),
            )

    def __call__(self, batch: Sequence[Mapping[str, float]]) -> list[FloatArray]:
        """The predictions of each parameter set of ``batch``, in order."""
        if self.local is not None:
            return [self.local.predict(values) for values in batch]
        assert self.pool is not None
        return list(self.pool.map(_predict, batch))

    def close(self) -> None:
        """Stop the workers."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None

    def __enter__(self) -> "Evaluator":
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()
