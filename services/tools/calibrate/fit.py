"""The fit: robust least squares in ``z = ln(value / start)`` and each parameter's uncertainty.

**Residuals** ``f_i = (measured_i - predicted_i(theta)) / sigma_i`` (-), one per reading.
**Optimiser**: ``scipy.optimize.least_squares`` (trust-region reflective, the schema's bounds
in ``z``, ``services.tools.calibrate.space``, a first trust region of ``INITIAL_RADIUS``; with
the friction law's plateaus among the parameters, in two stages, ``PLATEAUS``; a trial point
that breaks a cross-check of the schema is not run but given residuals of ten times the
start's largest, so its cost is above the start's and the optimiser steps back) with a
robust loss on the normalised residuals, ``f_scale = 1`` (a reading one sigma off is where
the loss starts to bend): ``soft_l1``
(default) ``rho(u) = 2 (sqrt(1 + u) - 1)``, ``huber`` ``rho(u) = u`` for ``u <= 1`` else
``2 sqrt(u) - 1``, or ``linear`` ``rho(u) = u`` (plain least squares), ``u = f^2``. The fit
is local: from start values far from the readings it can end in a side valley (the report
warns when the residuals stay large).
**Jacobian** by forward differences in ``z`` (step ``FD_STEP * max(1, |z_j|)``, backwards at
an upper bound): the base point and one point per parameter, evaluated as one batch by the
evaluator (``services.tools.calibrate.pool``: in parallel over the worker processes). Every
point is a pure function of its parameter values, so the fit does not depend on how many
workers ran the batch.

**Uncertainty** at the optimum (docs/model.md "Calibration"): ``cov_z = s^2 (J^T J)^-1``,
``J`` the Jacobian of the normalised residuals in ``z``, with ``s^2`` Huber's estimate of the
residual variance of an M-estimate (Huber, *Robust Statistics*, Wiley 1981, §7.6):
``s^2 = K^2 [sum psi(f_i)^2 / (m - n)] / [mean psi'(f_i)]^2``, ``K = 1 + (n/m) var(psi') /
mean(psi')^2``, ``psi`` the derivative of the loss in ``f`` (``m`` readings, ``n``
parameters). For ``linear`` it is the reduced chi-square ``sum f_i^2 / (m - n)``; for any
loss it is about 1 when the readings scatter by their stated sigma (normal errors), and a
few outliers do not inflate it. Per parameter ``std = value * std_z`` (delta method) and
``[low, high] = value exp(-/+ 1.96 std_z)`` in the parameter's unit, clipped to its schema range.
When ``J^T J`` is ill-conditioned (an eigenvalue below ``RCOND`` times the largest) the
readings do not determine every parameter: the parameters carried by those eigenvectors are
marked not identifiable (no std, no interval) and the rest use the pseudo-inverse.
"""

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from services.tools.calibrate.space import ParameterSpace, schema_bound

FloatArray = npt.NDArray[np.float64]
Loss = Literal["soft_l1", "huber", "linear"]
LOSSES: tuple[Loss, ...] = ("soft_l1", "huber", "linear")

log = logging.getLogger(__name__)

FD_STEP = 1e-6
"""Relative forward-difference step in ``z`` (-): well above the model's rounding (1e-16 of
mu, so about 1e-10 of a column) and small against the parameters' curvature."""
INITIAL_RADIUS = 3.0
"""The optimiser's first trust region, in ``z`` (-): steps up to a factor e^3 = 20 at first.
Fronts of grease make the cost many-valleyed (a reading flips from mu_dry to mu_lub as a front
passes it); a first region of radius 1 (scipy's default at ``z = 0``) ended in a side valley
of the identifiability campaign, 2 to 5 did not. Neither it nor a coarse start grid (tried:
each front parameter at half, once and twice its start) found the truth of the all-day
campaign of ``benchmarks/calibrate.py`` with two parameters: both ended on the plateau where
every walk is saturated (docs/model.md §9)."""
PLATEAUS = frozenset({
    "transport.mu_dry", "transport.mu_lub", "top_of_rail.mu_dry", "top_of_rail.mu_fm",
})
"""The friction law's plateaus. With other parameters fitted too, a first stage holds them at
their start values and fits the others (the fronts' positions), then all are fitted from
there: readings on the wrong side of a front otherwise pull the plateaus together (mu_dry
down to mu_lub, where mu no longer depends on grease and the fit is stuck), as the first try
on a campaign over the whole demo day did."""
RCOND = 1e-8
"""Eigenvalues of ``H`` below this share of the largest count as zero: an ill-conditioned fit."""
NULL_SHARE = 0.05
"""A parameter whose squared loadings on the null eigenvectors sum above this share is marked
not identifiable: the pseudo-inverse leaves that direction out of its std. Assumption (a
threshold, no source). It does not catch a parameter that trades against an undetermined one
along a curved valley: docs/model.md §9 gives the case (k_consume beside c_per_mg)."""
MAX_LOG_SPREAD = 700.0
"""Largest ``1.96 std_z`` turned into an interval (``exp`` of more overflows a float)."""
Z95 = 1.959963984540054
"""Two-sided 95 % quantile of the normal distribution."""

BatchEvaluator = Callable[[Sequence[dict[str, float]]], list[FloatArray]]
"""Predictions of every reading for each of a batch of parameter sets, in order."""


class CalibrationError(ValueError):
    """A calibration that cannot run as asked; the message says what was wrong."""


@dataclass(frozen=True)
class Estimate:
    """One fitted parameter: value, standard deviation and 95 % interval (its unit)."""

    value: float
    std: float | None
    low: float | None
    high: float | None
    identifiable: bool


@dataclass(frozen=True)
class FitResult:
    """The optimum, its uncertainty, and what the optimiser did."""

    estimates: dict[str, Estimate]
    predicted_before: FloatArray
    predicted_after: FloatArray
    status: int
    message: str
    nfev: int
    njev: int
    evaluations: int
    """Model runs in all (residual points and Jacobian columns)."""
    refused: int
    """Trial points refused without a run: they broke a cross-check (``mu_lub < mu_dry``)."""
    stages: int
    """Optimiser runs: 2 when the plateaus were held in a first stage (``PLATEAUS``)."""
    cost_before: float
    cost_after: float
    s2: float
    condition: float
    ill_conditioned: bool
    loss: Loss
    z_opt: FloatArray
    """The optimum in ``z = ln(value / start)``."""
    std_z: tuple[float | None, ...]
    """The Laplace (Jacobian) standard deviation of each ``z`` (None: not identifiable)."""
    runs: dict[bytes, FloatArray]
    """Every model run of the fit: predictions by ``z.tobytes()`` (the posterior reuses them)."""


def loss_terms(loss: Loss, f: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``rho(f^2)``, ``psi(f)`` and ``psi'(f)`` of the loss (``f_scale = 1``).

    The cost is ``sum rho(f^2) / 2``; ``psi`` is its derivative in ``f``,
    ``psi = rho'(f^2) f``, and ``psi' = rho'(f^2) + 2 f^2 rho''(f^2)``.
    """
    u = f * f
    if loss == "linear":
        return u, f, np.ones_like(f)
    if loss == "soft_l1":
        root = np.sqrt(1.0 + u)
        return 2.0 * (root - 1.0), f / root, 1.0 / (root * root * root)
    inner = u <= 1.0
    root = np.sqrt(np.where(inner, 1.0, u))
    rho = np.where(inner, u, 2.0 * root - 1.0)
    return rho, np.where(inner, f, f / root), np.where(inner, 1.0, 0.0)


def robust_scale(loss: Loss, f: FloatArray, n: int) -> float:
    """Huber's estimate of the residual variance ``s^2`` of an M-estimate (module docs)."""
    m = len(f)
    _, psi, dpsi = loss_terms(loss, f)
    mean_dpsi = float(np.mean(dpsi))
    if not mean_dpsi > 0.0:
        return math.inf  # every reading beyond the loss' reach: no scale
    k = 1.0 + (n / m) * float(np.var(dpsi)) / mean_dpsi**2
    return k * k * float(np.sum(psi * psi) / (m - n)) / mean_dpsi**2


class _Residuals:
    """``f(z)`` and its forward-difference Jacobian, each point evaluated once (cached)."""

    def __init__(
        self, space: ParameterSpace, measured: FloatArray, sigma: FloatArray,
        evaluate: BatchEvaluator,
    ) -> None:
        self.space = space
        self.measured = measured
        self.sigma = sigma
        self.evaluate = evaluate
        self.lower, self.upper = space.z_bounds()
        self.cache: dict[bytes, FloatArray] = {}
        self.predicted: dict[bytes, FloatArray] = {}
        self.evaluations = 0
        self.invalid = 0
        self.penalty = math.inf

    def batch(self, points: list[FloatArray]) -> list[FloatArray]:
        """``f`` at each point, the points not yet known run as one batch."""
        missing = [z for z in points if z.tobytes() not in self.cache]
        runnable = []
        for z in missing:
            if self.space.check(self.space.values(z)) is None:
                runnable.append(z)
            else:  # refused, not run: a cost above the start's, so the optimiser steps back
                self.invalid += 1
                self.cache[z.tobytes()] = np.full_like(self.measured, self.penalty)
        if runnable:
            predictions = self.evaluate([self.space.values(z) for z in runnable])
            self.evaluations += len(runnable)
            for z, predicted in zip(runnable, predictions, strict=True):
                self.predicted[z.tobytes()] = predicted
                self.cache[z.tobytes()] = (self.measured - predicted) / self.sigma
        return [self.cache[z.tobytes()] for z in points]

    def f(self, z: FloatArray) -> FloatArray:
        return self.batch([np.array(z, dtype=np.float64)])[0]

    def jac(self, z: FloatArray, free: Sequence[int] | None = None) -> FloatArray:
        """Forward differences of ``f`` at ``z`` in the ``free`` coordinates (default all)."""
        z = np.array(z, dtype=np.float64)
        chosen = list(range(len(z))) if free is None else list(free)
        points = [z]
        for j in chosen:
            step = FD_STEP * max(1.0, abs(float(z[j])))
            moved = z.copy()
            moved[j] = z[j] + (-step if z[j] + step > self.upper[j] else step)
            points.append(moved)
        base, *shifted = self.batch(points)
        columns = [
            (col - base) / (points[k + 1][j] - z[j])
            for k, (j, col) in enumerate(zip(chosen, shifted, strict=True))
        ]
        return np.column_stack(columns)

    def solve(
        self, z_init: FloatArray, free: list[int], loss: Loss, max_nfev: int | None,
    ) -> tuple[FloatArray, Any]:
        """``least_squares`` over the ``free`` coordinates of ``z``, the others held."""
        lower, upper = self.lower[free], self.upper[free]

        def full(y: FloatArray) -> FloatArray:
            z = z_init.copy()
            z[free] = y
            return z

        solution = least_squares(
            lambda y: self.f(full(y)), z_init[free], jac=lambda y: self.jac(full(y), free),
            bounds=(lower, upper), method="trf", loss=loss, f_scale=1.0, max_nfev=max_nfev,
            x_scale=INITIAL_RADIUS,
        )
        return full(np.asarray(solution.x, dtype=np.float64)), solution


def fit(
    space: ParameterSpace,
    measured: FloatArray,
    sigma: FloatArray,
    evaluate: BatchEvaluator,
    *,
    loss: Loss = "soft_l1",
    max_nfev: int | None = None,
    z_init: FloatArray | None = None,
    known: dict[bytes, FloatArray] | None = None,
) -> FitResult:
    """Fit ``space``'s parameters to the readings (module docs); deterministic.

    The optimiser starts at ``z_init`` (default the start values, ``z = 0``); the residuals
    "before" are always the start values'. ``known``: predictions already run, by
    ``z.tobytes()`` (not run again).
    """
    m, n = len(measured), len(space.names)
    if m <= n:
        raise CalibrationError(
            f"{m} readings cannot determine {n} parameters with an uncertainty: give more "
            f"readings than parameters (or fewer --params)"
        )
    residuals = _Residuals(space, measured, sigma, evaluate)
    for key, predicted in (known or {}).items():
        residuals.predicted[key] = predicted
        residuals.cache[key] = (measured - predicted) / sigma
    z0 = space.z_start()
    f0 = residuals.f(z0)
    residuals.penalty = 10.0 * (float(np.max(np.abs(f0))) + 1.0)
    before = residuals.predicted[z0.tobytes()]
    everything = list(range(n))
    fronts = [j for j, name in enumerate(space.names) if name not in PLATEAUS]
    stages = [fronts, everything] if 0 < len(fronts) < n else [everything]
    z, nfev, njev = (z0 if z_init is None else np.array(z_init, dtype=np.float64)), 0, 0
    for free in stages:
        z, solution = residuals.solve(z, free, loss, max_nfev)
        nfev += int(solution.nfev)
        njev += int(solution.njev or 0)
    jacobian = residuals.jac(z)
    f = residuals.f(z)
    if residuals.invalid:
        log.info("%d trial points broke a cross-check of the parameters and were refused",
                 residuals.invalid)
    rho = loss_terms(loss, f)[0]
    hessian = jacobian.T @ jacobian
    s2 = robust_scale(loss, f, n)
    estimates, condition, ill = _estimates(space, z, hessian, s2)
    if ill:  # said again by the command's report
        log.info(
            "the readings do not determine every parameter (condition number of J^T J "
            "%.3g): %s", condition,
            ", ".join(name for name, e in estimates.items() if not e.identifiable) or "none singly",
        )
    return FitResult(
        estimates=estimates,
        predicted_before=before,
        predicted_after=residuals.predicted[z.tobytes()],
        status=int(solution.status),
        message=str(solution.message),
        nfev=nfev,
        njev=njev,
        evaluations=residuals.evaluations,
        refused=residuals.invalid,
        stages=len(stages),
        cost_before=float(0.5 * np.sum(loss_terms(loss, f0)[0])),
        cost_after=float(0.5 * np.sum(rho)),
        s2=s2,
        condition=condition,
        ill_conditioned=ill,
        loss=loss,
        z_opt=z,
        std_z=tuple(
            None if e.std is None else e.std / e.value for e in estimates.values()
        ),
        runs=dict(residuals.predicted),
    )


def _estimates(
    space: ParameterSpace, z: FloatArray, hessian: FloatArray, s2: float,
) -> tuple[dict[str, Estimate], float, bool]:
    """Per parameter the estimate and its uncertainty; the condition number; ill or not."""
    eigenvalues, vectors = np.linalg.eigh(hessian)
    largest = float(eigenvalues[-1]) if len(eigenvalues) else 0.0
    null = eigenvalues <= RCOND * largest if largest > 0.0 else np.ones(len(eigenvalues), bool)
    smallest = float(eigenvalues[0])
    condition = math.inf if smallest <= 0.0 else largest / smallest
    inverse = np.zeros_like(eigenvalues)
    inverse[~null] = 1.0 / eigenvalues[~null]
    scale = s2 if math.isfinite(s2) else math.nan  # no scale: no std (below)
    with np.errstate(invalid="ignore"):
        cov_z = scale * (vectors * inverse) @ vectors.T
    null_share = np.sum(vectors[:, null] ** 2, axis=1)
    estimates = {}
    values = space.values(z)
    for j, name in enumerate(space.names):
        value = values[name]
        if null_share[j] > NULL_SHARE:
            estimates[name] = Estimate(value, None, None, None, identifiable=False)
            continue
        std_z = math.sqrt(max(float(cov_z[j, j]), 0.0))
        if not math.isfinite(std_z):  # no residual scale (every reading beyond the loss' reach)
            estimates[name] = Estimate(value, None, None, None, identifiable=False)
            continue
        bound = schema_bound(name)
        spread = min(Z95 * std_z, MAX_LOG_SPREAD)
        low = value * math.exp(-spread)
        high = value * math.exp(spread)
        if bound.low is not None:
            low = max(low, bound.low)
        if bound.high is not None:
            high = min(high, bound.high)
        estimates[name] = Estimate(value, value * std_z, low, high, identifiable=True)
    return estimates, condition, bool(np.any(null))
