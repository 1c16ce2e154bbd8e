"""Honest uncertainty with five parameters: the truth lies inside every stated interval.

The campaign of ``test_calibrate_identify.py`` (50 readings at 05:10-06:30 on the lubricators'
walks of the bundled day, a twin run with k_consume x 1.5 and s_wheel x 0.8, sigma 0.01) is
fitted with all five gauge-face parameters. Their least-squares optimum lies elsewhere on the
curved valley k_consume - s_wheel - c_per_mg, and the Jacobian's std there exclude the truth
(docs/model.md §9); the sampled posterior's 95 % credible intervals hold it, every one.
"""

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.cli.main import main
from services.tools.calibrate.posterior import log_likelihood
from services.tools.calibrate.problem import Problem, ProblemSpec
from services.tools.calibrate.readings import read_readings
from tests.services.tools.test_calibrate_identify import SIGMA, TIMES, TRUTH
from tests.services.tools.test_calibrate_synthetic import DEMO_DAY, Campaign, synthetic_campaign
from twin.line_model import LineModel

FIVE = ("transport.k_consume_mg_per_j", "transport.s_wheel", "transport.mu_dry",
        "transport.mu_lub", "transport.c_per_mg")


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Campaign, dict[str, Any], Path]:
    work = tmp_path_factory.mktemp("coverage")
    campaign = synthetic_campaign(work, TRUTH, TIMES, 10, SIGMA, seed=1)
    out = work / "out"
    code = main([
        "calibrate", str(DEMO_DAY), "--measurements", str(campaign.csv_path), "--out", str(out),
        "--config", str(campaign.config_path), "--jobs", "2",
    ])
    assert code == 0
    return campaign, json.loads((out / "calibration.json").read_text(encoding="utf-8")), out


def _truth(campaign: Campaign, name: str) -> float:
    if name in TRUTH:
        return TRUTH[name]
    group, field = name.split(".")
    return float(getattr(getattr(campaign.config.parameters, group), field))


def test_every_credible_interval_holds_the_truth(
    fitted: tuple[Campaign, dict[str, Any], Path],
) -> None:
    campaign, document, out = fitted
    assert tuple(document["parameters"]) == FIVE  # the default set of gauge-face readings
    meta = document["meta"]
    assert meta["reported"] == "posterior"
    assert meta["posterior"]["validated"]
    for name in FIVE:
        entry, truth = document["parameters"][name], _truth(campaign, name)
        assert entry["low"] <= truth <= entry["high"], (name, entry, truth)
        assert entry["low"] < entry["value"] < entry["high"]
        assert entry["std"] > 0.0
    # the least-squares optimum's Jacobian interval of k_consume does not hold the truth: the
    # fault the posterior mends (were it reported, the check above would fail)
    k = meta["least_squares"]["transport.k_consume_mg_per_j"]
    assert not k["low"] <= TRUTH["transport.k_consume_mg_per_j"] <= k["high"]
    runs = meta["posterior"]["model_runs"]
    assert 0 < runs <= (8 + 4 * 6) * 5  # bounded (posterior.default_max_runs)


def test_the_correlations_and_the_corner_plot(
    fitted: tuple[Campaign, dict[str, Any], Path],
) -> None:
    _, document, out = fitted
    posterior = document["meta"]["posterior"]
    assert posterior["names"] == list(FIVE)
    matrix = np.array(posterior["correlation"])
    assert matrix.shape == (5, 5)
    assert np.allclose(matrix, matrix.T) and np.allclose(np.diag(matrix), 1.0)
    assert np.all(np.abs(matrix) <= 1.0 + 1e-9)
    assert (out / "posterior.png").stat().st_size > 20_000
    assert "credible" in posterior["interval"]


def test_the_truth_lies_in_the_joint_credible_region(
    fitted: tuple[Campaign, dict[str, Any], Path],
) -> None:
    """The truth's likelihood, from a model run of its own, is above that of the least
    likely 5 % of the posterior's draws: it lies in the 95 % highest-posterior region (the
    prior is flat there), one check for all five parameters together."""
    campaign, document, out = fitted
    samples = np.load(out / "posterior_samples.npz")
    assert list(samples["names"]) == list(FIVE)
    assert samples["values"].shape == (document["meta"]["posterior"]["samples"], 5)
    readings = read_readings(campaign.csv_path, LineModel(campaign.config)).friction
    problem = Problem(ProblemSpec((DEMO_DAY,), campaign.config, tuple(readings)))
    truth = {name: _truth(campaign, name) for name in FIVE}
    measured = np.array([r.mu for r in readings])
    sigma = np.array([r.sigma for r in readings])
    f = (measured - problem.predict(truth)) / sigma
    at_truth = float(log_likelihood(f, "soft_l1", float(samples["temperature"]))[0])
    assert at_truth >= float(np.quantile(samples["log_likelihood"], 0.05))
