"""Optimisation jobs end to end: a daemon on real Zenoh sessions, the API on a real uvicorn
server on a loopback port, the real optimiser (``services.tools.optimise``) in the jobs.

A job runs to done and serves exactly what the optimiser computes on the same state; cancel
mid-run ends it ``cancelled`` and frees the line; concurrent POSTs: one runs, the next
queues, the rest get 429 with Retry-After; applying sends the proposal through the command
path (the units' gateway reports it: the settings take effect); bad requests get 4xx with
words, never a 5xx.
"""

import datetime as dt
import threading
import time
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx2
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from schemas.api import OptimiseApplied, OptimiseJobPublic
from schemas.loading import load_line
from services.api import ApiServer, ApiSettings, LocalSource, create_app
from services.api.jobs import (
    MAX_MESSAGE,
    Job,
    JobCancelled,
    JobContext,
    JobFailed,
    JobFinished,
    JobRunner,
    QueueFull,
    RunnerClosed,
    UnknownJob,
)
from services.api.sources.base import copy_state
from services.core.inputs import dispense_event, passage_event
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from services.tools.gateway import SimulatedGateway
from services.tools.optimise import OptimiseProblem, optimise
from tests.services.api.test_api_e2e import start as start_cli
from tests.services.api.test_api_e2e import stop as stop_cli
from tests.services.api.test_api_e2e import url_from
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.controllers import controller_dispenses
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day

KEY = "optimise-key-Vq3xM9bT7kLw2ZpR8yN4cHs6JdF1aGe0uQ"
URL = "/v1/lines/demo/optimise"
SHORT = {"horizon": {"type": "hours", "hours": 1.0}}
"""A horizon the optimiser finishes in seconds (about 28 passages after the morning's)."""
MORNING = 20
"""Passages of a demo day sent before each test: the state the optimiser starts from."""
DAY = dt.date(2026, 12, 14)
LONG = {"horizon": {"type": "hours", "hours": 24.0}}
"""A horizon it takes long over: time to watch it run, queue behind it and cancel it."""


@cache
def demo_line() -> LineModel:
    return LineModel(load_line("demo"))


Served = tuple[Daemon, ApiServer, zenoh.Session]


@pytest.fixture
def served(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Served]:
    """Daemon, API and the units' gateway; ``indirect`` params update the API settings."""
    port = free_port()
    settings = DaemonSettings(
        state_dir=tmp_path / "state", zenoh=listen_settings(port), command_key=KEY,
    )
    daemon = Daemon(settings, [load_line("demo")])
    api = ApiSettings(**{"optimise_queue": 1, "optimise_processes": 1, "optimise_max_hours": 48.0,
                         **getattr(request, "param", {})})
    server = ApiServer(create_app(LocalSource(daemon), api, open_source=False), "127.0.0.1",
                       free_port())
    server.start()
    daemon.start()
    session = zenoh.open(client_config(port))
    gateway = SimulatedGateway(session, "demo", demo_line().lubricators).start()
    # the morning's first trains over the bus: grease on the rails, the watermark in service
    acks = Collector()
    session.declare_subscriber("lubtwin/demo/acks", acks)
    time.sleep(0.3)
    model = TwinModel(demo_line())
    sent = 0
    for passage in passages_for_day(demo_line(), DAY)[:MORNING]:
        dispenses = controller_dispenses(model, passage)
        model.apply_passage(passage, dispenses)
        for dispense in dispenses:
            session.put("lubtwin/demo/events/dispense", dispense_event(dispense).model_dump_json())
        session.put("lubtwin/demo/events/passage", passage_event(passage).model_dump_json())
        sent += 1 + len(dispenses)
    wait_for(lambda: acks.count() >= sent, what="the morning's acks")
    try:
        yield daemon, server, session
    finally:
        gateway.stop()
        session.close()
        server.stop()
        daemon.stop()


def job_of(http: httpx2.Client, job_id: str) -> OptimiseJobPublic:
    got = http.get(f"{URL}/{job_id}")
    assert got.status_code == 200, got.text
    return OptimiseJobPublic.model_validate(got.json())


def wait_status(http: httpx2.Client, job_id: str, statuses: set[str],
                timeout: float = 120.0) -> OptimiseJobPublic:
    found: list[OptimiseJobPublic] = []

    def reached() -> bool:
        found.append(job_of(http, job_id))
        return found[-1].status in statuses

    wait_for(reached, timeout=timeout, what=f"job {job_id} to be {statuses}")
    return found[-1]


def start(http: httpx2.Client, body: dict[str, Any]) -> OptimiseJobPublic:
    got = http.post(URL, json=body)
    assert got.status_code == 202, got.text
    job = OptimiseJobPublic.model_validate(got.json())
    assert got.headers["location"] == f"{URL}/{job.id}"
    return job


def test_cancel_mid_run_gives_cancelled_and_frees_the_line(served: Served) -> None:
    _, server, _ = served
    with httpx2.Client(base_url=server.url, timeout=30.0) as http:
        job = start(http, LONG)
        assert job.status in ("queued", "running") and not job.cancel_requested

        def moving() -> bool:
            now = job_of(http, job.id)
            return now.status == "running" and now.progress > 0.0

        wait_for(moving, timeout=60.0, what="the job to report progress")
        assert http.get("/v1/lines/demo/state").status_code == 200  # the API answers meanwhile
        early = http.post(f"{URL}/{job.id}/apply", headers={"X-API-Key": KEY})
        assert early.status_code == 409, early.text
        assert "is running: only a done job's proposal" in early.json()["error"]["message"]
        asked = http.delete(f"{URL}/{job.id}")
        assert asked.status_code == 200, asked.text
        assert asked.json()["cancel_requested"] is True
        assert asked.json()["status"] in ("running", "cancelled")
        ended = wait_status(http, job.id, {"cancelled", "done", "failed"}, timeout=60.0)
        assert ended.status == "cancelled", ended
        assert ended.result is None and ended.finished_at is not None
        # the line is free: the next job runs at once, not behind the cancelled one
        after = start(http, LONG)
        assert after.status == "running" or wait_status(http, after.id, {"running"}).status
        again = http.delete(f"{URL}/{job.id}")
        assert again.status_code == 409 and "already cancelled" in again.json()["error"]["message"]
        assert http.delete(f"{URL}/{after.id}").status_code == 200
        wait_status(http, after.id, {"cancelled"}, timeout=60.0)


def test_a_recorded_day_the_server_holds_is_a_horizon(served: Served) -> None:
    _, server, _ = served
    with httpx2.Client(base_url=server.url, timeout=30.0) as http:
        job = start(http, {"horizon": {"type": "day", "day": "demo-2026-12-14"}})

        def searching() -> bool:  # the day was read: the search runs on its passages
            now = job_of(http, job.id)
            assert now.status in ("queued", "running"), now
            return now.progress > 0.0

        wait_for(searching, timeout=60.0, what="the day's search to report progress")
        assert http.delete(f"{URL}/{job.id}").status_code == 200
        assert wait_status(http, job.id, {"cancelled", "done", "failed"}).status == "cancelled"


def test_a_day_file_that_cannot_be_read_fails_the_job_saying_why(
    served: Served, tmp_path: Path
) -> None:
    _, server, _ = served
    days = tmp_path / "days"
    days.mkdir()
    (days / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"not a log" * 10)
    server.app.state.service.settings.optimise_days_dir = days  # the server's day directory
    with httpx2.Client(base_url=server.url, timeout=30.0) as http:
        held = http.post(URL, json={"horizon": {"type": "day", "day": "demo-2026-12-14"}})
        assert held.status_code == 422 and "expected one of ['broken']" in held.text
        job = start(http, {"horizon": {"type": "day", "day": "broken"}})
        ended = wait_status(http, job.id, {"done", "failed", "cancelled"}, timeout=60.0)
        assert ended.status == "failed" and ended.error is not None
        assert "broken.mcap" in ended.error and "cannot read" in ended.error, ended.error
        assert not ended.error.startswith("OptimiseError")  # its words, not a traceback's


@pytest.mark.parametrize("served", [{"optimise_time_budget_s": 1.0}], indirect=True)
def test_a_job_past_its_time_budget_is_stopped_and_fails(served: Served) -> None:
    _, server, _ = served
    with httpx2.Client(base_url=server.url, timeout=30.0) as http:
        job = start(http, LONG)
        ended = wait_status(http, job.id, {"done", "failed", "cancelled"}, timeout=60.0)
        assert ended.status == "failed", ended
        assert ended.error is not None and "past its time budget of 1 s" in ended.error
        assert start(http, SHORT).status in ("queued", "running")  # the line is free again


def test_concurrent_posts_one_runs_one_queues_the_rest_get_429(served: Served) -> None:
    _, server, _ = served
    answers: list[httpx2.Response] = []
    lock = threading.Lock()

    def post() -> None:
        with httpx2.Client(base_url=server.url, timeout=30.0) as http:
            got = http.post(URL, json=LONG)
        with lock:
            answers.append(got)

    posters = [threading.Thread(target=post) for _ in range(4)]
    for poster in posters:
        poster.start()
    for poster in posters:
        poster.join()
    codes = sorted(a.status_code for a in answers)
    assert codes == [202, 202, 429, 429], [a.text for a in answers]
    for refused in (a for a in answers if a.status_code == 429):
        assert int(refused.headers["retry-after"]) >= 1
        assert "the most this server queues per line (1)" in refused.json()["error"]["message"]
    accepted = [OptimiseJobPublic.model_validate(a.json()) for a in answers if a.status_code == 202]
    with httpx2.Client(base_url=server.url, timeout=30.0) as http:
        now: dict[str, OptimiseJobPublic] = {}

        def one_running() -> bool:  # the first may still wait for its worker thread
            now.update({j.id: job_of(http, j.id) for j in accepted})
            return any(j.status == "running" for j in now.values())

        wait_for(one_running, what="one of the jobs to run")
        running = [j for j in now.values() if j.status == "running"]
        queued = [j for j in now.values() if j.status == "queued"]
        assert len(running) == 1 and len(queued) == 1 and queued[0].queue_position == 1
        listed = http.get(URL).json()
        assert {j["id"] for j in listed} == set(now) and all(j["result"] is None for j in listed)
        # the queued one cancelled never runs; the running one cancelled frees the line
        gone = http.delete(f"{URL}/{queued[0].id}").json()
        assert gone["status"] == "cancelled" and gone["started_at"] is None
        assert http.delete(f"{URL}/{running[0].id}").status_code == 200
        wait_status(http, running[0].id, {"cancelled"}, timeout=60.0)
        assert job_of(http, queued[0].id).started_at is None


@pytest.mark.parametrize("served", [{"optimise_processes": 2}], indirect=True)
def test_a_job_runs_to_done_and_serves_what_the_optimiser_computes(served: Served) -> None:
    daemon, server, _ = served
    with httpx2.Client(base_url=server.url, timeout=30.0) as http:
        body = {**SHORT, "targets": {"refill_interval_days": 7.0}}
        job = start(http, body)
        assert job.request.horizon.model_dump() == SHORT["horizon"]
        assert job.request.targets is not None and job.request.targets.refill_interval_days == 7.0
        seen: list[float] = []

        def finished() -> bool:
            now = job_of(http, job.id)
            seen.append(now.progress)
            return now.status in ("done", "failed", "cancelled")

        wait_for(finished, timeout=120.0, what="the job to finish")
        done = job_of(http, job.id)
        assert done.status == "done", done.error
        assert done.progress == 1.0 and done.message == "done" and done.error is None
        assert seen == sorted(seen)  # progress never goes backwards
        assert done.started_at is not None and done.finished_at is not None
        assert done.created_at <= done.started_at <= done.finished_at
        assert done.result is not None and done.applied is None
    # independently: the optimiser called directly on the same state, one process
    state = daemon.read("demo", copy_state)
    config = demo_line().config  # the job's targets: the line's, the refill interval 7 days
    targets = config.optimise.model_copy(update={"refill_interval_days": 7.0})
    problem = OptimiseProblem(config=config.model_copy(update={"optimise": targets}), state=state,
                              hours=1.0, handler_settings=daemon.lines["demo"].handler.settings)
    direct = optimise(problem, jobs=1)
    served_result = done.result.model_dump(exclude={"elapsed_s"})
    assert served_result == direct.model_dump(exclude={"elapsed_s"})
    assert {p.id for p in done.result.lubricators} == set(demo_line().lubricators)
    assert done.result.targets == targets


def test_apply_sends_the_proposal_through_the_command_path(served: Served) -> None:
    daemon, server, _ = served
    lubs = "/v1/lines/demo/lubricators"
    with httpx2.Client(base_url=server.url, timeout=30.0) as http:
        job = start(http, SHORT)
        early = http.post(f"{URL}/{job.id}/apply", headers={"X-API-Key": KEY})
        if early.status_code != 200:  # not done yet: refused, nothing sent
            assert early.status_code == 409 and "only a done job" in early.json()["error"]["message"]
        done = wait_status(http, job.id, {"done", "failed", "cancelled"})
        assert done.status == "done" and done.result is not None, done.error
        proposals = {p.id: p.proposed for p in done.result.lubricators}
        # move one unit away from its proposal, so the apply has at least that one to send
        moved = sorted(proposals)[0]
        away = {"enabled": not proposals[moved].enabled}
        assert http.patch(f"{lubs}/{moved}", json=away, headers={"X-API-Key": KEY}).status_code == 200
        wait_for(lambda: http.get(f"{lubs}/{moved}").json()["settings"]["pending"] == 0,
                 what="the gateway's report of the move")
        assert http.post(f"{URL}/{job.id}/apply").status_code == 401
        wrong = http.post(f"{URL}/{job.id}/apply", headers={"X-API-Key": "wrong"})
        assert wrong.status_code == 403
        server.app.state.service.key_attempts.succeeded("127.0.0.1")  # skip the back-off
        before = {lub["id"]: lub for lub in http.get(lubs).json()}
        rows_before = len(list(daemon.journal.entries_after("demo", 0)))
        got = http.post(f"{URL}/{job.id}/apply", headers={"X-API-Key": KEY})
        assert got.status_code == 200, got.text
        applied = OptimiseApplied.model_validate(got.json())
        assert [r.lubricator for r in applied.lubricators] == sorted(proposals)
        for row in applied.lubricators:
            now = before[row.lubricator]
            desired = now["settings"]["desired"] or now
            proposed = proposals[row.lubricator]
            same = (desired["controller"], desired["enabled"]) == (
                proposed.controller.model_dump(mode="json"), proposed.enabled)
            assert row.outcome == ("unchanged" if same else "sent"), row
            assert (row.controller, row.enabled) == (
                proposals[row.lubricator].controller, proposals[row.lubricator].enabled)
        sent = [r for r in applied.lubricators if r.outcome == "sent"]
        assert moved in {r.lubricator for r in sent} and applied.sent == len(sent)
        # the units' gateway reports them: the model runs the proposal
        def in_effect() -> bool:
            settings = daemon.read("demo", lambda h: dict(h.model.settings))
            return all((settings[k].controller, settings[k].enabled) == (p.controller, p.enabled)
                       for k, p in proposals.items())

        wait_for(in_effect, timeout=20.0, what="every proposal in effect")
        rows = list(daemon.journal.entries_after("demo", 0))[rows_before:]
        assert sorted(r.kind for r in rows) == ["command"] * len(sent) + ["report"] * len(sent)
        assert KEY.encode() not in b"".join(r.payload for r in rows)
        audit = http.get("/v1/lines/demo/audit", headers={"X-API-Key": KEY}).json()
        assert {e["command_id"] for e in audit} >= {r.command_id for r in sent}
        assert job_of(http, job.id).applied == applied
        # applying again sends nothing: every unit is desired at the proposal already
        again = OptimiseApplied.model_validate(
            http.post(f"{URL}/{job.id}/apply", headers={"X-API-Key": KEY}).json())
        assert again.sent == 0 and {r.outcome for r in again.lubricators} == {"unchanged"}


def test_an_api_process_over_zenoh_runs_and_applies_a_job(served: Served) -> None:
    daemon, _, _ = served
    port = daemon.settings.zenoh.listen[0].rsplit(":", 1)[1]
    proc = start_cli(["api", "--connect", f"tcp/127.0.0.1:{port}", "--config", "demo",
                      "--no-multicast", "--http", "127.0.0.1:0"],
                     {"LUBTWIN_COMMAND_KEY": KEY, "LUBTWIN_API_OPTIMISE_PROCESSES": "1"})
    try:
        with httpx2.Client(base_url=url_from(proc, "serving"), timeout=30.0) as http:
            wait_for(lambda: http.get("/ready").json()["ready"], what="the API process ready")
            job = start(http, SHORT)  # the state copy and the commands go over Zenoh
            done = wait_status(http, job.id, {"done", "failed", "cancelled"})
            assert done.status == "done" and done.result is not None, done.error
            assert done.result.seq == daemon.lines["demo"].handler.seq  # the live state's copy
            got = http.post(f"{URL}/{job.id}/apply", headers={"X-API-Key": KEY})
            assert got.status_code == 200, got.text
            proposals = {p.id: p.proposed for p in done.result.lubricators}

            def in_effect() -> bool:
                settings = daemon.read("demo", lambda h: dict(h.model.settings))
                return all((settings[k].controller, settings[k].enabled) ==
                           (p.controller, p.enabled) for k, p in proposals.items())

            wait_for(in_effect, timeout=20.0, what="the proposal in effect, sent over Zenoh")
        assert "stopped" in stop_cli(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

BAD_BODIES: list[tuple[Any, str]] = [
    ({}, "horizon: required but missing"),
    ({"horizon": {"type": "hours"}}, "horizon.hours: required but missing"),
    ({"horizon": {"type": "hours", "hours": 0}}, "horizon.hours: expected a number > 0"),
    ({"horizon": {"type": "hours", "hours": -3}}, "horizon.hours: expected a number > 0"),
    ({"horizon": {"type": "hours", "hours": "six"}}, "horizon.hours: expected a number"),
    ({"horizon": {"type": "hours", "hours": 400}}, "horizon.hours: expected a number > 0 and <= 336"),
    ({"horizon": {"type": "hours", "hours": 100}}, "longer than this server optimises (at most 48 h"),
    ({"horizon": {"type": "trains", "trains": 3}},
     "horizon.type: expected one of 'hours', 'day', got 'trains'"),
    ({"horizon": {"type": "day", "day": "../../etc/passwd"}}, "horizon.day: expected a string"),
    ({"horizon": {"type": "day", "day": "no-such-day"}}, "no recorded day 'no-such-day'"),
    ({"horizon": {"type": "hours", "hours": 1}, "extra": 1}, "extra: unknown field"),
    ({"horizon": {"type": "hours", "hours": 1}, "targets": {"nope": 1}}, "targets.nope: unknown field"),
    ({"horizon": {"type": "hours", "hours": 1}, "targets": {"adhesion_min_mu": 3}},
     "targets.adhesion_min_mu: expected a number 0..1"),
    ({"horizon": {"type": "hours", "hours": 1}, "targets": {"flange": [{"mu_max": -1}]}},
     "targets.flange.0.mu_max: expected a number"),
    ({"horizon": {"type": "hours", "hours": 1}, "targets": {"lubricators": {"L9": {"fixed": True}}}},
     "targets.lubricators: unknown lubricators ['L9']"),
    ({"horizon": {"type": "hours", "hours": 1}, "targets": {"curves": {"T1/C99": {"skip": True}}}},
     "targets.curves: unknown curves ['T1/C99']"),
    ([1, 2], "expected a JSON object"),
    ("hours", "expected a JSON object"),
]


def test_bad_requests_get_clear_errors_and_no_5xx(served: Served) -> None:
    _, server, _ = served
    with httpx2.Client(base_url=server.url, timeout=30.0) as http:
        for body, words in BAD_BODIES:
            got = http.post(URL, json=body)
            assert got.status_code == 422, (body, got.text)
            assert words in got.json()["error"]["message"], (body, got.json())
        json_type = {"content-type": "application/json"}
        assert http.post(URL, content=b"{not json", headers=json_type).status_code == 422
        for number in (b"NaN", b"Infinity", b"-Infinity"):  # Python's JSON reads them: refused
            body = b'{"horizon": {"type": "hours", "hours": ' + number + b"}}"
            got = http.post(URL, content=body, headers=json_type)
            assert got.status_code == 422 and "horizon.hours" in got.json()["error"]["message"]
        unknown = "0" * 32
        for method, path in (("GET", f"{URL}/{unknown}"), ("DELETE", f"{URL}/{unknown}"),
                             ("POST", f"{URL}/{unknown}/apply")):
            got = http.request(method, path, headers={"X-API-Key": KEY})
            assert got.status_code == 404 and f"no job '{unknown}'" in got.json()["error"]["message"]
        for method, path in (("GET", f"{URL}/abc"), ("DELETE", f"{URL}/{'Z' * 32}"),
                             ("POST", f"{URL}/abc/apply")):
            got = http.request(method, path)
            assert got.status_code == 422 and "job: expected a string" in got.json()["error"]["message"]
        nowhere = http.post("/v1/lines/nope/optimise", json=SHORT)
        assert nowhere.status_code == 404 and "unknown line 'nope'" in nowhere.json()["error"]["message"]
        assert http.get("/v1/lines/nope/optimise").status_code == 404
        assert http.get(URL).json() == []  # nothing above started a job


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=4),
    max_leaves=12,
)
HORIZONS = st.fixed_dictionaries({"type": st.sampled_from(["hours", "day", "trains", ""])},
                                 optional={"hours": JSON_VALUES, "day": JSON_VALUES})
BODIES = st.one_of(
    JSON_VALUES,
    st.fixed_dictionaries({"horizon": HORIZONS}, optional={"targets": JSON_VALUES, "x": JSON_VALUES}),
)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(body=BODIES, job=st.text(max_size=40))
def test_no_body_or_job_id_gives_a_5xx(served: Served, body: Any, job: str) -> None:
    _, server, _ = served
    with httpx2.Client(base_url=server.url, timeout=30.0) as http:
        got = http.post(URL, json=body)
        assert got.status_code in (202, 422, 429), got.text
        if got.status_code == 202:  # a valid one: not left running
            http.delete(f"{URL}/{got.json()['id']}")
        else:
            assert got.json()["error"]["message"]
        quoted = quote(job, safe="")
        for method, path in (("GET", f"{URL}/{quoted}"), ("DELETE", f"{URL}/{quoted}"),
                             ("POST", f"{URL}/{quoted}/apply")):
            answer = http.request(method, path)
            assert answer.status_code < 500, (method, path, answer.text)


# ----- the job runner on its own (plain work functions, no server) ------------------------------


class Answer(BaseModel):
    value: int


def wait_job(runner: JobRunner, job_id: str, statuses: set[str]) -> Job:
    found: list[Job] = []

    def reached() -> bool:
        found.append(runner.get("L", job_id))
        return found[-1].status in statuses

    wait_for(reached, what=f"job {job_id} to be {statuses}")
    return found[-1]


def test_the_runner_keeps_a_bounded_number_of_finished_jobs_for_a_bounded_time() -> None:
    now = [1000.0]
    runner = JobRunner(queue_per_line=5, keep_jobs=2, keep_s=60.0, clock=lambda: now[0])
    ids = [runner.submit("L", lambda _, k=k: Answer(value=k)).id for k in range(3)]
    for job_id in ids[1:]:
        assert wait_job(runner, job_id, {"done"}).result == Answer(value=ids.index(job_id))
    with pytest.raises(UnknownJob, match="no job"):
        runner.get("L", ids[0])  # the oldest of three finished is forgotten
    assert [j.id for j in runner.jobs("L")] == ids[:0:-1]  # newest first
    now[0] += 61.0
    assert runner.jobs("L") == []  # and all of them after keep_s
    runner.close()


def test_the_runner_reports_progress_failures_and_frees_the_line() -> None:
    runner = JobRunner(queue_per_line=2)
    release = threading.Event()

    def slow(context: JobContext) -> Answer:
        context.progress(0.5, "half")
        context.progress(0.2, "back?")  # progress never goes backwards
        context.progress(float("nan"), "nan")
        release.wait(10.0)
        return Answer(value=1)

    def broken(context: JobContext) -> Answer:
        raise RuntimeError("the search broke")

    def refused(context: JobContext) -> Answer:
        raise JobFailed("nothing to optimise: " + "x" * 1000)

    first = runner.submit("L", slow)
    second = runner.submit("L", broken)
    third = runner.submit("L", refused)
    assert runner.get("L", third.id).queue_position == 2
    wait_for(lambda: runner.get("L", first.id).message == "nan", what="the reports")
    assert runner.get("L", first.id).progress == 0.5
    with pytest.raises(QueueFull) as full:
        runner.submit("L", slow)
    assert full.value.retry_after_s >= 1
    other = runner.submit("M", lambda _: Answer(value=2))  # lines run side by side
    assert wait_job(runner, first.id, {"running"}).status == "running"
    assert runner.get("M", other.id).status in ("queued", "running", "done")
    release.set()
    failed = wait_job(runner, second.id, {"failed"})
    assert failed.error == "RuntimeError: the search broke" and failed.result is None
    plain = wait_job(runner, third.id, {"failed"})
    assert plain.error is not None and plain.error.startswith("nothing to optimise")
    assert len(plain.error) <= MAX_MESSAGE
    with pytest.raises(JobFinished, match="already failed"):
        runner.cancel("L", third.id)
    runner.close()


def test_closing_the_runner_cancels_what_waits_and_runs() -> None:
    runner = JobRunner(queue_per_line=1)

    def until_cancelled(context: JobContext) -> Answer:
        context.cancel.wait(10.0)
        raise JobCancelled

    running = runner.submit("L", until_cancelled)
    waiting = runner.submit("L", until_cancelled)
    wait_job(runner, running.id, {"running"})
    runner.close(timeout_s=10.0)
    assert runner.get("L", running.id).status == "cancelled"
    assert runner.get("L", waiting.id).status == "cancelled"
    assert runner.get("L", waiting.id).started_at is None
    with pytest.raises(RunnerClosed):
        runner.submit("L", until_cancelled)
