"""The state API's spread of adhesion mu (``adhesion_mu_p10|p50|p90``, JSON fields, binary).

Expected values: numpy's quantiles of the handler's own members' top-of-rail mu, each member's
law on its product computed here (``twin.friction.tor_mu_field``), rounded as the JSON answer
rounds, and the float32 bytes of the binary answer.
"""

from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.api import ApiSettings, MemorySource, create_app
from services.core.handler import TwinHandler
from tests.services.api.test_api_spread import handler
from twin.friction import tor_mu_field


@pytest.fixture(scope="module")
def handlers() -> dict[str, TwinHandler]:
    return {"demo": handler(8)}


@pytest.fixture
def client(handlers: dict[str, TwinHandler]) -> Iterator[TestClient]:
    with TestClient(create_app(MemorySource(handlers), ApiSettings())) as test_client:
        yield test_client


def by_hand(h: TwinHandler, track: str, rail: str) -> np.ndarray:
    ensemble = h.model.ensemble
    assert ensemble is not None and ensemble.tor is not None
    states = ensemble.tor_mg[(track, rail)]
    mu = np.stack([tor_mu_field(states[m] / h.model.line.dx_m, member.law)
                   for m, member in enumerate(ensemble.tor.members)])
    return np.quantile(mu, (0.1, 0.5, 0.9), axis=0)


def test_json_fields_carry_the_spread_of_adhesion(
    client: TestClient, handlers: dict[str, TwinHandler]
) -> None:
    h = handlers["demo"]
    assert h.model.total_tor_mg() > 0.0, "the unit should have put product on curve 4"
    spread = by_hand(h, "T1", "right")
    body = client.get("/v1/lines/demo/state/fields/T1/right?start_m=600&end_m=1100").json()
    dx = h.model.line.dx_m
    lo, hi = int(600 / dx), int(1100 / dx)
    for k, name in enumerate(("adhesion_mu_p10", "adhesion_mu_p50", "adhesion_mu_p90")):
        assert body[name] == np.round(spread[k, lo:hi], 6).tolist()
    assert body["adhesion_mu_p10"] != body["mu_p10"]  # not the gauge face's
    assert body["adhesion_mu"] == np.round(h.model.adhesion_field("T1", "right")[lo:hi], 6).tolist()
    only = client.get("/v1/lines/demo/state/fields/T1/right?quantity=adhesion_mu_p90").json()
    assert only["mu"] is None and only["adhesion_mu_p10"] is None and only["mu_p90"] is None
    assert only["adhesion_mu_p90"] == np.round(spread[2], 6).tolist()
    assert only["contact_spans"] == [[0, only["count"]]]  # the tread's: the whole range


def test_binary_percentile_of_adhesion(client: TestClient, handlers: dict[str, TwinHandler]) -> None:
    answer = client.get("/v1/lines/demo/state/fields/T1/left?quantity=adhesion_mu_p10&format=binary")
    assert answer.status_code == 200
    assert answer.content == by_hand(handlers["demo"], "T1", "left")[0].astype("<f4").tobytes()


def test_no_members_top_of_rail_no_spread_of_adhesion() -> None:
    h = handler(8)
    assert h.model.ensemble is not None
    h.model.ensemble.tor = None  # as a line with parameters.ensemble.tor_members false runs
    with TestClient(create_app(MemorySource({"demo": h}), ApiSettings())) as test_client:
        body = test_client.get("/v1/lines/demo/state/fields/T1/right").json()
        assert body["adhesion_mu_p10"] is None and body["mu_p10"] is not None
        refused = test_client.get(
            "/v1/lines/demo/state/fields/T1/right?quantity=adhesion_mu_p50&format=binary")
        assert refused.status_code == 422
        assert "no members' top of rail" in refused.json()["error"]["message"]
