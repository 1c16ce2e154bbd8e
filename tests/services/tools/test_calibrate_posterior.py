"""The posterior sampler of ``lubtwin calibrate`` (``services.tools.calibrate.posterior``).

Two checks against an independent computation: on a curved two-parameter toy whose
posterior a plain grid integrates, the sampler's medians, std and 95 % intervals agree with
the grid's; and the schema's cross-checks evaluated in bulk agree with the config's own
validation point by point. The coverage test with the twin itself (five parameters, the
truth inside every stated interval) is ``test_calibrate_coverage.py``.
"""

import math
from collections.abc import Mapping, Sequence

import numpy as np
import pytest

from services.tools.calibrate.posterior import sample_posterior
from services.tools.calibrate.space import ParameterSpace, cross_checks_hold
from services.tools.calibrate.surrogate import Box
from services.tools.replay.day import open_day
from tests.services.tools.test_calibrate_synthetic import DEMO_DAY

NAMES = ("transport.k_consume_mg_per_j", "transport.s_wheel")


def _grid_posterior(
    x: np.ndarray, measured: np.ndarray, sigma: float, low: np.ndarray, high: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The toy's posterior of ``z`` on a fine grid (uniform prior in the box, normal errors)."""
    a = np.linspace(low[0], high[0], 1201)
    b = np.linspace(low[1], high[1], 1201)
    za, zb = np.meshgrid(a, b, indexing="ij")
    logp = np.zeros_like(za)
    for xi, yi in zip(x, measured, strict=True):  # the toy's prediction, written out again
        f = (yi - (np.exp(za) * xi + 3.0 * (zb + za**2) * (1.0 - xi))) / sigma
        logp -= 0.5 * f * f
    p = np.exp(logp - logp.max())
    return a, b, p / p.sum()


def _quantiles(grid: np.ndarray, weights: np.ndarray, qs: Sequence[float]) -> list[float]:
    cdf = np.cumsum(weights)
    return [float(np.interp(q, cdf, grid)) for q in qs]


def test_the_sampler_matches_a_grid_on_a_curved_valley() -> None:
    config = open_day(DEMO_DAY).config()
    space = ParameterSpace.of(config, NAMES)
    x = np.linspace(0.05, 0.95, 30)
    sigma = 0.05

    def predict(z: np.ndarray) -> np.ndarray:
        return np.asarray(np.exp(z[0]) * x + 3.0 * (z[1] + z[0] ** 2) * (1.0 - x), dtype=float)

    rng = np.random.default_rng(4)
    truth = np.array([0.1, -0.05])
    measured = predict(truth) + rng.normal(0.0, sigma, len(x))
    runs = []

    def evaluate(batch: Sequence[Mapping[str, float]]) -> list[np.ndarray]:
        runs.append(len(batch))
        return [predict(np.log(np.array([v[n] for n in NAMES]) / np.array(space.start)))
                for v in batch]

    # a start near the optimum and a Laplace std far too small: the sampler must widen its box
    z_opt = truth.copy()
    posterior = sample_posterior(
        space, measured, np.full(len(x), sigma), evaluate, z_opt, (0.02, 0.02), loss="linear",
        s2=1.0, max_runs=300,
    )
    assert posterior.validated
    assert sum(runs) == posterior.model_runs <= 300
    a, b, p = _grid_posterior(x, measured, sigma, posterior.box_low, posterior.box_high)
    for j, (grid, marginal) in enumerate(((a, p.sum(axis=1)), (b, p.sum(axis=0)))):
        low, median, high = _quantiles(grid, marginal, [0.025, 0.5, 0.975])
        mean = float(np.sum(grid * marginal))
        std = math.sqrt(float(np.sum((grid - mean) ** 2 * marginal)))
        sample = posterior.samples_z[:, j]
        got = np.quantile(sample, [0.025, 0.5, 0.975])
        # Monte Carlo error of a few thousand correlated samples: a tenth of a std at the
        # median, more in the tails (measured: 0.03 and 0.05-0.2 std)
        assert abs(got[1] - median) < 0.1 * std, (j, got, median, std)
        assert abs(got[0] - low) < 0.3 * std and abs(got[2] - high) < 0.3 * std, (j, got, low, high)
        assert abs(float(np.std(sample)) - std) < 0.1 * std
        # the reported marginal: median and central 95 % interval, in the parameter's unit
        marginal_out = posterior.marginals[NAMES[j]]
        start = space.start[j]
        for reported, expected in ((marginal_out.low, low), (marginal_out.median, median),
                                   (marginal_out.high, high)):
            assert abs(math.log(reported / start) - expected) < 0.3 * std, (j, reported, expected)
    # the valley is curved and correlated: the sample says so
    za, zb = np.meshgrid(a, b, indexing="ij")
    mean_a, mean_b = float(np.sum(za * p)), float(np.sum(zb * p))
    cov = float(np.sum((za - mean_a) * (zb - mean_b) * p))
    corr = cov / math.sqrt(float(np.sum((za - mean_a) ** 2 * p)) * float(np.sum((zb - mean_b) ** 2 * p)))
    assert abs(posterior.correlation[0][1] - corr) < 0.05
    assert abs(corr) > 0.5


def test_the_bulk_cross_checks_agree_with_the_schema() -> None:
    config = open_day(DEMO_DAY).config()
    names = ("transport.mu_dry", "transport.mu_lub", "top_of_rail.mu_fm", "top_of_rail.mu_dry")
    space = ParameterSpace.of(config, names)
    z = np.random.default_rng(2).uniform(-1.5, 1.5, size=(300, len(names)))
    bulk = cross_checks_hold(space, z)
    one_by_one = np.array([space.check(space.values(row)) is None for row in z])
    # rows the schema refuses for a bound (not a cross-check) are out of the prior anyway
    z_low, z_high = space.z_bounds()
    inside = np.all((z >= z_low) & (z <= z_high), axis=1)
    assert np.array_equal(bulk[inside], one_by_one[inside])
    assert 0 < int(np.sum(~bulk[inside])) < int(np.sum(inside))  # both outcomes occur


def test_a_crowded_edge_widens_and_the_prior_caps_it() -> None:
    box = Box.around(np.zeros(2), (0.01, None), np.array([-5.0, -5.0]), np.array([5.0, 0.2]))
    assert box.half_width[0] == pytest.approx(0.12)  # START_HALF_WIDTH std
    assert box.high[1] == pytest.approx(0.2)  # the prior's bound (a factor e^0.2 above)
    draws = np.column_stack([np.full(100, 0.119), np.full(100, 0.19)])
    assert box.crowded(draws) == [0]  # the second edge is the prior's: not widened
    box.widen([0])
    assert box.half_width[0] == pytest.approx(0.24)
    assert box.crowded(draws) == []


def test_a_posterior_whose_best_draw_misfits_is_not_validated() -> None:
    """Readings the model cannot match (a bias of 6 sigma on every one): the surrogate may be
    exact, but a sample none of whose draws fits is not called validated."""
    config = open_day(DEMO_DAY).config()
    space = ParameterSpace.of(config, NAMES)
    x = np.linspace(0.05, 0.95, 30)
    sigma = 0.05

    def predict(z: np.ndarray) -> np.ndarray:
        return np.asarray(np.exp(z[0]) * x + 3.0 * z[1] * (1.0 - x) * x, dtype=float)

    measured = predict(np.zeros(2)) + 6.0 * sigma * np.where(x > 0.5, 1.0, -1.0)

    def evaluate(batch: Sequence[Mapping[str, float]]) -> list[np.ndarray]:
        return [predict(np.log(np.array([v[n] for n in NAMES]) / np.array(space.start)))
                for v in batch]

    posterior = sample_posterior(
        space, measured, np.full(len(x), sigma), evaluate, np.zeros(2), (0.02, 0.02),
        loss="linear", s2=1.0, max_runs=60,
    )
    assert posterior.best_rms_normalised > 3.0
    assert not posterior.validated
    assert posterior.model_runs <= 60
