"""A fit stuck on a plateau starts again from the best point of a design over the prior.

A toy with the all-day campaign's trouble (``services.tools.calibrate.restart``): its
predictions do not move at all while the first parameter is below a threshold (every walk
saturated), so the fit from the start values stops there with the readings 20 sigma off.
The restart's design finds the valley beyond, and the second fit lands on the truth.
"""

from collections.abc import Mapping, Sequence

import numpy as np

from services.tools.calibrate.fit import fit
from services.tools.calibrate.restart import POOR_FIT, normalised_rms, restart
from services.tools.calibrate.space import ParameterSpace
from services.tools.replay.day import open_day
from tests.services.tools.test_calibrate_synthetic import DEMO_DAY

NAMES = ("transport.k_consume_mg_per_j", "transport.s_wheel")


def test_a_fit_stuck_on_a_plateau_is_restarted_into_the_valley() -> None:
    space = ParameterSpace.of(open_day(DEMO_DAY).config(), NAMES)
    x = np.linspace(0.05, 0.95, 40)
    sigma = 0.02

    def predict(z: np.ndarray) -> np.ndarray:
        return np.asarray(x * max(0.0, z[0] - 0.8) ** 2 + 0.3 * z[1] * x * x, dtype=float)

    truth = np.array([1.5, 0.1])
    measured = predict(truth) + np.random.default_rng(7).normal(0.0, sigma, len(x))
    runs = [0]

    def evaluate(batch: Sequence[Mapping[str, float]]) -> list[np.ndarray]:
        runs[0] += len(batch)
        return [predict(np.log(np.array([v[n] for n in NAMES]) / np.array(space.start)))
                for v in batch]

    sigmas = np.full(len(x), sigma)
    first = fit(space, measured, sigmas, evaluate, loss="linear")
    assert normalised_rms(first, measured, sigmas) > POOR_FIT  # stuck: z0 never moved
    assert abs(float(first.z_opt[0])) < 0.8
    before = runs[0]
    result, restarted = restart(space, measured, sigmas, evaluate, first, loss="linear",
                                max_nfev=None)
    assert restarted is not None and restarted.kept
    assert restarted.design_runs == 16
    assert normalised_rms(result, measured, sigmas) < 1.5  # down to the noise
    for j, std_z in enumerate(result.std_z):  # within 3 of its (Jacobian) std of the truth
        assert std_z is not None and abs(float(result.z_opt[j]) - truth[j]) < 3.0 * std_z
    assert runs[0] - before >= 16

    # a fit that matched the readings is left alone: no design is run
    again, none = restart(space, measured, sigmas, evaluate, result, loss="linear", max_nfev=None)
    assert none is None and again is result
