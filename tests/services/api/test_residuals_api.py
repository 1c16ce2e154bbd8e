"""``GET /v1/lines/{line}/residuals``: aggregates and filters, in memory and over Zenoh.

The twin starts empty (no train has run), so every gauge-face prediction is ``mu_dry`` =
0.45 and every top-of-rail one the tread's ``mu_dry``: the residuals, and their bias and
RMS per curve, are worked out here from the readings by hand.
"""

import math
import time
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import httpx2
import pytest
import zenoh
from fastapi.testclient import TestClient

from schemas.api import ResidualsPublic
from schemas.loading import load_line
from schemas.measurements import FrictionReading
from services.api import ApiServer, ApiSettings, MemorySource, create_app
from services.api.sources.local import LocalSource
from services.api.sources.zenoh import ZenohSource
from services.bus.settings import ZenohSettings
from services.core.handler import TwinHandler
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.line_model import LineModel
from twin.model import TwinModel

NS = 1_000_000_000
T0 = 1_797_260_700 * NS  # 2026-12-14T15:05:00Z
MU_DRY = 0.45


@cache
def demo() -> LineModel:
    return LineModel(load_line("demo"))


TOR_DRY = demo().params.top_of_rail.mu_dry

# (track, rail, chainage, interface, mu, curve): T1 C4 is 690-1010 m, T2 C4 4590-4910 m,
# 100 m on T1 is before C1 (150 m): tangent
READINGS = [
    ("T1", "right", 720.0, "gauge_face", 0.16, "C4"),
    ("T1", "right", 800.0, "gauge_face", 0.21, "C4"),
    ("T1", "right", 800.0, "top_of_rail", 0.38, "C4"),
    ("T1", "left", 100.0, "gauge_face", 0.40, "tangent"),
    ("T2", "left", 4700.0, "gauge_face", 0.20, "C4"),
]


def reading(i: int) -> FrictionReading:
    track, rail, x, face, mu, _ = READINGS[i]
    return FrictionReading(kind="friction", event_id=f"r{i}", time_ns=T0 + i * 60 * NS,
                           track=track, rail=rail, chainage_m=x, interface=face, mu=mu,  # type: ignore[arg-type]
                           sigma=0.02, instrument="hand_tribometer")


def residual(i: int) -> float:
    _, _, _, face, mu, _ = READINGS[i]
    return mu - (MU_DRY if face == "gauge_face" else TOR_DRY)


def figures(indices: list[int]) -> tuple[int, float, float]:
    values = [residual(i) for i in indices]
    return len(values), sum(values) / len(values), math.sqrt(sum(v * v for v in values) / len(values))


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    handler = TwinHandler(TwinModel(demo()))
    for i in range(len(READINGS)):
        assert handler.handle(reading(i)).accepted
    with TestClient(create_app(MemorySource({"demo": handler}), ApiSettings())) as test_client:
        yield test_client


def get(client: TestClient, **params: object) -> ResidualsPublic:
    answer = client.get("/v1/lines/demo/residuals", params=params)
    assert answer.status_code == 200, answer.text
    return ResidualsPublic.model_validate(answer.json())


def test_every_residual_and_the_aggregates(client: TestClient) -> None:
    body = get(client)
    assert body.kept == 5 and body.line == "demo"
    assert [r.event_id for r in body.residuals] == ["r4", "r3", "r2", "r1", "r0"]  # newest first
    for r in body.residuals:
        i = int(r.event_id[1:])
        assert (r.track, r.rail, r.chainage_m, r.interface, r.curve) == READINGS[i][:4] + READINGS[i][5:]
        assert r.residual == pytest.approx(residual(i), abs=1e-12)
        assert r.normalised == pytest.approx(residual(i) / 0.02, abs=1e-9)
    groups = {(c.track, c.curve, c.interface): c for c in body.curves}
    assert set(groups) == {("T1", "C4", "gauge_face"), ("T1", "C4", "top_of_rail"),
                           ("T1", "tangent", "gauge_face"), ("T2", "C4", "gauge_face")}
    for key, indices in {("T1", "C4", "gauge_face"): [0, 1], ("T1", "C4", "top_of_rail"): [2],
                         ("T1", "tangent", "gauge_face"): [3], ("T2", "C4", "gauge_face"): [4]}.items():
        count, bias, rms = figures(indices)
        c = groups[key]
        assert (c.count, c.quantity) == (count, "mu")
        assert c.bias == pytest.approx(bias, abs=1e-12) and c.rms == pytest.approx(rms, abs=1e-12)
        assert c.last_measured == READINGS[indices[-1]][4]
        assert c.last_time_ns == T0 + indices[-1] * 60 * NS


@pytest.mark.parametrize("params, ids, curves", [
    ({"track": "T1"}, ["r3", "r2", "r1", "r0"], 3),
    ({"rail": "left"}, ["r4", "r3"], 4),  # aggregates are not kept per rail
    ({"curve": "C4"}, ["r4", "r2", "r1", "r0"], 3),
    ({"curve": "tangent"}, ["r3"], 1),
    ({"track": "T1", "curve": "C4", "interface": "gauge_face"}, ["r1", "r0"], 1),
    ({"interface": "top_of_rail"}, ["r2"], 1),
    ({"limit": 2}, ["r4", "r3"], 4),
    ({"curve": "C4", "limit": 1}, ["r4"], 3),
    ({"rail": "right", "limit": 1}, ["r2"], 4),  # the newest right one, not the newest one filtered
])
def test_filters(client: TestClient, params: dict[str, object], ids: list[str], curves: int) -> None:
    body = get(client, **params)
    assert [r.event_id for r in body.residuals] == ids
    assert len(body.curves) == curves


@pytest.mark.parametrize("params, status, words", [
    ({"track": "T9"}, 404, "no track 'T9'"),
    ({"curve": "C99"}, 404, "no curve 'C99'"),
    ({"track": "T1", "curve": "C99"}, 404, "on track T1"),
    ({"limit": 0}, 422, "limit"),
    ({"limit": 1001}, 422, "limit"),
    ({"interface": "flange"}, 422, "interface"),
    ({"rail": "up"}, 422, "rail"),
])
def test_bad_requests(client: TestClient, params: dict[str, object], status: int, words: str) -> None:
    answer = client.get("/v1/lines/demo/residuals", params=params)
    assert answer.status_code == status and words in answer.text
    assert client.get("/v1/lines/nowhere/residuals").status_code == 404


def test_over_zenoh_the_same_as_in_process_and_503_without_the_daemon(tmp_path: Path) -> None:
    port = free_port()
    daemon = Daemon(DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(port),
                                   mcap_log=False), [load_line("demo")])
    local = ApiServer(create_app(LocalSource(daemon), ApiSettings(), open_source=False),
                      "127.0.0.1", free_port())
    daemon.start()
    local.start()
    remote = ApiServer(create_app(ZenohSource(
        ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False),
        [load_line("demo")],
    )), "127.0.0.1", free_port()).start(timeout_s=60.0)
    stopped = False
    try:
        with zenoh.open(client_config(port)) as session:
            acks = Collector()
            session.declare_subscriber("lubtwin/demo/acks", acks)
            time.sleep(0.3)
            for i in range(len(READINGS)):
                session.put("lubtwin/demo/events/measurement", reading(i).model_dump_json())
            wait_for(lambda: acks.count() >= len(READINGS), what="the readings' acks")
        with httpx2.Client(base_url=local.url, timeout=30.0) as near, \
                httpx2.Client(base_url=remote.url, timeout=30.0) as far:
            wait_for(lambda: far.get("/ready").json()["ready"], timeout=60.0, what="API ready")
            for params in ({}, {"track": "T1", "curve": "C4"}, {"rail": "left", "limit": 1}):
                a = near.get("/v1/lines/demo/residuals", params=params)
                b = far.get("/v1/lines/demo/residuals", params=params)
                assert a.status_code == b.status_code == 200 and a.json() == b.json(), params
            assert len(a.json()["residuals"]) == 1
            daemon.stop()
            stopped = True
            gone = far.get("/v1/lines/demo/residuals")
            assert gone.status_code == 503, gone.text
            assert "error" in gone.json()
    finally:
        remote.stop()
        local.stop()
        if not stopped:
            daemon.stop()
