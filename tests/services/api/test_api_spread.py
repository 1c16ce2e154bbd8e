"""The state API's ensemble spread of mu (``quantity=mu_p10|mu_p50|mu_p90``, JSON fields).

Expected values: the handler's own members' percentiles (``Ensemble.spread``), rounded as the
JSON answer rounds, and the float32 bytes of the binary answer.
"""

import datetime as dt
from collections.abc import Iterator
from functools import cache

import numpy as np
import pytest
from fastapi.testclient import TestClient

from schemas.loading import load_line
from services.api import ApiSettings, MemorySource, create_app
from services.core.handler import TwinHandler
from services.core.inputs import dispense_event, passage_event
from twin.controllers import controller_dispenses
from twin.ensemble import with_members
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day


@cache
def line(members: int) -> LineModel:
    return LineModel(with_members(load_line("demo"), members))


def handler(members: int) -> TwinHandler:
    h = TwinHandler(TwinModel(line(members)))
    for passage in passages_for_day(line(members), dt.date(2026, 12, 14))[:16]:
        for dispense in controller_dispenses(h.model, passage):
            h.handle(dispense_event(dispense))
        h.handle(passage_event(passage))
    return h


@pytest.fixture(scope="module")
def handlers() -> dict[str, TwinHandler]:
    return {"demo": handler(8)}


@pytest.fixture
def client(handlers: dict[str, TwinHandler]) -> Iterator[TestClient]:
    with TestClient(create_app(MemorySource(handlers), ApiSettings())) as test_client:
        yield test_client


def test_json_fields_carry_the_spread(client: TestClient, handlers: dict[str, TwinHandler]) -> None:
    model = handlers["demo"].model
    assert model.ensemble is not None
    spread = model.ensemble.spread("T1", "right", model.wet("T1"))
    body = client.get("/v1/lines/demo/state/fields/T1/right?start_m=600&end_m=1100").json()
    dx = model.line.dx_m
    lo, hi = int(600 / dx), int(1100 / dx)
    for k, name in enumerate(("mu_p10", "mu_p50", "mu_p90")):
        assert body[name] == np.round(spread[k, lo:hi], 6).tolist()
    assert body["mu"] == np.round(model.mu_field("T1", "right")[lo:hi], 6).tolist()
    only = client.get("/v1/lines/demo/state/fields/T1/right?quantity=mu_p90").json()
    assert only["mu"] is None and only["mu_p10"] is None
    assert only["mu_p90"] == np.round(spread[2], 6).tolist()


def test_binary_percentile(client: TestClient, handlers: dict[str, TwinHandler]) -> None:
    model = handlers["demo"].model
    assert model.ensemble is not None
    answer = client.get("/v1/lines/demo/state/fields/T2/left?quantity=mu_p10&format=binary")
    assert answer.status_code == 200
    assert answer.content == model.ensemble.spread("T2", "left", model.wet("T2"))[0].astype("<f4").tobytes()


def test_no_ensemble_no_spread() -> None:
    with TestClient(create_app(MemorySource({"demo": handler(0)}), ApiSettings())) as test_client:
        body = test_client.get("/v1/lines/demo/state/fields/T1/right").json()
        assert body["mu_p10"] is None and body["mu"] is not None
        refused = test_client.get("/v1/lines/demo/state/fields/T1/right?quantity=mu_p50&format=binary")
        assert refused.status_code == 422
        assert "runs no ensemble" in refused.json()["error"]["message"]
        json_refused = test_client.get("/v1/lines/demo/state/fields/T1/right?quantity=mu_p50")
        assert json_refused.status_code == 422
        bad = test_client.get("/v1/lines/demo/state/fields/T1/right?quantity=mu_p42")
        assert bad.status_code == 422
