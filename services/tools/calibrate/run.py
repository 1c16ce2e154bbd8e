"""One calibration from day files and a readings file to its outputs (``lubtwin calibrate``)."""

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from schemas.line import LineConfig
from services.tools.calibrate.fit import FitResult, Loss, fit
from services.tools.calibrate.outputs import calibration_json, write_outputs
from services.tools.calibrate.pool import Evaluator
from services.tools.calibrate.posterior import PosteriorResult, default_max_runs, sample_posterior
from services.tools.calibrate.problem import ProblemSpec, assign_days
from services.tools.calibrate.readings import read_readings
from services.tools.calibrate.restart import restart
from services.tools.calibrate.space import ParameterSpace, parse_names
from services.tools.calibrate.stats import residual_stats
from services.tools.replay.day import open_day
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.observation import reading_curve

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CalibrationRun:
    """A finished calibration: the document written, the files, the fit, the wall time (s)."""

    document: dict[str, Any]
    paths: list[Path]
    fit: FitResult
    posterior: PosteriorResult | None
    elapsed_s: float


def calibrate(
    days: Sequence[Path],
    measurements: Path,
    out: Path,
    *,
    params: str | None = None,
    config: LineConfig | None = None,
    loss: Loss = "soft_l1",
    jobs: int = 2,
    max_nfev: int | None = None,
    posterior: bool = True,
    posterior_runs: int | None = None,
) -> CalibrationRun:
    """Fit the line's parameters to the readings over the days; write the outputs to ``out``.

    With ``posterior`` (the default) the posterior is sampled from the optimum with at most
    ``posterior_runs`` more model runs (``services.tools.calibrate.posterior``; default
    ``default_max_runs``) and the reported values, std and intervals are the posterior's;
    without it they are the least-squares optimum and its Jacobian (Laplace) uncertainty.
    """
    started = time.perf_counter()
    logs = [open_day(Path(path)) for path in days]
    base = config if config is not None else logs[0].config()
    line = LineModel(base)
    found = read_readings(measurements, line)
    readings = found.friction
    assign_days(logs, readings)  # a reading no day covers fails here, before any worker starts
    names = parse_names(params, {r.interface for r in readings})
    space = ParameterSpace.of(base, names)
    start = dict(zip(names, space.start, strict=True))
    spec = ProblemSpec(tuple(Path(p) for p in days), base, tuple(readings))
    measured = np.array([r.mu for r in readings], dtype=np.float64)
    sigma = np.array([r.sigma for r in readings], dtype=np.float64)
    with Evaluator(spec, jobs, start) as evaluate:
        result = fit(space, measured, sigma, evaluate, loss=loss, max_nfev=max_nfev)
        result, restarted = restart(space, measured, sigma, evaluate, result, loss=loss,
                                    max_nfev=max_nfev)
        sampled = None
        if posterior:
            sampled = sample_posterior(
                space, measured, sigma, evaluate, result.z_opt, result.std_z, loss=loss,
                s2=result.s2, known=result.runs,
                max_runs=default_max_runs(len(names)) if posterior_runs is None else posterior_runs,
            )
    model = TwinModel(line)
    curves = [reading_curve(model, r) for r in readings]
    document = calibration_json(
        result, start,
        residual_stats(readings, curves, result.predicted_before),
        residual_stats(readings, curves, result.predicted_after),
        [Path(p).name for p in days], len(readings), found.other, sampled, restarted,
    )
    paths = write_outputs(Path(out), document, readings, result, sampled)
    return CalibrationRun(document, paths, result, sampled, time.perf_counter() - started)
