"""Field readings through a real daemon on Zenoh (issue 13, items 1-2).

A reading published on ``events/measurement`` is acked, its residual published on
``residuals``, journaled, logged to MCAP under its own kind (input) and the residual channel
(output), served by ``state/residuals`` and the summary, and replayed offline to the same
residuals. A daemon SIGKILLed right after a reading's ack restarts with the residuals and the
state of an uninterrupted run.
"""

import json
import signal
import time
from pathlib import Path

import zenoh
from mcap.reader import make_reader

from schemas.events import Ack
from schemas.loading import load_line
from schemas.measurements import Residual, ResidualsState
from services.bus.settings import ZenohSettings
from services.core.handler import TwinHandler
from services.core.state_codec import restore_handler
from services.core.summaries import residuals_by_curve
from services.daemon.daemon import Daemon, residual_query
from services.daemon.journal import Journal
from services.daemon.settings import DaemonSettings
from services.log.layout import day_files
from services.log.reader import read_day
from services.tools.replay.offline import replay_offline
from services.tools.replay.outputs import day_totals
from tests.services.core.test_measurements import reading
from tests.services.daemon.test_crash import end, start_daemon
from tests.services.demo_day import controlled_day, demo_line, event_stream
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.line_model import LineModel
from twin.model import TwinModel

BLOCK = zenoh.CongestionControl.BLOCK
N_PASSAGES = 20


def reading_time() -> int:
    """A time between T1's seventh and eighth passage (ns)."""
    groups, _ = controlled_day(N_PASSAGES)
    t1 = [p.exit_time_ns for p, _ in groups if p.track == "T1"]
    return (t1[6] + t1[7]) // 2


def readings() -> list[bytes]:
    """A tribometer reading on curve 2 (324.5 m, T1) and a film inspection over a span."""
    at = reading_time()
    inspection = json.dumps({
        "kind": "inspection", "event_id": "insp-1", "time_ns": at + 10**9, "track": "T1",
        "rail": "right", "from_m": 300.0, "to_m": 340.5, "interface": "gauge_face",
        "film_class": "normal", "inspector": "team-a",
    }).encode()
    return [reading(at, 324.5), inspection]


def put(session: zenoh.Session, kind: str, payload: bytes) -> None:
    session.put(f"lubtwin/demo/events/{kind}", payload, congestion_control=BLOCK)


def reference(line: LineModel) -> TwinHandler:
    """The uninterrupted run: every passage, then the readings, in one handler."""
    h = TwinHandler(TwinModel(line))
    for kind, _, payload in event_stream(N_PASSAGES):
        assert h.handle_raw(kind, payload).accepted  # type: ignore[arg-type]
    for payload in readings():
        assert h.handle_raw("measurement", payload).accepted
    return h


def test_a_reading_through_the_daemon_is_acked_published_journaled_logged_and_replayed(
    tmp_path: Path,
) -> None:
    line = demo_line()
    port = free_port()
    settings = DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(port))
    daemon = Daemon(settings, [line.config])
    daemon.start()
    try:
        with zenoh.open(client_config(port)) as session:
            acks, residuals = Collector(), Collector()
            session.declare_subscriber("lubtwin/demo/acks", acks)
            session.declare_subscriber("lubtwin/demo/residuals", residuals)
            time.sleep(0.3)
            stream = event_stream(N_PASSAGES)
            for kind, _, payload in stream:
                put(session, kind, payload)
            wait_for(lambda: acks.count() >= len(stream), what="the events' acks")
            for n, payload in enumerate(readings(), start=1):
                put(session, "measurement", payload)
                wait_for(lambda n=n: residuals.count() >= n, what="the residual")
            bad = reading(reading_time(), 99_999.0, event_id="off-track")
            put(session, "measurement", bad)
            got = [Ack.model_validate(a) for a in acks.json()]
            assert [(a.event_id, a.kind) for a in got[-2:]] == [
                ("tribo-1", "measurement"), ("insp-1", "measurement")
            ]
            live = [Residual.model_validate(r) for r in residuals.json()]
            replies = [r.ok for r in session.get(
                "lubtwin/demo/state/residuals?track=T1;limit=1", timeout=10.0) if r.ok]
            assert len(replies) == 1
            state = ResidualsState.model_validate_json(replies[0].payload.to_bytes())
            [summary] = [r.ok for r in session.get("lubtwin/demo/state/summary", timeout=10.0)
                         if r.ok]
            summary_residuals = json.loads(summary.payload.to_bytes())["residuals"]
    finally:
        daemon.stop()
    ref = reference(line)
    expected = sorted(ref.residuals.residuals.values(), key=lambda r: r.time_ns)
    assert live == expected  # the same prediction, residual and seq as the one handler's
    assert live[0].curve == "C2" and live[0].quantity == "mu" and live[0].predicted < 0.45
    assert live[1].quantity == "film_g_per_m"
    assert state.kept == 2 and [r.event_id for r in state.residuals] == ["insp-1"]
    assert state.aggregates == ref.residuals.by_curve()
    assert summary_residuals == residuals_by_curve(ref)

    # journaled, in arrival order, with their kind (the off-track one was refused)
    journal = Journal(settings.state_dir / "journal.sqlite3")
    try:
        entries = [(e.kind, e.topic) for e in journal.entries_after("demo", 0)]
    finally:
        journal.close()
    assert entries[-2:] == [("measurement", "lubtwin/demo/events/measurement")] * 2
    assert len(entries) == len(event_stream(N_PASSAGES)) + 2

    # logged: the input channel of its kind, the residual output channel
    [path] = day_files(settings.mcap_dir, "demo")
    with path.open("rb") as f:
        mcap = make_reader(f).get_summary()
    assert mcap is not None
    by_topic = {c.topic: c for c in mcap.channels.values()}
    measured = by_topic["lubtwin/demo/events/measurement"]
    assert measured.metadata["kind"] == "measurement"
    assert mcap.schemas[measured.schema_id].name == "lubtwin.MeasurementEvent"
    out = by_topic["lubtwin/demo/residuals"]
    assert mcap.schemas[out.schema_id].name == "lubtwin.Residual"
    log = read_day(path)
    assert [r.kind for r in log.inputs()].count("measurement") == 3  # the refused one too
    logged = [Residual.model_validate_json(r.payload) for r in log.outputs()
              if r.topic == "lubtwin/demo/residuals"]
    assert logged == live

    # replayed offline: the same residuals, in the day's totals
    run = replay_offline(log)
    assert run.handler.residuals.residuals == ref.residuals.residuals
    assert day_totals(run)["residuals"] == residuals_by_curve(ref)


def test_sigkill_right_after_a_readings_ack_loses_nothing(tmp_path: Path) -> None:
    port = free_port()
    config = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    state_dir = tmp_path / "state"
    stream = event_stream(N_PASSAGES)
    with zenoh.open(config.zenoh_config()) as session:
        acks = Collector()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        proc = start_daemon(port, state_dir, {"LUBTWIN_SNAPSHOT_EVERY": "7"})
        try:
            for kind, _, payload in stream:
                put(session, kind, payload)
            wait_for(lambda: acks.count() >= len(stream), timeout=30.0, what="the events' acks")
            first, last = readings()
            put(session, "measurement", first)
            wait_for(lambda: acks.count() >= len(stream) + 1, what="the first reading's ack")
            put(session, "measurement", last)
            wait_for(lambda: acks.count() >= len(stream) + 2, what="the second reading's ack")
        finally:
            end(proc, signal.SIGKILL)  # right after the ack: the residual may not be out
        proc = start_daemon(port, state_dir, {"LUBTWIN_SNAPSHOT_EVERY": "7"})
        try:
            put(session, "measurement", last)  # a sender without the ack would send it again
            wait_for(lambda: acks.count() >= len(stream) + 3, what="the duplicate's ack")
            assert Ack.model_validate(acks.json()[-1]).duplicate
            snapshot = [r.ok for r in session.get("lubtwin/demo/state/snapshot", timeout=10.0)
                        if r.ok][0].payload.to_bytes()
            answer = [r.ok for r in session.get("lubtwin/demo/state/residuals", timeout=10.0)
                      if r.ok][0].payload.to_bytes()
        finally:
            end(proc, signal.SIGTERM)
    line = LineModel(load_line("demo"))
    crashed = restore_handler(line, snapshot)
    ref = reference(line)
    assert crashed.model.snapshot().to_bytes() == ref.model.snapshot().to_bytes()
    assert crashed.residuals.residuals == ref.residuals.residuals
    assert crashed.residuals.aggregates == ref.residuals.aggregates
    state = ResidualsState.model_validate_json(answer)
    assert state.aggregates == ref.residuals.by_curve() and state.kept == 2


def test_residual_query_parameters_are_bounded() -> None:
    assert residual_query("") == (None, 1000)
    assert residual_query("track=T1;limit=5") == ("T1", 5)
    assert residual_query("limit=99999999") == (None, 1000)
    assert residual_query("limit=-3;track=" + "x" * 65 + ";other=1") == (None, 1000)
