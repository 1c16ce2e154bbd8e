"""The REST API through TestClient, on handlers held in memory (no bus)."""

import datetime as dt
import json
import re
import threading
from collections.abc import Iterator
from functools import cache
from typing import Any
from urllib.parse import urljoin, urlsplit

import httpx2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from schemas.api import ErrorBody, WhatIfResponse
from schemas.events import FieldMeta, ReportedSettings
from schemas.loading import load_line
from schemas.lubricator import PulseController
from services.api import ApiServer, ApiSettings, MemorySource, create_app
from services.api.routers.state import FIELD_HEADER
from services.api.service import TwinService
from services.core.handler import TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.core.state_codec import restore_handler
from tests.services.friction_eq1 import assert_eq1
from twin.controllers import controller_dispenses
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day

KEY = "api-key-Vq3xM9bT7kLw2ZpR8yN4cHs6JdF1aGe0uQ"


@cache
def demo_line() -> LineModel:
    return LineModel(load_line("demo"))


@cache
def snapshot(n: int = 30) -> bytes:
    handler = TwinHandler(TwinModel(demo_line()))
    for passage in passages_for_day(demo_line(), dt.date(2026, 12, 14))[:n]:
        for dispense in controller_dispenses(handler.model, passage):
            handler.handle(dispense_event(dispense))
        handler.handle(passage_event(passage))
    return handler.snapshot()


@pytest.fixture
def source() -> MemorySource:
    return MemorySource({"demo": restore_handler(demo_line(), snapshot())}, command_key=KEY)


@pytest.fixture
def client(source: MemorySource) -> Iterator[TestClient]:
    settings = ApiSettings(whatif_max_passages=200, max_body_bytes=100_000)
    with TestClient(create_app(source, settings)) as test_client:
        yield test_client


def error(response: httpx2.Response, status: int) -> ErrorBody:
    assert response.status_code == status, response.text
    body = ErrorBody.model_validate(response.json())
    assert body.error.status == status and body.error.message
    return body


def test_health_ready_version_and_docs(client: TestClient) -> None:
    assert client.get("/health").json() == {"status": "ok"}
    assert client.get("/ready").json()["ready"] is True
    version = client.get("/version").json()
    assert version["name"] == "lubtwin" and version["api_version"] == "v1"
    assert version["mode"] == "memory" and version["lines"] == ["demo"]
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/v1/lines/{line}/whatif", "/v1/lines/{line}/lubricators/{lubricator}",
            "/v1/lines/{line}/state/fields/{track}/{rail}", "/metrics", "/ready"} <= set(paths)


def test_not_ready_is_503_with_the_reason(source: MemorySource) -> None:
    class Warming(MemorySource):
        def readiness(self, line: str | None = None) -> str | None:
            return "warming up the JIT"

    warming = Warming(source.handlers, command_key=KEY)
    with TestClient(create_app(warming)) as test_client:
        ready = test_client.get("/ready")
        assert ready.status_code == 503 and ready.json()["reason"] == "warming up the JIT"
        body = error(test_client.get("/v1/lines/demo/state"), 503)
        assert body.error.code == "not_ready" and "warming up" in body.error.message
        assert test_client.get("/health").status_code == 200


def test_state_summaries_and_last_event(client: TestClient, source: MemorySource) -> None:
    handler = source.handlers["demo"]
    state = client.get("/v1/lines/demo/state").json()
    assert state["seq"] == handler.seq and state["last_event_id"] == handler.last_event_id
    assert set(state["tracks"]) == {"T1", "T2"} and "T1-C4-1" in state["lubricators"]
    assert state["counters"]["passages_applied"] == 30
    curves = client.get("/v1/lines/demo/state/curves", params={"track": "T1"}).json()
    assert [c["curve"] for c in curves][:4] == ["C1", "C2", "C3", "C4"]
    c4 = curves[3]
    assert c4["outer_rail"] == "right" and 0.127 <= c4["mu_min"] <= c4["mu_max"] <= 0.45
    # a flange greaser's zone (T1-C4-1 feeds the top of rail: no gauge-face zone, issue 12)
    zones = client.get("/v1/lines/demo/state/zones", params={"lubricator": "T1-C2-1"}).json()
    assert [z["lubricator"] for z in zones] == ["T1-C2-1"] and zones[0]["rail"] == "right"
    last = client.get("/v1/lines/demo/state/last-event").json()
    assert last == {"line": "demo", "seq": handler.seq, "event_time_ns": handler.watermark_ns,
                    "last_event_id": handler.last_event_id}
    line = client.get("/v1/lines/demo").json()
    assert [t["id"] for t in line["tracks"]] == ["T1", "T2"] and line["seq"] == handler.seq
    assert client.get("/v1/lines").json()[0]["id"] == "demo"
    assert error(client.get("/v1/lines/demo/state/curves", params={"track": "T9"}), 404)
    assert error(client.get("/v1/lines/nope/state"), 404).error.code == "not_found"


def test_fields_as_json_ranges_and_binary(client: TestClient, source: MemorySource) -> None:
    model = source.handlers["demo"].model
    mu, lub = model.mu_field("T1", "right"), model.rail_mg("T1", "right")
    whole = client.get("/v1/lines/demo/state/fields/T1/right").json()
    assert whole["count"] == 5600 and whole["first_chainage_m"] == 0.0
    np.testing.assert_allclose(whole["mu"], mu, atol=1e-6)
    np.testing.assert_allclose(whole["lubricant_mg"], lub, atol=1e-6)
    assert_eq1(whole["mu"], whole["lubricant_mg"], demo_line().params.transport)
    part = client.get("/v1/lines/demo/state/fields/T1/right",
                      params={"start_m": 690.5, "end_m": 1010, "quantity": "mu"}).json()
    assert part["first_chainage_m"] == 690.0 and part["count"] == 320
    assert part["lubricant_mg"] is None
    np.testing.assert_allclose(part["mu"], mu[690:1010], atol=1e-6)
    binary = client.get("/v1/lines/demo/state/fields/T1/right",
                        params={"quantity": "lubricant_mg", "format": "binary", "end_m": 2000})
    assert binary.headers["content-type"] == "application/octet-stream"
    meta = FieldMeta.model_validate_json(binary.headers[FIELD_HEADER])
    assert (meta.quantity, meta.count, meta.seq) == ("lubricant_mg", 2000, source.handlers["demo"].seq)
    np.testing.assert_array_equal(
        np.frombuffer(binary.content, dtype="<f4"), lub[:2000].astype(np.float32)
    )
    for params, loc in (
        ({"start_m": 6000}, ["query", "start_m"]),
        ({"start_m": 100, "end_m": 50}, ["query", "end_m"]),
        ({"start_m": -1}, ["query", "start_m"]),
        ({"quantity": "speed"}, ["query", "quantity"]),
    ):
        body = error(client.get("/v1/lines/demo/state/fields/T1/right", params=params), 422)
        assert body.error.fields[0].loc == loc, (params, body)
    assert error(client.get("/v1/lines/demo/state/fields/T1/middle"), 422).error.fields[0].loc == [
        "path", "rail"]
    assert error(client.get("/v1/lines/demo/state/fields/T7/left"), 404)


def test_lubricators_list_one_and_update_with_the_key(
    client: TestClient, source: MemorySource
) -> None:
    listed = client.get("/v1/lines/demo/lubricators").json()
    assert len(listed) == len(demo_line().lubricators)
    one = client.get("/v1/lines/demo/lubricators/T1-C4-1").json()
    assert one["controller"] == {"type": "pulses", "pulses": 2, "every_n_trains": 3,
                                 "pulse_volume_cm3": 1.4, "grease_density_g_cm3": 0.9}
    assert one["dose_g"] == pytest.approx(2.52) and one["health"]["trains"] > 0
    assert error(client.get("/v1/lines/demo/lubricators/L99"), 404)
    url = "/v1/lines/demo/lubricators/T1-C4-1"
    change = {"every_n_trains": 2, "pulses": 3}
    assert error(client.patch(url, json=change), 401).error.code == "unauthorized"
    assert error(client.patch(url, json=change, headers={"X-API-Key": "nope"}), 403)
    client.app.state.service.key_attempts.succeeded("testclient")  # not the back-off's test
    seq = source.handlers["demo"].seq
    done = client.patch(url, json={**change, "command_id": "c-1"}, headers={"X-API-Key": KEY})
    assert done.status_code == 200, done.text
    assert done.json()["seq"] == seq + 1 and done.json()["command_id"] == "c-1"
    # desired, pending: the model still runs the unit's reported settings
    assert done.json()["status"] == "desired"
    live = source.handlers["demo"].model.settings["T1-C4-1"].controller
    assert (live.every_n_trains, live.pulses) == (3, 2)  # type: ignore[union-attr]
    shown = done.json()["lubricator"]
    assert shown["controller"]["pulses"] == 2 and shown["settings"]["pending"] == 1
    assert shown["settings"]["desired"]["controller"]["pulses"] == 3
    assert shown["settings"]["desired"]["command_id"] == "c-1"
    assert shown["settings"]["unconfirmed"] is False
    again = client.patch(url, json={**change, "command_id": "c-1"}, headers={"X-API-Key": KEY})
    assert error(again, 409).error.code == "conflict"
    # a second change builds on the desired one, not on the reported one
    off = client.patch(url, json={"enabled": False, "command_id": "c-2"},
                       headers={"X-API-Key": KEY}).json()
    desired = off["lubricator"]["settings"]["desired"]
    assert desired["enabled"] is False and desired["controller"]["pulses"] == 3
    assert off["lubricator"]["enabled"] is True and off["lubricator"]["settings"]["pending"] == 2
    # the unit's report (the memory source has no bus: fed to the handler as the daemon would)
    handler = source.handlers["demo"]
    report = ReportedSettings(command_id="c-2", lubricator="T1-C4-1", enabled=False,
                              controller=PulseController(pulses=3, every_n_trains=2),
                              time_ns=handler.watermark_ns)
    assert handler.handle(report).accepted
    now = client.get(url).json()
    assert now["enabled"] is False and now["controller"]["pulses"] == 3
    assert now["health"]["status"] == "disabled"
    assert now["settings"]["pending"] == 0 and now["settings"]["desired"] is None
    assert now["settings"]["reported"]["command_id"] == "c-2"
    for body, loc in (
        ({}, ["body"]),
        ({"pulses": 0}, ["body", "pulses"]),
        ({"dose_g": "lots"}, ["body", "dose_g"]),
        ({"colour": "red"}, ["body", "colour"]),
        ({"enabled": True, "controller": {"type": "pulses", "pulses": 99}},
         ["body", "controller", "pulses", "pulses"]),
    ):
        got = error(client.patch(url, json=body, headers={"X-API-Key": KEY}), 422)
        assert got.error.fields[0].loc == loc, (body, got)
    wheels = client.patch("/v1/lines/demo/lubricators/T2-C4-1", json={
        "controller": {"type": "per_wheel", "dose_g": 1.0}, "pulses": 2,
    }, headers={"X-API-Key": KEY})
    assert error(wheels, 422).error.fields[0].loc == ["body", "pulses"]


def test_mutations_are_refused_without_a_configured_key(source: MemorySource) -> None:
    keyless = MemorySource(source.handlers)
    with TestClient(create_app(keyless)) as test_client:
        body = error(test_client.patch("/v1/lines/demo/lubricators/T1-C4-1",
                                       json={"enabled": False}, headers={"X-API-Key": ""}), 403)
        assert "no API key configured" in body.error.message


def test_whatif_answers_side_by_side_and_leaves_the_state(
    client: TestClient, source: MemorySource
) -> None:
    before = source.handlers["demo"].snapshot()
    ask = {"horizon": {"type": "trains", "trains": 20},
           "overrides": {"T1-C4-1": {"dose_g": 5.04, "every_n_trains": 2}}}  # 4 pulses
    got = client.post("/v1/lines/demo/whatif", json=ask)
    assert got.status_code == 200, got.text
    answer = WhatIfResponse.model_validate(got.json())
    assert answer.rerun_tracks == ["T1", "T2"]  # T2 shares its trains and answer.horizon.passages == 20
    c4 = next(c for c in answer.curves if c.track == "T1" and c.curve == "C4")
    # T1-C4-1 is a top-of-rail unit: its product is the top of rail's (issue 12)
    assert c4.scenario.tor_grease_g > c4.baseline.tor_grease_g > 0.0
    assert c4.scenario.grease_g == c4.baseline.grease_g == 0.0
    assert source.handlers["demo"].snapshot() == before
    again = WhatIfResponse.model_validate(client.post("/v1/lines/demo/whatif", json=ask).json())
    assert again.baseline_cached and again.curves == answer.curves
    metrics = client.get("/metrics").text
    assert 'lubtwin_whatif_requests_total{line="demo",outcome="cached"} 1' in metrics


def test_whatif_errors_name_the_field(client: TestClient) -> None:
    url = "/v1/lines/demo/whatif"
    cases: list[tuple[Any, int, list[str | int], str]] = [
        ({"horizon": {"type": "trains", "trains": 201}}, 422, ["body", "horizon", "trains"],
         "horizon_too_large"),
        ({"horizon": {"type": "hours", "hours": 48}}, 422, ["body", "horizon", "hours"],
         "horizon_too_large"),
        ({"horizon": {"type": "hours", "hours": 400}}, 422,
         ["body", "horizon", "hours", "hours"], "validation_error"),
        ({"horizon": {"type": "weeks", "weeks": 1}}, 422, ["body", "horizon"],
         "validation_error"),
        ({"horizon": {"type": "trains", "trains": 2}, "overrides": {"L9": {"pulses": 2}}}, 422,
         ["body", "overrides", "L9"], "invalid_whatif"),
        ({"horizon": {"type": "trains", "trains": 2}, "overrides": {"T1-C4-1": {}}}, 422,
         ["body", "overrides", "T1-C4-1"], "validation_error"),
        ({"horizon": {"type": "trains", "trains": 2}, "tracks": ["T9"]}, 422,
         ["body", "tracks", 0], "invalid_whatif"),
        ({"horizon": {"type": "passages", "passages": [
            {"track": "T1", "consist": "metro_3car", "exit_offset_s": 1, "mean_speed_m_s": 0.1}]}},
         422, ["body", "horizon", "passages", 0, "mean_speed_m_s"], "invalid_whatif"),
    ]
    for body, status, loc, code in cases:
        got = error(client.post(url, json=body), status)
        assert got.error.code == code, (body, got)
        assert got.error.fields[0].loc == loc, (body, got)
    bad_json = client.post(url, content=b"{nope", headers={"content-type": "application/json"})
    assert error(bad_json, 422).error.code == "validation_error"
    huge = client.post(url, content=b"x" * 200_000, headers={"content-type": "application/json"})
    assert error(huge, 413).error.code == "payload_too_large"
    assert error(client.get(url), 405).error.code == "method_not_allowed"
    assert error(client.get("/no/such/thing"), 404).error.code == "not_found"


def test_metrics_count_events_and_latency(client: TestClient, source: MemorySource) -> None:
    client.get("/v1/lines/demo/state")
    text = client.get("/metrics").text
    counters = source.handlers["demo"].counters
    assert f'lubtwin_events_accepted_total{{line="demo"}} {counters.accepted}' in text
    assert 'lubtwin_events_rejected_total{line="demo"} 0' in text
    assert 'lubtwin_events_duplicate_total{line="demo"} 0' in text
    assert 'lubtwin_passages_applied_total{line="demo"} 30' in text
    assert "lubtwin_ready 1" in text
    assert ('lubtwin_http_request_duration_seconds_count{method="GET",'
            'route="/v1/lines/{line}/state",status="200"} 1') in text
    assert '# TYPE lubtwin_http_request_duration_seconds histogram' in text


def test_whatifs_beyond_the_queue_get_429_through_a_real_server(source: MemorySource) -> None:
    settings = ApiSettings(whatif_concurrency=1, whatif_queue=0)
    server = ApiServer(create_app(source, settings), "127.0.0.1", 0).start()
    try:
        service: TwinService = server.config.app.state.service  # type: ignore[attr-defined]
        engine = service.engine("demo")
        running, release = threading.Event(), threading.Event()
        real_run = engine.run

        def slow_run(*args: Any, **kwargs: Any) -> WhatIfResponse:
            running.set()
            assert release.wait(10.0)
            return real_run(*args, **kwargs)

        engine.run = slow_run  # type: ignore[method-assign]
        ask = {"horizon": {"type": "trains", "trains": 2}}
        answers: list[httpx2.Response] = []
        with httpx2.Client(base_url=server.url, timeout=30.0) as http:
            first = threading.Thread(
                target=lambda: answers.append(http.post("/v1/lines/demo/whatif", json=ask))
            )
            first.start()
            assert running.wait(10.0)
            busy = http.post("/v1/lines/demo/whatif", json=ask)
            assert error(busy, 429).error.code == "too_busy" and busy.headers["retry-after"]
            release.set()
            first.join(10.0)
        assert answers[0].status_code == 200, answers[0].text
        assert json.loads(answers[0].text)["horizon"]["passages"] == 2
    finally:
        server.stop()


def test_the_docs_pages_load_their_assets_from_this_host(client: TestClient) -> None:
    for page in ("/docs", "/redoc"):
        response = client.get(page)
        assert response.status_code == 200 and response.headers["content-type"].startswith("text/html")
        assert "default-src 'self'" in response.headers["content-security-policy"]
        urls = re.findall(r'(?:src|href|url|spec-url)\s*[=:]\s*["\']([^"\']+)["\']', response.text)
        assert len(urls) >= 3, urls  # the script, the favicon and the OpenAPI document at least
        for url in urls:
            absolute = urljoin(f"http://testserver{page}", url)
            assert urlsplit(absolute).netloc == "testserver", f"{page} loads {url} off the host"
            assert client.get(absolute).status_code == 200, f"{page}: {url} is not served"
        assert "cdn" not in response.text.lower() and "fonts.googleapis" not in response.text


def _runs(mask: list[bool]) -> list[list[int]]:
    """Runs of True as [first, end), by a plain loop (independent of twin.line_model)."""
    runs: list[list[int]] = []
    for i, on in enumerate(mask):
        if on and (not runs or runs[-1][1] != i):
            runs.append([i, i + 1])
        elif on:
            runs[-1][1] = i + 1
    return runs


def test_fields_say_where_a_flange_touches_in_json_and_binary(client: TestClient) -> None:
    from tests.services.bus.test_contact_spans import check_spans

    url = "/v1/lines/demo/state/fields/T1/right"
    whole = client.get(url).json()
    check_spans("T1", "right", whole["contact_spans"], whole["count"])
    mask = [False] * whole["count"]
    for first, end in whole["contact_spans"]:
        mask[first:end] = [True] * (end - first)
    for start_m, end_m in ((690.5, 1010), (200, 240), (1100, 1200), (0, 5600), (5500, 5600)):
        lo, hi = int(start_m), int(end_m)
        expected = _runs(mask[lo:hi])
        part = client.get(url, params={"start_m": start_m, "end_m": end_m}).json()
        assert part["contact_spans"] == expected, (start_m, end_m)
        binary = client.get(url, params={"start_m": start_m, "end_m": end_m, "format": "binary"})
        meta = json.loads(binary.headers[FIELD_HEADER])
        assert meta["contact_spans"] == expected and len(binary.content) == 4 * meta["count"]
    assert client.get(url, params={"start_m": 200, "end_m": 240}).json()["contact_spans"] == [[0, 40]]
    assert client.get(url, params={"start_m": 1100, "end_m": 1200}).json()["contact_spans"] == []
    inner = client.get("/v1/lines/demo/state/fields/T1/left", params={"start_m": 150, "end_m": 260})
    assert inner.json()["contact_spans"] == []  # C1 turns left: its left rail is inside
