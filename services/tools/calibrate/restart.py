"""A second start for a fit that stuck: the best point of a design over the whole prior.

The fit is local (``services.tools.calibrate.fit``): on the all-day campaign of
``benchmarks/calibrate.py`` its first steps lead onto the plateau where every walk is
saturated, the gradient there is zero and it stops with the readings 7.9 sigma off (RMS)
(docs/model.md §9). When the readings stay more than ``POOR_FIT`` sigma off after the fit,
``restart`` runs a space-filling design (scrambled Sobol', ``DESIGN_PER_PARAMETER`` points
per parameter, one batch on the workers) over the prior of ``services.tools.calibrate.
surrogate`` (a factor 10 of the start values, the schema's range) and, from its best point
if that is better than the optimum, fits again; the better of the two fits is kept. The
design's runs are not run again by the second fit or the posterior (they are handed on).
"""

import logging
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.tools.calibrate.fit import BatchEvaluator, FitResult, Loss, fit, loss_terms
from services.tools.calibrate.space import ParameterSpace, cross_checks_hold
from services.tools.calibrate.surrogate import Box

FloatArray = npt.NDArray[np.float64]

log = logging.getLogger(__name__)

POOR_FIT = 3.0
"""RMS of the normalised residuals after a fit above which it is restarted (-; the command's
warning threshold)."""
DESIGN_PER_PARAMETER = 8
"""Design points over the prior per fitted parameter."""
SEED = 1312
"""Seed of the design."""


@dataclass(frozen=True)
class Restart:
    """What the restart did: the design's runs, its best point's cost, whether it was kept."""

    design_runs: int
    best_cost: float
    kept: bool
    first_runs: int
    """Model runs of the first fit."""
    first_cost: float


def normalised_rms(fit_result: FitResult, measured: FloatArray, sigma: FloatArray) -> float:
    """RMS of the normalised residuals at the fit's optimum (-)."""
    f = (measured - fit_result.predicted_after) / sigma
    return float(np.sqrt(np.mean(f * f)))


def restart(
    space: ParameterSpace, measured: FloatArray, sigma: FloatArray, evaluate: BatchEvaluator,
    first: FitResult, *, loss: Loss, max_nfev: int | None,
) -> tuple[FitResult, Restart | None]:
    """``first``, or a better fit from the best design point when ``first`` misfits."""
    if normalised_rms(first, measured, sigma) <= POOR_FIT:
        return first, None
    n = len(space.names)
    z_low, z_high = space.z_bounds()
    box = Box.around(np.zeros(n), [None] * n, z_low, z_high)
    design = box.design(DESIGN_PER_PARAMETER * n, SEED)
    design = design[cross_checks_hold(space, design)]
    predictions = evaluate([space.values(z) for z in design])
    costs = [float(0.5 * np.sum(loss_terms(loss, (measured - p) / sigma)[0])) for p in predictions]
    best = int(np.argmin(costs))
    known = dict(first.runs)
    known.update({z.tobytes(): p for z, p in zip(design, predictions, strict=True)})
    log.info("the fit stuck %.1f sigma off: %d design runs over the prior, best cost %.4g "
             "(the fit's %.4g)", normalised_rms(first, measured, sigma), len(design),
             costs[best], first.cost_after)
    if not costs[best] < first.cost_after:
        return first, Restart(len(design), costs[best], False, first.evaluations,
                              first.cost_after)
    second = fit(space, measured, sigma, evaluate, loss=loss, max_nfev=max_nfev,
                 z_init=design[best], known=known)
    kept = second.cost_after < first.cost_after
    return (second if kept else first), Restart(
        len(design), costs[best], kept, first.evaluations, first.cost_after,
    )
