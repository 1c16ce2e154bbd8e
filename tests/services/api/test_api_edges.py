"""The API's rough edges, through a real uvicorn server on a twin held in memory.

What-if overrides by id pattern (the override files' rule), bad bodies explained in words,
honest ``changed`` flags, the binary field's default quantity, and how a reversed track's
chainage maps.
"""

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx2
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas.api import ErrorBody, WhatIfResponse
from schemas.events import FieldMeta
from schemas.loading import ConfigError
from services.api import ApiServer, ApiSettings, MemorySource, create_app
from services.api.routers.state import FIELD_HEADER
from services.core.state_codec import restore_handler
from services.tools.replay.overrides import load_overrides
from tests.services.api.test_api import KEY, demo_line, snapshot

ROOT = Path(__file__).resolve().parents[3]
WHATIF = "/v1/lines/demo/whatif"
JSON = {"content-type": "application/json"}


@pytest.fixture(scope="module")
def source() -> MemorySource:
    return MemorySource({"demo": restore_handler(demo_line(), snapshot())}, command_key=KEY)


@pytest.fixture(scope="module")
def http(source: MemorySource) -> Iterator[httpx2.Client]:
    settings = ApiSettings(whatif_max_passages=200, max_body_bytes=100_000)
    server = ApiServer(create_app(source, settings), "127.0.0.1", 0).start()
    try:
        with httpx2.Client(base_url=server.url, timeout=60.0) as client:
            client.get("/ready").raise_for_status()
            yield client
    finally:
        server.stop()


def error(response: httpx2.Response, status: int = 422) -> ErrorBody:
    assert response.status_code == status, response.text
    body = ErrorBody.model_validate(response.json())
    assert body.error.status == status and body.error.message
    return body


def whatif(http: httpx2.Client, overrides: dict[str, Any], trains: int = 12) -> WhatIfResponse:
    got = http.post(WHATIF, json={"horizon": {"type": "trains", "trains": trains},
                                  "overrides": overrides})
    assert got.status_code == 200, got.text
    return WhatIfResponse.model_validate(got.json())


# ----- what-if overrides by pattern ---------------------------------------------------------


def test_whatif_overrides_take_ids_and_patterns_as_override_files_do(
    http: httpx2.Client, tmp_path: Path
) -> None:
    lubricators = http.get("/v1/lines/demo/lubricators").json()
    on_t1 = {lub["id"] for lub in lubricators if lub["track"] == "T1"}
    assert on_t1 and len(on_t1) < len(lubricators)
    answer = whatif(http, {"T1-*": {"enabled": False}})
    assert {lub.id for lub in answer.lubricators if lub.overridden} == on_t1
    assert {lub.id for lub in answer.lubricators if lub.changed} == on_t1
    assert answer.rerun_tracks == ["T1", "T2"]  # coupled by their trains
    for lub in answer.lubricators:
        if lub.id in on_t1:
            assert not lub.scenario.enabled and lub.scenario.grease_g == 0.0
        else:
            assert lub.scenario == lub.baseline
    # one rule with the override files: the same keys name the same lubricators
    keys = {"T?-C4-1": {"pulses": 3}, "T1-C1[0-9]-1": {"every_n_trains": 1}, "T2-C9-1": {"pulses": 4}}
    path = tmp_path / "o.yaml"
    path.write_text(yaml.safe_dump({"lubricators": keys}, sort_keys=False), encoding="utf-8")
    from_file = load_overrides(path, demo_line())
    answer = whatif(http, keys)
    assert {lub.id for lub in answer.lubricators if lub.overridden} == set(from_file) == {
        "T1-C4-1", "T2-C4-1", "T1-C11-1", "T1-C12-1", "T1-C16-1", "T1-C18-1", "T1-C19-1",
        "T2-C9-1"}
    for lub in answer.lubricators:
        if lub.overridden:
            assert lub.scenario.controller == from_file[lub.id].controller


@pytest.mark.parametrize(
    ("overrides", "key", "words"),
    [
        ({"Q*": {"pulses": 2}}, "Q*", ["'Q*'", "T1-C4-1"]),
        ({"t1-c4-1": {"pulses": 2}}, "t1-c4-1", ["'t1-c4-1'"]),  # ids are case-sensitive
        ({"T1-*": {"pulses": 2}, "T1-C4-1": {"pulses": 3}}, "T1-C4-1", ["T1-C4-1", "'T1-*'"]),
        ({"T?-C4-1": {"pulses": 2}, "T2-C*": {"pulses": 3}}, "T2-C*", ["T2-C4-1", "'T?-C4-1'"]),
    ],
)
def test_a_pattern_naming_nothing_or_an_overlap_is_a_422_naming_it(
    http: httpx2.Client, tmp_path: Path, overrides: dict[str, Any], key: str, words: list[str]
) -> None:
    body = error(http.post(WHATIF, json={"horizon": {"type": "trains", "trains": 2},
                                         "overrides": overrides}))
    assert body.error.code == "invalid_whatif"
    assert body.error.fields[0].loc == ["body", "overrides", key]
    assert body.error.message.startswith(f"overrides.{key}: ")
    for word in words:
        assert word in body.error.message, body.error.message
    # an override file with the same entries is refused the same way
    path = tmp_path / "o.yaml"
    path.write_text(yaml.safe_dump({"lubricators": overrides}, sort_keys=False), encoding="utf-8")
    with pytest.raises(ConfigError, match=f"lubricators.{key}: ".replace("*", r"\*").replace(
            "?", r"\?")):
        load_overrides(path, demo_line())


# ----- changed only where something changed -------------------------------------------------


def test_an_override_equal_to_the_current_settings_changes_nothing(http: httpx2.Client) -> None:
    current = http.get("/v1/lines/demo/lubricators/T1-C4-1").json()
    controller = current["controller"]
    same: dict[str, Any] = {
        "controller": controller, "pulses": controller["pulses"],
        "every_n_trains": controller["every_n_trains"], "enabled": current["enabled"],
    }
    answer = whatif(http, {"T1-C4-1": same})
    c4 = next(lub for lub in answer.lubricators if lub.id == "T1-C4-1")
    assert c4.overridden and not c4.changed
    assert not any(lub.changed for lub in answer.lubricators)
    assert not any(curve.changed for curve in answer.curves)
    assert answer.rerun_tracks == []
    assert all(curve.scenario == curve.baseline for curve in answer.curves)
    # a real change of the same lubricator: it and the curves whose figures move are changed
    answer = whatif(http, {"T1-C4-1": {"every_n_trains": 1, "pulses": 5}}, trains=30)
    assert [lub.id for lub in answer.lubricators if lub.changed] == ["T1-C4-1"]
    moved = {(c.track, c.curve) for c in answer.curves if c.scenario != c.baseline}
    assert ("T1", "C4") in moved
    assert {(c.track, c.curve) for c in answer.curves if c.changed} == moved
    # trains run T1 in its direction: the curves before the lubricator (690 m) do not move
    assert all(c.track == "T1" and c.end_m > 690 for c in answer.curves if c.changed)


# ----- bad bodies in words -------------------------------------------------------------------


def test_a_body_that_is_not_json_says_why_and_where(http: httpx2.Client) -> None:
    text = '{\n  "horizon": {"type": "trains" "trains": 2}\n}'
    second = '"trains": 2'
    column = text.splitlines()[1].index(second) + 1
    body = error(http.post(WHATIF, content=text.encode(), headers=JSON))
    assert body.error.code == "validation_error"
    expected = (f"the body is not valid JSON: Expecting ',' delimiter at line 2 column {column} "
                f"(char {text.index(second)})")
    assert body.error.message == expected
    assert body.error.fields[0].message == expected
    assert body.error.fields[0].type == "json_invalid"
    # not UTF-8 at all: FastAPI's bare 400 becomes the same 422, in words
    body = error(http.post(WHATIF, content=b'{"horizon": "\xff"}', headers=JSON))
    assert body.error.message.startswith("the body is not valid JSON: it is not UTF-8 text")
    assert "0xff at position 13" in body.error.message
    # JSON sent as something else; an empty body; a list
    body = error(http.post(WHATIF, content=b'{"horizon": 1}', headers={"content-type": "text/plain"}))
    assert "text/plain" in body.error.message and "application/json" in body.error.message
    body = error(http.post(WHATIF, content=b"", headers=JSON))
    assert body.error.message.startswith("the body is missing; expected a JSON object")
    body = error(http.post(WHATIF, content=b"[1, 2]", headers=JSON))
    assert body.error.message == "the body: expected a JSON object (WhatIfRequest), got [1, 2]"


@pytest.mark.parametrize(
    ("sent", "message"),
    [
        ({"horizon": {"type": "trains", "trains": 2}, "overrides": {"T1-C4-1": {"pulses": "three"}}},
         "overrides.T1-C4-1.pulses: expected an integer 1..50, got 'three'"),
        ({"horizon": {"type": "hours", "hours": -2}},
         "horizon.hours: expected a number > 0 and <= 336, got -2"),
        ({"horizon": {"type": "weeks", "weeks": 1}},
         "horizon.type: expected one of 'trains', 'hours', 'passages', got 'weeks'"),
        ({"horizon": {"type": "trains", "trains": 2}, "tracks": "T1"},
         "tracks: expected a list of 1..64 items, got 'T1'"),
        ({"horizon": {"type": "trains", "trains": 2}, "overrides": {"T1-C4-1": {}}},
         "overrides.T1-C4-1: give at least one of controller, dose_g, pulses, every_n_trains, "
         "enabled"),
        ({"horizon": {"type": "trains", "trains": 2}, "bogus": 1},
         "bogus: unknown field; expected one of horizon, include_fields, overrides, tracks"),
        ({}, "horizon: required but missing; expected an object whose 'type' is one of "
         "'hours', 'passages', 'trains'"),
    ],
)
def test_wrong_types_and_values_say_where_what_was_expected_and_what_came(
    http: httpx2.Client, sent: dict[str, Any], message: str
) -> None:
    body = error(http.post(WHATIF, json=sent))
    assert body.error.code == "validation_error"
    assert body.error.message == message
    assert body.error.fields[0].message == message


def test_several_problems_are_listed_and_every_field_keeps_its_loc(http: httpx2.Client) -> None:
    sent = {"horizon": {"type": "passages", "passages": [
        {"track": "", "consist": 3, "exit_offset_s": 1}]}}
    body = error(http.post(WHATIF, json=sent))
    assert body.error.message == (
        "2 problems: horizon.passages.0.track: expected a string of 1..64 characters, got ''; "
        "horizon.passages.0.consist: expected a string of 1..64 characters, got 3")
    assert [f.loc for f in body.error.fields] == [
        ["body", "horizon", "passages", "passages", 0, "track"],
        ["body", "horizon", "passages", "passages", 0, "consist"]]
    # the same words on every route: a PATCH body, path and query parameters
    patch = http.patch("/v1/lines/demo/lubricators/T1-C4-1", json={"pulses": "x", "dose_g": -1},
                       headers={"X-API-Key": KEY})
    assert error(patch).error.message == (
        "2 problems: dose_g: expected a number > 0 and <= 100, got -1; "
        "pulses: expected an integer 1..50, got 'x'")
    got = http.get("/v1/lines/demo/state/fields/T1/middle", params={"start_m": "abc"})
    assert error(got).error.message == (
        "2 problems: path.rail: expected one of 'left', 'right', got 'middle'; "
        "query.start_m: expected a number 0..1000000, got 'abc'")


# ----- the field endpoint's quantity ---------------------------------------------------------


def test_binary_fields_default_to_mu_and_openapi_documents_quantity(
    http: httpx2.Client, source: MemorySource
) -> None:
    url = "/v1/lines/demo/state/fields/T1/right"
    binary = http.get(url, params={"format": "binary", "start_m": 600, "end_m": 1100})
    assert binary.status_code == 200, binary.text
    meta = FieldMeta.model_validate_json(binary.headers[FIELD_HEADER])
    assert (meta.quantity, meta.first_chainage_m, meta.count) == ("mu", 600.0, 500)
    mu = source.handlers["demo"].model.mu_field("T1", "right")
    np.testing.assert_array_equal(
        np.frombuffer(binary.content, dtype="<f4"), mu[600:1100].astype(np.float32))
    both = http.get(url, params={"end_m": 10}).json()
    assert both["mu"] is not None and both["lubricant_mg"] is not None
    assert both["adhesion_mu"] is not None
    for bad in ("nu", "MU", ""):
        body = error(http.get(url, params={"quantity": bad, "format": "binary"}))
        assert body.error.fields[0].loc == ["query", "quantity"]
        assert "'mu', 'lubricant_mg', 'adhesion_mu'" in body.error.message, body.error.message
    operation = http.get("/openapi.json").json()["paths"][
        "/v1/lines/{line}/state/fields/{track}/{rail}"]["get"]
    quantity = next(p for p in operation["parameters"] if p["name"] == "quantity")
    enums = [b.get("enum") for b in quantity["schema"]["anyOf"] if "enum" in b]
    # with the assimilation ensemble's percentiles of mu and of adhesion (docs/model.md, §10)
    assert enums == [["mu", "lubricant_mg", "adhesion_mu", "mu_p10", "mu_p50", "mu_p90",
                      "adhesion_mu_p10", "adhesion_mu_p50", "adhesion_mu_p90"]]
    assert "binary gives `mu`" in quantity["description"]


# ----- lines: reversed tracks and chainage -----------------------------------------------------


def test_lines_say_which_track_runs_reversed_and_how_chainage_maps(http: httpx2.Client) -> None:
    config = yaml.safe_load((ROOT / "configs/lines/demo.yaml").read_text(encoding="utf-8"))
    t1_config = next(t for t in config["tracks"] if t["id"] == "T1")
    length = float(t1_config["length_m"])
    lines = http.get("/v1/lines").json()
    assert [line["id"] for line in lines] == ["demo"]
    assert http.get("/v1/lines/demo").json() == lines[0]
    tracks = {t["id"]: t for t in lines[0]["tracks"]}
    assert (tracks["T1"]["reverse_of"], tracks["T1"]["reference_track"],
            tracks["T1"]["chainage_direction"]) == (None, "T1", "same")
    t2 = tracks["T2"]
    assert (t2["reverse_of"], t2["reference_track"], t2["chainage_direction"]) == (
        "T1", "T1", "opposite")
    assert t2["length_m"] == length

    def on_t1(x: float) -> float:  # the mapping as the description states it
        return t2["length_m"] - x if t2["chainage_direction"] == "opposite" else x

    # every curve of T2 is a curve of the config's T1, mapped, turning the other way
    outer = {"left": "right", "right": "left"}
    for curve in t2["curves"]:
        source = next(c for c in t1_config["curves"] if c["id"] == curve["id"])
        assert (on_t1(curve["end_m"]), on_t1(curve["start_m"])) == (
            source["start_m"], source["end_m"])
        assert curve["outer_rail"] == ("right" if source["turns"] == "right" else "left")
        t1_curve = next(c for c in tracks["T1"]["curves"] if c["id"] == curve["id"])
        assert curve["outer_rail"] == outer[t1_curve["outer_rail"]]
    schema = http.get("/openapi.json").json()["components"]["schemas"]["TrackPublic"]
    assert "length_m - x" in schema["properties"]["chainage_direction"]["description"]
    assert set(schema["properties"]["chainage_direction"]["enum"]) == {"same", "opposite"}
    json.dumps(schema)  # plain JSON all the way down


# ----- no bad body gets a 5xx or a bare parser phrase ---------------------------------------

BODIES = st.one_of(
    st.binary(max_size=64),
    st.text(max_size=64).map(lambda t: t.encode("utf-8")),
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=6)
        | st.sampled_from(["trains", "hours", "passages", "T1-*", "T1-C4-1"]),
        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
            st.sampled_from(["horizon", "type", "trains", "hours", "overrides", "T1-*", "pulses",
                             "dose_g", "tracks", "passages", "x"]), inner, max_size=4),
        max_leaves=12,
    ).map(lambda v: json.dumps(v).encode()),
)


@settings(max_examples=150, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=BODIES, route=st.sampled_from(["whatif", "patch"]))
def test_no_bad_body_gets_a_5xx_or_a_bare_parser_phrase(
    http: httpx2.Client, caplog: pytest.LogCaptureFixture, body: bytes, route: str
) -> None:
    caplog.clear()
    if route == "whatif":
        got = http.post(WHATIF, content=body, headers=JSON)
    else:
        # a wrong key: a valid body is refused (403) after validation, nothing is changed
        got = http.patch("/v1/lines/demo/lubricators/T1-C4-1", content=body,
                         headers=JSON | {"X-API-Key": "not-the-key"})
    assert got.status_code < 500, (body, got.text)
    if got.status_code >= 400:
        problem = ErrorBody.model_validate(got.json()).error
        assert problem.message
        for phrase in ("JSON decode error", "There was an error parsing the body"):
            assert phrase not in problem.message, (body, problem.message)
        for field in problem.fields:
            assert field.message and field.loc, (body, field)
    # describing the problem never fell back (the fallback keeps a bug from becoming a 500)
    assert not [r for r in caplog.records if r.name == "services.api.errors"], body
