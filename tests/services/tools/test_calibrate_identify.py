"""Identifiability (issue 13 item 5): ``lubtwin calibrate`` recovers known parameters.

Fifty synthetic tribometer readings on the lubricated curves of the bundled day, taken from a
twin run with k_consume x 1.5 and s_wheel x 0.8 (``synthetic_campaign``: its own replay path,
seeded noise of one sigma), are fitted from the defaults; the fit lands within two of its
stated standard deviations of the truth and the residuals fall to the noise. The same run
with one worker writes the same ``calibration.json``, byte for byte.
"""

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from schemas.line import LineConfig
from services.cli.main import main
from tests.services.tools.test_calibrate_synthetic import DEMO_DAY, Campaign, synthetic_campaign

TRUTH = {"transport.k_consume_mg_per_j": 0.003 * 1.5, "transport.s_wheel": 0.75 * 0.8}
TIMES = [(5, 10), (5, 30), (5, 50), (6, 10), (6, 30)]
SIGMA = 0.01


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Campaign:
    return synthetic_campaign(tmp_path_factory.mktemp("campaign"), TRUTH, TIMES, 10, SIGMA, seed=1)


def _run(campaign: Campaign, out: Path, jobs: int) -> dict[str, Any]:
    code = main([
        "calibrate", str(DEMO_DAY), "--measurements", str(campaign.csv_path), "--out", str(out),
        "--config", str(campaign.config_path), "--params", ",".join(TRUTH), "--jobs", str(jobs),
    ])
    assert code == 0
    document: dict[str, Any] = json.loads((out / "calibration.json").read_text(encoding="utf-8"))
    return document


def test_calibrate_recovers_known_parameters_within_their_uncertainty(
    campaign: Campaign, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    document = _run(campaign, tmp_path / "two", jobs=2)
    assert set(document) == {"parameters", "residuals", "meta"}
    for name, truth in TRUTH.items():
        entry = document["parameters"][name]
        assert set(entry) == {"value", "std", "low", "high"}
        assert abs(entry["value"] - truth) <= 2 * entry["std"], (name, entry, truth)
        assert entry["low"] < entry["value"] < entry["high"]
        assert entry["std"] < 0.25 * truth  # the readings say something
    assert document["meta"]["identifiable"] == {name: True for name in TRUTH}
    assert not document["meta"]["ill_conditioned"]
    before, after = document["residuals"]["before"], document["residuals"]["after"]
    assert before["count"] == after["count"] == 50
    assert after["rms"] < before["rms"] / 5
    assert after["rms_normalised"] < 1.5  # down to the noise (one sigma)
    assert sum(c["count"] for c in after["per_curve"].values()) == 50
    assert set(after["per_interface"]) == {"gauge_face"}
    report = capsys.readouterr().out
    assert "transport.s_wheel" in report and "residuals after" in report

    # the fragment pastes into the line config: merged, it validates and holds the fit
    fragment = yaml.safe_load((tmp_path / "two" / "parameters.yaml").read_text(encoding="utf-8"))
    data = campaign.config.model_dump(mode="json")
    for group, fields in fragment["parameters"].items():
        data["parameters"][group].update(fields)
    merged = LineConfig.model_validate(data)
    for name, entry in document["parameters"].items():
        group, field = name.split(".")
        assert getattr(getattr(merged.parameters, group), field) == entry["value"]
    assert (tmp_path / "two" / "measured_vs_predicted.png").stat().st_size > 10_000

    # one worker or two: the same fit, byte for byte
    _run(campaign, tmp_path / "one", jobs=1)
    assert (tmp_path / "one" / "calibration.json").read_bytes() == (
        tmp_path / "two" / "calibration.json"
    ).read_bytes()
