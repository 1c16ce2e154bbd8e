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

import pytest
import zenoh
from mcap.reader import make_reader

from schemas.events import Ack
from schemas.loading import load_line
from schemas.measurements import EnergyAttributionReport, Residual, ResidualsState
from services.bus.settings import ZenohSettings
from services.core.handler import TwinHandler
from services.core.state_codec import restore_handler
from services.core.summaries import residuals_by_curve
from services.daemon.daemon import Daemon, residual_query
from services.daemon.journal import Journal
from services.daemon.settings import DaemonSettings
from services.log.export import export_day
from services.log.layout import day_files
from services.log.reader import read_day
from services.tools.replay.bus import replay_to_bus
from services.tools.replay.offline import replay_offline
from services.tools.replay.outputs import day_totals
from tests.services.core.test_measurements import reading
from tests.services.daemon.test_crash import end, start_daemon
from tests.services.demo_day import controlled_day, demo_line, event_stream
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.ensemble import with_members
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


def energy_payload() -> bytes:
    """An on-board energy reading of T1's newest train over 200-1400 m, a minute before its
    exit (inside the daemon's 120 s reorder window: its passage is still in the history)."""
    groups, _ = controlled_day(N_PASSAGES)
    train = [p for p, _ in groups if p.track == "T1"][-1]
    return json.dumps({
        "kind": "energy", "event_id": "energy-1", "time_ns": train.exit_time_ns - 60 * 10**9,
        "track": "T1", "train_id": train.train_id, "from_m": 200.0, "to_m": 1400.0,
        "mass_kg": 2.2e5, "mean_speed_m_s": 11.0, "gradient": 0.0, "frontal_area_m2": 9.0,
        "catenary_voltage_v": 1500.0, "current_a": 450.0,
    }).encode()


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
    line = LineModel(with_members(demo_line().config, None))  # as the daemon runs it (ensemble)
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
            energy = Collector()
            session.declare_subscriber("lubtwin/demo/energy", energy)
            time.sleep(0.2)
            put(session, "measurement", energy_payload())
            wait_for(lambda: energy.count() >= 1, what="the energy attribution")
            got = [Ack.model_validate(a) for a in acks.json()]
            assert [(a.event_id, a.kind) for a in got[-3:]] == [
                ("tribo-1", "measurement"), ("insp-1", "measurement"), ("energy-1", "measurement")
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
    [attributed] = ref.handle_raw("measurement", energy_payload()).energy
    assert EnergyAttributionReport.model_validate(energy.json()[0]) == attributed
    assert sum(attributed.per_curve_w.values()) == pytest.approx(attributed.p_rest_w)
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
    assert entries[-3:] == [("measurement", "lubtwin/demo/events/measurement")] * 3
    assert len(entries) == len(event_stream(N_PASSAGES)) + 3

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
    assert [r.kind for r in log.inputs()].count("measurement") == 4  # the refused one too
    assert mcap.schemas[by_topic["lubtwin/demo/energy"].schema_id].name == (
        "lubtwin.EnergyAttributionReport"
    )
    logged = [Residual.model_validate_json(r.payload) for r in log.outputs()
              if r.topic == "lubtwin/demo/residuals"]
    assert logged == live
    tables = export_day(path, tmp_path / "export", "csv", channels=["lubtwin/demo/residuals"])
    rows = tables["residuals"].read_text().splitlines()
    assert len(rows) == 3 and "normalised" in rows[0]  # a header and a row per residual

    # replayed offline: the same residuals, in the day's totals
    run = replay_offline(log)
    assert run.handler.residuals.residuals == ref.residuals.residuals
    assert run.handler.energy == ref.energy
    assert day_totals(run)["residuals"] == residuals_by_curve(ref)

    # replayed onto the bus into another daemon: acked like every event, the same residuals
    port = free_port()
    target = Daemon(DaemonSettings(state_dir=tmp_path / "replay", zenoh=listen_settings(port)),
                    [line.config.model_copy(update={"id": "demo-replay"})])
    target.start()
    try:
        with zenoh.open(client_config(port)) as bus:
            report = replay_to_bus(log, bus, as_line="demo-replay", speed=None)
        assert report.sent["measurement"] == 4 and report.errors == 1  # the off-track one
        replayed = target.lines["demo-replay"].handler.residuals.residuals
        assert {k: r.model_copy(update={"line": "demo"}) for k, r in replayed.items()} == (
            ref.residuals.residuals
        )
    finally:
        target.stop()


def send_until_acked(
    session: zenoh.Session, acks: Collector, kind: str, event_id: str, payload: bytes,
    timeout_s: float = 30.0,
) -> Ack:
    """Publish an event again every second until its ack comes (an at-least-once sender).

    A daemon that has just started may not have its subscription known to this session yet:
    a sample sent then reaches no one, as a real sender's would.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        seen = len(acks.json())
        put(session, kind, payload)
        until = time.monotonic() + 1.0
        while time.monotonic() < until:
            for body in acks.json()[seen:]:
                if body["event_id"] == event_id:
                    return Ack.model_validate(body)
            time.sleep(0.01)
    raise AssertionError(f"no ack of {event_id} within {timeout_s} s")


def test_sigkill_right_after_a_readings_ack_loses_nothing(tmp_path: Path) -> None:
    port = free_port()
    config = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    state_dir = tmp_path / "state"
    env = {"LUBTWIN_SNAPSHOT_EVERY": "7"}  # restarts load a snapshot and a journal tail
    with zenoh.open(config.zenoh_config()) as session:
        acks = Collector()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        proc = start_daemon(port, state_dir, env)
        try:
            for kind, event_id, payload in event_stream(N_PASSAGES):
                send_until_acked(session, acks, kind, event_id, payload)
            first, last = readings()
            send_until_acked(session, acks, "measurement", "tribo-1", first)
            ack = send_until_acked(session, acks, "measurement", "insp-1", last)
            assert not ack.duplicate
        finally:
            end(proc, signal.SIGKILL)  # right after the ack: the residual may not be out
        proc = start_daemon(port, state_dir, env)
        try:  # a sender that missed the ack sends it again: a duplicate
            assert send_until_acked(session, acks, "measurement", "insp-1", last).duplicate
            snapshot = [r.ok for r in session.get("lubtwin/demo/state/snapshot", timeout=10.0)
                        if r.ok][0].payload.to_bytes()
            answer = [r.ok for r in session.get("lubtwin/demo/state/residuals", timeout=10.0)
                      if r.ok][0].payload.to_bytes()
        finally:
            end(proc, signal.SIGTERM)
    line = LineModel(with_members(load_line("demo"), None))  # as the daemon runs it (ensemble)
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
