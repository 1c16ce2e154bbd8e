"""The posterior of the fitted parameters, sampled with emcee on a surrogate the model checks.

Why: the Jacobian's standard deviations (``services.tools.calibrate.fit``) hold where the
cost's valley is straight; with five gauge-face parameters k_consume, s_wheel and c_per_mg
trade along a curved valley and those std were 7-13 std too small (docs/model.md §9).

**Posterior** in ``z = ln(value / start)``: the prior is uniform in ``z`` (log-uniform in the
value) within a factor ``surrogate.PRIOR_FACTOR`` of the start and the schema's range, zero
where a cross-check of the schema fails (``mu_lub < mu_dry``) — an assumption, no source;
the likelihood is the fit's own loss, ``ln L = -sum rho(f_i^2) / (2 T)``, ``f_i`` the normalised
residuals (for ``linear``: the normal likelihood of the stated sigma) and ``T = max(1, s^2)``
(Huber's scale at the optimum: readings that scatter more than their stated sigma widen the
posterior; they never narrow it).

**Sampler**: ``emcee.EnsembleSampler`` (Foreman-Mackey et al. 2013, the affine-invariant
stretch move of Goodman & Weare 2010), ``WALKERS_PER_PARAMETER`` walkers per parameter,
started in a small ball (1 % of the box) at the best model run so far (the least-squares
optimum, or a design point better than it when the fit stuck far off), kept 5 % of the box
inside its edges, ``STEPS`` steps of which the first
``BURN`` are dropped, seeded: the same samples in every run. Its likelihood is computed on
the surrogate (``services.tools.calibrate.surrogate``), built from model runs in a box
around the optimum.

**Rounds** (at most ``max_runs`` model runs in all, run as batches on the calibration's
worker processes): a space-filling design of the box (``DESIGN_PER_PARAMETER`` points per
parameter) is run; then per round the surrogate is built from every run so far, sampled,
and the model is run at ``DRAWS_PER_PARAMETER`` draws per parameter of that sample. The
draws check the surrogate: importance weights ``w = L_model / L_surrogate`` (self-normalised;
the prior cancels), their effective share ``(sum w)^2 / (N sum w^2)``, and the surrogate's
largest error at the draws in sigma. The posterior is **validated** when that share is at
least ``ESS_SHARE``, no coordinate's draws crowd an edge of the box, at least
``MIN_ROUNDS`` rounds ran, the best of the draws fits the readings within ``MISFIT_RMS``
sigma (RMS), and no model run outside the sample's range is as likely as the sample's
median draw (another valley, which the walkers did not visit); otherwise the draws
join the runs, a crowded coordinate's box is widened, and another round starts. The last
round's sample is reported, validated or not (``meta.posterior.validated`` says which, and
the command warns).

**Reported** per parameter: ``value`` the posterior median, ``std`` the posterior standard
deviation, ``[low, high]`` the central 95 % credible interval (2.5 and 97.5 % quantiles of
the marginal), in the parameter's unit; and the correlation matrix of ``z`` (Pearson, of the
logarithms of the values) over the sample.
"""

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import emcee
import numpy as np
import numpy.typing as npt

from services.tools.calibrate.fit import BatchEvaluator, Loss, loss_terms
from services.tools.calibrate.space import ParameterSpace, cross_checks_hold
from services.tools.calibrate.surrogate import Box, Surrogate

FloatArray = npt.NDArray[np.float64]

log = logging.getLogger(__name__)

WALKERS_PER_PARAMETER = 8
"""emcee walkers per fitted parameter (at least 16 in all; emcee needs more than 2 n)."""
STEPS = 3000
"""Steps of every walker on the surrogate (cheap: no model run)."""
BURN = 1000
"""Steps dropped at the start (the walkers leave the optimum's small ball)."""
THIN = 5
"""Every THIN-th step of the rest is kept."""
DESIGN_PER_PARAMETER = 8
"""Model runs of the first, space-filling design, per fitted parameter."""
DRAWS_PER_PARAMETER = 6
"""Model runs at draws of the surrogate's posterior per round, per fitted parameter."""
ESS_SHARE = 0.5
"""Effective share of the importance weights above which the surrogate's posterior is
taken as the model's (assumption, a common rule of thumb)."""
MIN_ROUNDS = 2
"""Rounds at least: the first surrogate knows only the space-filling design, spread over the
box; its draws, added as points, make the second accurate where the posterior is (on a toy
with a grid's answer, ``test_calibrate_posterior.py``, the first passed the check with the
median 0.24 posterior std off; the second's error at its draws was 0.002 sigma)."""
MISFIT_RMS = 3.0
"""Largest RMS of the normalised residuals, at the best model run among a round's draws, of a
posterior that counts as validated (-; the command's warning threshold for a poor fit). The
importance weights check the surrogate only where it puts mass: a sample around a side
valley that fits the readings no better than 3 sigma is not the posterior of a model that
fits them (the all-day campaign of ``benchmarks/calibrate.py``)."""
LEVEL = 0.95
"""The credible interval's probability: central, from the 2.5 and 97.5 % quantiles."""
SEED = 20261224
"""Seed of the design, the walkers' start and the sampler."""


def default_max_runs(n: int) -> int:
    """The default bound on model runs: the design and four rounds of draws."""
    return (DESIGN_PER_PARAMETER + 4 * DRAWS_PER_PARAMETER) * n


@dataclass(frozen=True)
class Marginal:
    """One parameter's posterior, in its unit: median, std, central credible interval."""

    median: float
    std: float
    low: float
    high: float


@dataclass(frozen=True)
class PosteriorResult:
    """The sampled posterior and how far the model confirmed it."""

    names: tuple[str, ...]
    start: tuple[float, ...]
    """The start values: a sample's value is ``start * exp(z)``."""
    marginals: dict[str, Marginal]
    correlation: FloatArray
    samples_z: FloatArray
    log_likelihood: FloatArray
    """The surrogate's log-likelihood of each sample (the prior is flat where it is not 0)."""
    model_runs: int
    rounds: int
    validated: bool
    ess_share: float
    max_error_sigma: float
    """The surrogate's largest error at the last round's draws, in sigma of the reading."""
    crowded: tuple[str, ...]
    """Parameters whose draws crowded an edge of the box in the last round."""
    best_rms_normalised: float
    """RMS of the normalised residuals of the best model run at the last round's draws."""
    fitting_elsewhere: int
    """Model runs outside the sample's range (any parameter) as likely as its median draw:
    evidence of another valley the sampler did not visit."""
    acceptance: float
    temperature: float
    box_low: FloatArray
    box_high: FloatArray


def log_likelihood(f: FloatArray, loss: Loss, temperature: float) -> FloatArray:
    """``-sum rho(f^2) / (2 T)`` of each row of normalised residuals ``f``."""
    rho = loss_terms(loss, f)[0]
    return np.asarray(-0.5 * np.sum(np.atleast_2d(rho), axis=1) / temperature, dtype=np.float64)


def sample_posterior(
    space: ParameterSpace,
    measured: FloatArray,
    sigma: FloatArray,
    evaluate: BatchEvaluator,
    z_opt: FloatArray,
    std_z: Sequence[float | None],
    *,
    loss: Loss,
    s2: float,
    max_runs: int,
    known: dict[bytes, FloatArray] | None = None,
) -> PosteriorResult:
    """Sample the posterior (module docs) with at most ``max_runs`` new model runs.

    ``known``: predictions already computed (the fit's runs, by ``z.tobytes()``); those inside
    the first box join the surrogate's points for free.
    """
    n = len(space.names)
    temperature = max(1.0, s2) if math.isfinite(s2) else 1.0
    z_low, z_high = space.z_bounds()
    box = Box.around(z_opt, std_z, z_low, z_high)
    valid: Callable[[FloatArray], bool] = lambda z: space.check(space.values(z)) is None  # noqa: E731
    points: list[FloatArray] = []
    predictions: list[FloatArray] = []
    runs = 0

    def run(batch: list[FloatArray]) -> list[FloatArray]:
        nonlocal runs
        batch = [z for z in batch if valid(z)]
        out = evaluate([space.values(z) for z in batch]) if batch else []
        runs += len(batch)
        return out

    # the optimum and the fit's other runs in the box, then a space-filling design
    for key, predicted in (known or {}).items():
        z = np.frombuffer(key, dtype=np.float64)
        if len(z) == n and box.inside(z)[0] and _far_from(z, points, box):
            points.append(z.copy())
            predictions.append(predicted)
    design = [z for z in box.design(DESIGN_PER_PARAMETER * n, SEED) if valid(z)]
    predictions += run(design[: max(0, max_runs - runs)])
    points += design[: len(predictions) - len(points)]

    rng = np.random.default_rng(SEED)
    rounds = 0
    result: PosteriorResult | None = None
    while True:
        rounds += 1
        surrogate = Surrogate(box, np.array(points), np.array(predictions))
        # the walkers start at the best model run so far: the optimum, or a point of the
        # design better than it (a fit stuck on a plateau: the design spans the prior there)
        exact = log_likelihood((measured - np.array(predictions)) / sigma, loss, temperature)
        best = np.array(points[int(np.argmax(exact))])
        samples, logl, acceptance = _sample(surrogate, box, space, measured, sigma, loss,
                                            temperature, best, rng)
        budget = max_runs - runs
        count = min(DRAWS_PER_PARAMETER * n, len(samples), budget)
        if count <= 0:
            result = _result(space, samples, logl, box, runs, rounds, acceptance, temperature,
                             validated=False, ess=math.nan, error=math.nan, crowded=(),
                             fit_rms=math.nan, elsewhere=0)
            break
        chosen = samples[rng.choice(len(samples), size=count, replace=False)]
        truth = np.array(run(list(chosen)))
        guess = surrogate(chosen)
        lw = (log_likelihood((measured - truth) / sigma, loss, temperature)
              - log_likelihood((measured - guess) / sigma, loss, temperature))
        w = np.exp(lw - np.max(lw))
        ess = float(np.sum(w) ** 2 / (len(w) * np.sum(w * w)))
        error = float(np.max(np.abs(truth - guess) / sigma))
        crowded = box.crowded(samples)
        fit_rms = float(np.min(np.sqrt(np.mean(((measured - truth) / sigma) ** 2, axis=1))))
        elsewhere = _fitting_elsewhere(np.array(points), np.array(predictions), samples, logl,
                                       measured, sigma, loss, temperature)
        validated = (ess >= ESS_SHARE and not crowded and rounds >= MIN_ROUNDS
                     and fit_rms <= MISFIT_RMS and elsewhere == 0)
        log.info("posterior round %d: %d model runs so far, importance share %.2f, surrogate "
                 "error up to %.2f sigma, crowded %s, best draw %.2f sigma RMS", rounds, runs,
                 ess, error, [space.names[j] for j in crowded], fit_rms)
        result = _result(space, samples, logl, box, runs, rounds, acceptance, temperature,
                         validated=validated, ess=ess, error=error,
                         crowded=tuple(space.names[j] for j in crowded), fit_rms=fit_rms,
                         elsewhere=elsewhere)
        if validated or max_runs - runs <= 0:
            break
        points += list(chosen)
        predictions += list(truth)
        box.widen(crowded)
        if crowded:  # the widened box needs points of its own where the draws could not go
            extra = [z for z in box.design(2 * n, SEED + rounds) if valid(z)]
            extra = extra[: max(0, max_runs - runs)]
            predictions += run(extra)
            points += extra
    return result


def _fitting_elsewhere(
    points: FloatArray, predictions: FloatArray, samples: FloatArray, logl: FloatArray,
    measured: FloatArray, sigma: FloatArray, loss: Loss, temperature: float,
) -> int:
    """Count model runs outside the sample's range as likely as its typical draw.

    Outside in any parameter, with a likelihood at least the sample's median: a region as
    probable as the sample's bulk, which the walkers did not visit (another valley). (The
    least likely draw was tried as the bar: on the five-parameter morning campaign a run just
    past the sample's tail passed it, a false alarm.)
    """
    if len(points) == 0:
        return 0
    outside = np.any((points < samples.min(axis=0)) | (points > samples.max(axis=0)), axis=1)
    exact = log_likelihood((measured - predictions) / sigma, loss, temperature)
    return int(np.sum(outside & (exact >= float(np.median(logl)))))


def _far_from(z: FloatArray, points: list[FloatArray], box: Box) -> bool:
    """Whether ``z`` is not within 1e-3 of the box's scale of a point already kept.

    The fit's finite-difference points lie 1e-6 apart: as interpolation points they would
    make the spline singular.
    """
    if not points:
        return True
    distance = np.min(np.max(np.abs(box.scaled(np.array(points)) - box.scaled(z)), axis=1))
    return bool(distance > 1e-3)


def _sample(
    surrogate: Surrogate, box: Box, space: ParameterSpace, measured: FloatArray,
    sigma: FloatArray, loss: Loss, temperature: float, z_opt: FloatArray,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray, float]:
    """Sample the surrogate's posterior in the box with emcee.

    Returns the kept samples, their log-likelihood and the mean acceptance.
    """
    n = len(z_opt)
    walkers = max(16, WALKERS_PER_PARAMETER * n)
    walkers += walkers % 2
    low, high = box.low, box.high

    def log_prob(z: FloatArray) -> FloatArray:
        z = np.atleast_2d(z)
        out = np.full(len(z), -np.inf)
        ok = box.inside(z) & cross_checks_hold(space, z)
        if np.any(ok):
            f = (measured - surrogate(z[ok])) / sigma
            out[ok] = log_likelihood(f, loss, temperature)
        return out

    width = high - low
    centre = np.clip(z_opt, low + 0.05 * width, high - 0.05 * width)  # 5 sd from every edge
    start = np.clip(centre + 0.01 * width * rng.standard_normal((walkers, n)), low, high)
    sampler = emcee.EnsembleSampler(walkers, n, log_prob, vectorize=True)
    sampler.random_state = np.random.RandomState(int(rng.integers(2**31))).get_state()
    sampler.run_mcmc(start, STEPS, progress=False)
    chain = sampler.get_chain(discard=BURN, thin=THIN, flat=True)
    logl = sampler.get_log_prob(discard=BURN, thin=THIN, flat=True)
    return (np.asarray(chain, dtype=np.float64), np.asarray(logl, dtype=np.float64),
            float(np.mean(sampler.acceptance_fraction)))


def _result(
    space: ParameterSpace, samples: FloatArray, logl: FloatArray, box: Box, runs: int, rounds: int,
    acceptance: float, temperature: float, *, validated: bool, ess: float, error: float,
    crowded: tuple[str, ...], fit_rms: float, elsewhere: int,
) -> PosteriorResult:
    tail = (1.0 - LEVEL) / 2.0
    marginals = {}
    for j, name in enumerate(space.names):
        values = space.start[j] * np.exp(samples[:, j])
        low, median, high = np.quantile(values, [tail, 0.5, 1.0 - tail])
        marginals[name] = Marginal(float(median), float(np.std(values)), float(low), float(high))
    correlation = np.atleast_2d(np.corrcoef(samples, rowvar=False))
    return PosteriorResult(
        names=space.names, start=space.start, marginals=marginals, correlation=correlation, samples_z=samples,
        log_likelihood=logl,
        model_runs=runs, rounds=rounds, validated=validated, ess_share=ess,
        max_error_sigma=error, crowded=crowded, best_rms_normalised=fit_rms,
        fitting_elsewhere=elsewhere,
        acceptance=acceptance,
        temperature=temperature, box_low=box.low, box_high=box.high,
    )
