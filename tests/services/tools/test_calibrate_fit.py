"""The fit and its uncertainty against closed forms, on a model with no twin in it.

The "model" predicts ``mu_i = a x_i + b`` from two positive parameters (named after two real
ones so the schema's bounds apply); its least-squares solution and covariance are plain
linear algebra, computed here with numpy independently of the calibration's code.
"""

import math

import numpy as np
import pytest

from schemas.line import LineConfig
from services.tools.calibrate.fit import CalibrationError, fit, loss_terms, robust_scale
from services.tools.calibrate.space import (
    FITTABLE,
    ParameterError,
    ParameterSpace,
    config_value,
    parse_names,
    with_values,
)
from services.tools.replay.day import open_day
from tests.services.tools.test_calibrate_synthetic import DEMO_DAY

A, B = "transport.mu_dry", "transport.c_per_mg"  # two positive parameters, a and b


@pytest.fixture(scope="module")
def config() -> LineConfig:
    return open_day(DEMO_DAY).config()


def _linear(x: np.ndarray, names: tuple[str, ...] = (A, B)):  # type: ignore[no-untyped-def]
    def evaluate(batch):  # type: ignore[no-untyped-def]
        return [values[names[0]] * x + values[names[1]] for values in batch]
    return evaluate


def test_linear_loss_gives_the_least_squares_solution_and_its_covariance(config: LineConfig) -> None:
    rng = np.random.default_rng(7)
    x = np.linspace(0.0, 2.0, 40)
    sigma = np.full_like(x, 0.02)
    measured = 0.3 * x + 0.6 + rng.normal(0.0, 0.02, x.size)
    start = with_values(config, {A: 0.45, B: 0.5})
    result = fit(ParameterSpace.of(start, (A, B)), measured, sigma, _linear(x), loss="linear")
    # by hand: weighted linear least squares, cov = s^2 (X^T X)^-1 on the normalised system
    design = np.column_stack([x, np.ones_like(x)]) / sigma[:, None]
    theta, *_ = np.linalg.lstsq(design, measured / sigma, rcond=None)
    f = measured / sigma - design @ theta
    s2 = float(f @ f) / (x.size - 2)
    cov = s2 * np.linalg.inv(design.T @ design)
    a, b = result.estimates[A], result.estimates[B]
    assert a.value == pytest.approx(theta[0], rel=1e-6)
    assert b.value == pytest.approx(theta[1], rel=1e-6)
    assert result.s2 == pytest.approx(s2, rel=1e-5)
    # log scale: std = value * std_z is the delta method's std of the value itself
    assert a.std == pytest.approx(math.sqrt(cov[0, 0]), rel=1e-4)
    assert b.std == pytest.approx(math.sqrt(cov[1, 1]), rel=1e-4)
    z_std = a.std / a.value
    assert a.low == pytest.approx(a.value * math.exp(-1.959963984540054 * z_std), rel=1e-9)
    assert a.high == pytest.approx(a.value * math.exp(1.959963984540054 * z_std), rel=1e-9)
    assert not result.ill_conditioned and a.identifiable and b.identifiable
    assert result.predicted_before.tolist() == (0.45 * x + 0.5).tolist()


def test_a_robust_loss_keeps_an_outlier_from_pulling_the_fit(config: LineConfig) -> None:
    rng = np.random.default_rng(11)
    x = np.linspace(0.0, 2.0, 30)
    sigma = np.full_like(x, 0.02)
    measured = 0.3 * x + 0.6 + rng.normal(0.0, 0.02, x.size)
    space = ParameterSpace.of(with_values(config, {A: 0.45, B: 0.5}), (A, B))
    clean = fit(space, measured, sigma, _linear(x), loss="linear").estimates[B].value
    measured[5] += 0.5  # 25 sigma off: a misread tribometer
    robust = fit(space, measured, sigma, _linear(x), loss="soft_l1")
    plain = fit(space, measured, sigma, _linear(x), loss="linear")
    assert abs(robust.estimates[B].value - clean) < abs(plain.estimates[B].value - clean) / 3
    assert abs(robust.estimates[B].value - clean) <= (robust.estimates[B].std or 0.0)
    assert robust.s2 < plain.s2 / 5  # the outlier does not inflate the robust scale


def test_huber_scale_is_the_reduced_chi_square_for_the_linear_loss() -> None:
    f = np.array([0.5, -1.0, 2.0, 0.1, -0.3])
    assert robust_scale("linear", f, 2) == pytest.approx(float(f @ f) / 3, rel=1e-15)
    # soft_l1 by hand: psi = f / sqrt(1 + f^2), psi' = (1 + f^2)^-1.5
    psi = f / np.sqrt(1 + f * f)
    dpsi = (1 + f * f) ** -1.5
    k = 1 + (2 / 5) * np.var(dpsi) / np.mean(dpsi) ** 2
    assert robust_scale("soft_l1", f, 2) == pytest.approx(
        k * k * float(psi @ psi) / 3 / np.mean(dpsi) ** 2, rel=1e-12
    )
    rho, _, _ = loss_terms("huber", np.array([0.5, 3.0]))
    assert rho.tolist() == [0.25, 2 * 3.0 - 1]


def test_a_parameter_the_readings_do_not_see_is_marked_not_identifiable(config: LineConfig) -> None:
    x = np.linspace(0.0, 2.0, 20)
    measured = 0.3 * x + 0.6
    names = (A, B, "transport.s_wheel")
    space = ParameterSpace.of(with_values(config, {A: 0.45, B: 0.5}), names)
    result = fit(space, measured + 0.001 * np.sin(x * 7), np.full_like(x, 0.02), _linear(x, names))
    blind = result.estimates["transport.s_wheel"]
    assert result.ill_conditioned and not blind.identifiable
    assert blind.std is None and blind.low is None and blind.high is None
    assert result.estimates[A].identifiable and result.estimates[A].std is not None


def test_more_parameters_than_readings_is_refused(config: LineConfig) -> None:
    space = ParameterSpace.of(config, (A, B))
    with pytest.raises(CalibrationError, match="2 readings cannot determine 2 parameters"):
        fit(space, np.array([0.3, 0.4]), np.array([0.1, 0.1]), _linear(np.array([0.0, 1.0])))


def test_parameter_names_default_per_interface_and_unknown_ones_are_refused() -> None:
    assert parse_names(None, {"gauge_face"}) == tuple(n for n in FITTABLE if n.startswith("transport."))
    assert parse_names("", {"top_of_rail", "gauge_face"}) == tuple(FITTABLE)
    assert parse_names("transport.s_wheel, top_of_rail.mu_fm", set()) == (
        "transport.s_wheel", "top_of_rail.mu_fm"
    )
    with pytest.raises(ParameterError, match=r"unknown parameter 'transport.k'.*k_consume_mg_per_j"):
        parse_names("transport.k", {"gauge_face"})
    with pytest.raises(ParameterError, match="named twice"):
        parse_names("transport.s_wheel,transport.s_wheel", set())


def test_the_scaled_space_keeps_the_schema_bounds(config: LineConfig) -> None:
    space = ParameterSpace.of(config, ("transport.s_wheel", "transport.k_consume_mg_per_j"))
    low, high = space.z_bounds()  # z = ln(value / start)
    assert space.values(high)["transport.s_wheel"] < 1.0  # s_wheel < 1 (lt): strictly inside
    assert high[0] == pytest.approx(math.log(1.0 / 0.75), abs=1e-8)
    assert low[1] == -math.inf  # k_consume in [0, 1]: the log of 0 is -inf
    assert high[1] == pytest.approx(math.log(1.0 / 0.003), rel=1e-15)
    assert space.z_start().tolist() == [0.0, 0.0]
    assert space.values(space.z_start()) == pytest.approx(
        {n: config_value(config, n) for n in space.names}, rel=1e-15
    )
    with pytest.raises(ParameterError, match="outside the range a fit can take"):
        ParameterSpace.of(with_values(config, {"transport.k_consume_mg_per_j": 0.0}),
                          ("transport.k_consume_mg_per_j",))
    with pytest.raises(ParameterError, match="mu_lub .* must be below mu_dry"):
        with_values(config, {"transport.mu_lub": 0.5})


def test_residual_figures_are_measured_minus_predicted_by_group() -> None:
    from schemas.measurements import FrictionReading
    from services.tools.calibrate.stats import residual_stats

    def reading(k: int, track: str, interface: str, mu: float, sigma: float) -> FrictionReading:
        return FrictionReading(kind="friction", event_id=f"r{k}", time_ns=k, track=track,
                               rail="right", chainage_m=700.0, interface=interface,  # type: ignore[arg-type]
                               mu=mu, sigma=sigma, instrument="hand_tribometer")

    readings = [reading(0, "T1", "gauge_face", 0.20, 0.02), reading(1, "T1", "gauge_face", 0.30, 0.05),
                reading(2, "T2", "top_of_rail", 0.40, 0.04)]
    stats = residual_stats(readings, ["C4", "C4", "tangent"], np.array([0.15, 0.35, 0.40]))
    # by hand: residuals 0.05, -0.05, 0; normalised 2.5, -1, 0
    assert stats["count"] == 3
    assert stats["bias"] == pytest.approx(0.0, abs=1e-15)
    assert stats["rms"] == pytest.approx(math.sqrt((0.05**2 * 2) / 3))
    assert stats["rms_normalised"] == pytest.approx(math.sqrt((2.5**2 + 1.0) / 3))
    assert stats["per_curve"]["T1/C4"]["bias"] == pytest.approx(0.0, abs=1e-15)
    assert stats["per_curve"]["T2/tangent"] == {"count": 1, "bias": 0.0, "rms": 0.0,
                                                "rms_normalised": 0.0}
    assert stats["per_interface"]["gauge_face"]["rms"] == pytest.approx(0.05)
    one = residual_stats(readings[:1], ["C4"], np.array([0.15]))
    assert one["bias"] == pytest.approx(0.05)  # measured above predicted: positive


def test_a_step_across_mu_lub_below_mu_dry_is_refused_and_the_fit_goes_on(config: LineConfig) -> None:
    # the unconstrained optimum has mu_lub (intercept 0.3) above mu_dry (slope 0.1): refused
    x = np.linspace(0.0, 1.0, 20)
    names = ("transport.mu_dry", "transport.mu_lub")
    space = ParameterSpace.of(config, names)
    result = fit(space, 0.1 * x + 0.3, np.full_like(x, 0.02), _linear(x, names), loss="linear")
    assert result.refused > 0
    values = {n: e.value for n, e in result.estimates.items()}
    assert space.check(values) is None and values["transport.mu_lub"] < values["transport.mu_dry"]
    assert result.cost_after < result.cost_before


def test_a_fit_with_no_residual_scale_reports_no_interval_instead_of_failing(
    config: LineConfig,
) -> None:
    from services.tools.calibrate.fit import _estimates

    # huber: every reading more than one sigma off has psi' = 0, so s^2 is unbounded
    assert robust_scale("huber", np.array([2.0, -3.0, 5.0]), 1) == math.inf
    space = ParameterSpace.of(config, (A, B))
    estimates, _, _ = _estimates(space, np.zeros(2), np.eye(2), math.inf)
    assert all(not e.identifiable and e.std is None for e in estimates.values())
    huge, _, _ = _estimates(space, np.zeros(2), np.eye(2) * 1e-300, 1.0)  # std_z ~ 1e150
    assert all(e.high is not None and e.high <= 1.0e3 for e in huge.values())  # clipped, no overflow
