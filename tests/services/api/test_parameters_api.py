"""``GET /v1/lines/{line}/parameters``: the assimilation's parameter estimate (issue 13 item 4).

Expected values: the handler's own ``parameter_report`` (the members' normals), after two
readings that moved them; a line without an ensemble answers 404 saying how to turn it on.
"""

import json
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.api import ApiSettings, MemorySource, create_app
from services.core.handler import TwinHandler
from services.core.parameter_report import parameter_report
from tests.services.api.test_api_spread import handler


def read(h: TwinHandler, track: str, rail: str, n: int) -> None:
    ensemble = h.model.ensemble
    assert ensemble is not None
    spread = np.ptp(ensemble.rail_mg[(track, rail)], axis=0)
    body = {
        "kind": "friction", "event_id": f"api-{n}", "time_ns": h.watermark_ns + 1, "track": track,
        "rail": rail, "chainage_m": (int(np.argmax(spread)) + 0.5) * h.model.line.dx_m,
        "interface": "gauge_face", "mu": 0.4, "sigma": 0.02, "instrument": "hand_tribometer",
    }
    assert h.handle_raw("measurement", json.dumps(body).encode()).accepted


@pytest.fixture(scope="module")
def handlers() -> dict[str, TwinHandler]:
    learning = handler(8)
    read(learning, "T1", "right", 1)
    read(learning, "T2", "left", 2)
    return {"demo": learning, "plain": handler(0)}


@pytest.fixture
def client(handlers: dict[str, TwinHandler]) -> Iterator[TestClient]:
    with TestClient(create_app(MemorySource(handlers), ApiSettings())) as test_client:
        yield test_client


def test_the_estimate_is_the_members(client: TestClient, handlers: dict[str, TwinHandler]) -> None:
    answer = client.get("/v1/lines/demo/parameters")
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body == parameter_report(handlers["demo"].model)
    ensemble = handlers["demo"].model.ensemble
    assert ensemble is not None and not np.array_equal(ensemble.track_normals["T1"], ensemble.normals)
    k = body["line"]["k_consume_mg_per_j"]
    assert k["low"] < k["value"] < k["high"] and k["std"] > 0 and k["prior"] == 0.003
    assert body["fragment"] == {"parameters": {"transport": {
        name: figures["value"] for name, figures in body["line"].items()
    }}}


def test_without_an_ensemble_or_a_line_it_is_404(client: TestClient) -> None:
    plain = client.get("/v1/lines/plain/parameters")
    assert plain.status_code == 404 and "--ensemble-members" in plain.text
    assert client.get("/v1/lines/nowhere/parameters").status_code == 404
