"""Desired and reported settings end to end: a real daemon, real Zenoh, the reference gateway.

A command becomes a desired setting on ``device/<id>/settings``; only the unit's report on
``device/<id>/reported`` changes what the model runs. Figures are worked out by hand from the
demo config (T1-C4-1: pulses of 1.4 cm³ of grease of 0.9 g/cm³, 2 pulses every 3 trains).
"""

import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from pydantic import SecretStr

from schemas.events import Ack, DesiredSettings, ErrorReport, ReportedSettings
from schemas.loading import load_line
from services.bus.auth import sign_text
from services.bus.client import NoAnswer, StateSnapshot, TwinClient
from services.core.inputs import passage_event
from services.core.state_codec import restore_handler
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from services.log.layout import day_files
from services.log.reader import read_day
from services.tools.gateway import SimulatedGateway
from services.tools.replay.offline import replay_offline
from tests.services.daemon.test_crash import end, start_daemon
from tests.services.demo_day import DEMO_DAY, daemon_line, demo_line
from tests.services.faults.common import reference
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.traffic import passages_for_day

KEY = "device-key-Vq3xM9bT7kLw2ZpR8yN4cHs6JdF1aGe0"
NS = 1_000_000_000
BLOCK = zenoh.CongestionControl.BLOCK
GRAMS_PER_PULSE = 1.4 * 0.9  # the demo pump: cm³ per pulse × g/cm³ (configs/lines/demo.yaml)
T1_PASSAGES = [p for p in passages_for_day(demo_line(), DEMO_DAY) if p.track == "T1"]
T0 = T1_PASSAGES[0].entry_time_ns - 600 * NS  # the commands' time: before the first train


@pytest.fixture
def running(tmp_path: Path) -> Iterator[tuple[Daemon, zenoh.Session]]:
    port = free_port()
    settings = DaemonSettings(
        state_dir=tmp_path / "state", zenoh=listen_settings(port), command_key=KEY,
        confirm_timeout_s=60.0,
    )
    daemon = Daemon(settings, [load_line("demo")])
    daemon.start()
    session = zenoh.open(client_config(port))
    try:
        yield daemon, session
    finally:
        session.close()
        daemon.stop()


def subscribe(session: zenoh.Session, key: str) -> Collector:
    collector = Collector()
    session.declare_subscriber(key, collector)
    return collector


def command(session: zenoh.Session, **body: Any) -> dict[str, Any]:
    payload = sign_text(json.dumps({"time_ns": T0, **body}), line="demo", kid="default",
                        key=SecretStr(KEY))
    return TwinClient(session, "demo").command(payload, 10.0)


def acks_of(acks: Collector, kind: str) -> list[Ack]:
    return [Ack.model_validate(a) for a in acks.json() if a["kind"] == kind]


def test_a_command_is_desired_until_the_unit_reports_it_then_the_model_runs_it(
    running: tuple[Daemon, zenoh.Session],
) -> None:
    daemon, session = running
    handler = daemon.lines["demo"].handler
    desired = subscribe(session, "lubtwin/demo/device/*/settings")
    acks = subscribe(session, "lubtwin/demo/acks")
    gateway = SimulatedGateway(session, "demo", ["T1-C4-1"], delay_s=1.5).start()
    try:
        answer = command(session, command_id="cmd-4x1", lubricator="T1-C4-1",
                         controller={"type": "pulses", "pulses": 4, "every_n_trains": 1})
        assert answer["accepted"] is True
        wait_for(lambda: desired.count() == 1, what="the desired setting on the southbound key")
        key, payload, _ = desired.samples[0]
        assert key == "lubtwin/demo/device/T1-C4-1/settings"
        sent = DesiredSettings.model_validate_json(payload)
        assert (sent.command_id, sent.time_ns, sent.enabled) == ("cmd-4x1", T0, True)
        assert sent.controller.model_dump() == {
            "type": "pulses", "pulses": 4, "every_n_trains": 1, "pulse_volume_cm3": 1.4,
            "grease_density_g_cm3": 0.9,
        }
        # not in effect before the unit reports (the gateway waits 1.5 s)
        assert daemon.read("demo", lambda h: h.model.settings["T1-C4-1"].controller.pulses) == 2  # type: ignore[union-attr]
        wait_for(lambda: acks_of(acks, "report") != [], what="the report's ack")
        assert acks_of(acks, "report")[0].event_id == "reported:cmd-4x1"
        state = daemon.read("demo", lambda h: h.lubricator_settings()["T1-C4-1"])
        assert state["desired"] is None and state["pending"] == 0
        assert state["reported"]["command_id"] == "cmd-4x1"  # type: ignore[index]
        assert state["reported"]["time_ns"] == T0 + int(1.5 * NS)  # type: ignore[index]
        # the next passage runs the reported settings: 4 pulses on every train
        passage = T1_PASSAGES[0]
        shot = {"event_id": "d-1", "time_ns": passage.exit_time_ns, "lubricator": "T1-C4-1",
                "pulses": 4, "train_id": passage.train_id}
        session.put("lubtwin/demo/events/dispense", json.dumps(shot), congestion_control=BLOCK)
        session.put("lubtwin/demo/events/passage", passage_event(passage).model_dump_json(),
                    congestion_control=BLOCK)
        wait_for(lambda: len(acks_of(acks, "passage")) == 1, what="the passage's ack")
        health = daemon.read("demo", lambda h: h.lubricator_health()["T1-C4-1"])
        assert health["expected_g"] == pytest.approx(4 * GRAMS_PER_PULSE)  # set to fire now
        assert health["reported_g"] == pytest.approx(4 * GRAMS_PER_PULSE)
        assert health["status"] == "ok"
        rows = [r.kind for r in daemon.journal.entries_after("demo", 0)]
        assert rows == ["command", "report", "dispense", "passage"]
        assert handler.counters.accepted == 4
    finally:
        gateway.stop()


def test_a_unit_that_never_confirms_is_flagged_and_the_model_keeps_its_settings(
    running: tuple[Daemon, zenoh.Session],
) -> None:
    daemon, session = running
    summaries = subscribe(session, "lubtwin/demo/summary")
    acks = subscribe(session, "lubtwin/demo/acks")
    gateway = SimulatedGateway(session, "demo", ["T1-C4-1", "T1-C5-1"], refuse=["T1-C5-1"]).start()
    try:
        assert command(session, command_id="off-1", lubricator="T1-C5-1", enabled=False)["accepted"]
        wait_for(lambda: len(gateway.stats.refused) == 1, what="the refusing unit to hear it")
        wait_for(lambda: summaries.count() >= 1, what="a summary after the command")
        first = summaries.json()[-1]["settings"]["T1-C5-1"]
        assert first["pending"] == 1 and first["unconfirmed"] is False
        assert first["desired"]["enabled"] is False and first["reported"]["enabled"] is True
        # event time moves on: a passage 61 s after the command, past the 60 s confirm timeout
        late = T1_PASSAGES[0]
        assert late.exit_time_ns > T0 + 61 * NS  # T0 is 600 s before the first train
        session.put("lubtwin/demo/events/passage", passage_event(late).model_dump_json(),
                    congestion_control=BLOCK)
        wait_for(lambda: len(acks_of(acks, "passage")) == 1, what="the passage's ack")
        wait_for(lambda: summaries.json()[-1]["seq"] == 2, what="the summary after the passage")
        flagged = summaries.json()[-1]["settings"]["T1-C5-1"]
        assert flagged["unconfirmed"] is True and flagged["pending"] == 1
        assert summaries.json()[-1]["settings"]["T1-C4-1"]["unconfirmed"] is False
        assert daemon.read("demo", lambda h: h.model.settings["T1-C5-1"].enabled) is True
        assert daemon.read("demo", lambda h: h.lubricator_health()["T1-C5-1"]["status"]) != "disabled"
    finally:
        gateway.stop()


def test_a_gateway_that_starts_late_applies_what_is_still_desired(
    running: tuple[Daemon, zenoh.Session],
) -> None:
    daemon, session = running
    acks = subscribe(session, "lubtwin/demo/acks")
    for n, pulses in enumerate((3, 6)):  # two changes while no gateway listens
        assert command(session, command_id=f"early-{n}", lubricator="T1-C4-1",
                       controller={"type": "pulses", "pulses": pulses, "every_n_trains": 1})["accepted"]
    assert daemon.read("demo", lambda h: h.lubricator_settings()["T1-C4-1"]["pending"]) == 2
    gateway = SimulatedGateway(session, "demo", ["T1-C4-1", "T1-C5-1"]).start()
    try:
        wait_for(lambda: acks_of(acks, "report") != [], what="the late gateway's report")
        assert [r.command_id for r in gateway.stats.reported] == ["early-1"]  # the newest only
        state = daemon.read("demo", lambda h: h.lubricator_settings()["T1-C4-1"])
        assert state["pending"] == 0 and state["reported"]["command_id"] == "early-1"  # type: ignore[index]
        assert daemon.read("demo", lambda h: h.model.settings["T1-C4-1"].controller.pulses) == 6  # type: ignore[union-attr]
    finally:
        gateway.stop()


def test_reports_of_unknown_units_or_commands_never_desired_are_rejected_on_errors(
    running: tuple[Daemon, zenoh.Session],
) -> None:
    daemon, session = running
    errors = subscribe(session, "lubtwin/demo/errors")
    report = {"command_id": "never", "lubricator": "T1-C4-1", "enabled": True, "time_ns": T0,
              "controller": {"type": "pulses", "pulses": 9, "every_n_trains": 1}}
    session.put("lubtwin/demo/device/T1-C4-1/reported", json.dumps(report), congestion_control=BLOCK)
    session.put("lubtwin/demo/device/L99/reported", json.dumps({**report, "lubricator": "L99"}),
                congestion_control=BLOCK)
    session.put("lubtwin/demo/device/T1-C5-1/reported", json.dumps(report), congestion_control=BLOCK)
    session.put("lubtwin/demo/device/T1-C4-1/reported", b'{"command_id": "x"}', congestion_control=BLOCK)
    wait_for(lambda: errors.count() == 4, what="four error reports")
    reasons = [ErrorReport.model_validate(e).reason for e in errors.json()]
    assert "names command 'never', which is no desired setting of it" in reasons[0]
    assert "waiting: none" in reasons[0]
    assert "unknown lubricator 'L99'" in reasons[1]
    assert "arrived on lubtwin/demo/device/T1-C5-1/reported" in reasons[2]
    assert "invalid report event" in reasons[3] and "lubricator: Field required" in reasons[3]
    assert daemon.read("demo", lambda h: h.model.settings["T1-C4-1"].controller.pulses) == 2  # type: ignore[union-attr]
    assert list(daemon.journal.entries_after("demo", 0)) == []


def command_when_served(client: TwinClient, payload: bytes, within_s: float = 30.0) -> dict[str, Any]:
    """The daemon's answer to a command, asked again until a just-started daemon's queryable
    has reached this session (slow under load); the same command id is taken once."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            return client.command(payload, 5.0)
        except NoAnswer:
            if time.monotonic() > deadline:
                raise


def snapshot_when_served(client: TwinClient, within_s: float = 30.0) -> StateSnapshot:
    """The daemon's exact state, asked again until a just-started daemon's token and queryable
    have reached this session: "ready" is printed once they are declared, and Zenoh carries
    declarations to the other sessions a moment later (slow under load; CI saw None once)."""
    deadline = time.monotonic() + within_s
    while (snap := client.snapshot(2.0)) is None:
        assert time.monotonic() < deadline, f"no snapshot answered within {within_s:g} s"
        time.sleep(0.1)
    return snap


def test_a_crash_between_desired_and_reported_recovers_both_exactly(tmp_path: Path) -> None:
    port = free_port()
    conf = listen_settings(port).zenoh_config()
    state = tmp_path / "state"
    env = {"LUBTWIN_COMMAND_KEY": KEY}
    with zenoh.open(conf) as session:
        acks = subscribe(session, "lubtwin/demo/acks")
        client = TwinClient(session, "demo")
        proc = start_daemon(port, state, env)
        try:
            body = {"command_id": "c-crash", "lubricator": "T1-C4-1", "time_ns": T0,
                    "controller": {"type": "pulses", "pulses": 3, "every_n_trains": 1}}
            assert command_when_served(client, sign_text(
                json.dumps(body), line="demo", kid="default", key=SecretStr(KEY)))[
                "accepted"]
            end(proc, signal.SIGKILL)  # desired, journaled, no report yet
            proc = start_daemon(port, state, env)
            snap = snapshot_when_served(client)
            after_crash = restore_handler(daemon_line(), snap.data)
            command_only = reference([("command", "c-crash", json.dumps(body).encode())])
            assert snap.data == command_only.snapshot()  # the desired setting, exactly
            assert after_crash.lubricator_settings()["T1-C4-1"]["pending"] == 1
            assert after_crash.model.settings["T1-C4-1"].controller.pulses == 2  # type: ignore[union-attr]
            # a gateway that starts while no daemon is up finds nothing to do; the next daemon
            # sends what is still desired again at its start, and the gateway answers that
            end(proc, signal.SIGKILL)
            gateway = SimulatedGateway(session, "demo", ["T1-C4-1"]).start()
            assert gateway.stats.received == 0
            proc = start_daemon(port, state, env)
            wait_for(lambda: acks_of(acks, "report") != [], what="the report of the re-sent setting")
            gateway.stop()
            end(proc, signal.SIGKILL)  # reported, journaled
            proc = start_daemon(port, state, env)
            snap = snapshot_when_served(client)
            sent = after_crash.device.pending["T1-C4-1"][0].controller
            report = ReportedSettings(command_id="c-crash", lubricator="T1-C4-1", time_ns=T0,
                                      enabled=True, controller=sent)
            both = reference([("command", "c-crash", json.dumps(body).encode()),
                              ("report", "reported:c-crash", report.model_dump_json().encode())])
            assert snap.data == both.snapshot()  # desired done, reported in use, exactly
            restored = restore_handler(daemon_line(), snap.data)
            assert restored.model.settings["T1-C4-1"].controller.pulses == 3  # type: ignore[union-attr]
            assert restored.lubricator_settings()["T1-C4-1"]["reported"]["command_id"] == "c-crash"  # type: ignore[index]
            end(proc, signal.SIGTERM)
        finally:
            if proc.poll() is None:  # a failure above must not leave a daemon running
                end(proc, signal.SIGKILL)


def test_the_day_log_holds_desired_and_reported_and_replays_to_the_same_state(
    tmp_path: Path,
) -> None:
    port = free_port()
    settings = DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(port),
                              command_key=KEY)
    daemon = Daemon(settings, [load_line("demo")])
    daemon.start()
    try:
        with zenoh.open(client_config(port)) as session:
            acks = subscribe(session, "lubtwin/demo/acks")
            gateway = SimulatedGateway(session, "demo", ["T1-C4-1"]).start()
            assert command(session, command_id="log-1", lubricator="T1-C4-1",
                           controller={"type": "pulses", "pulses": 5, "every_n_trains": 2})["accepted"]
            wait_for(lambda: acks_of(acks, "report") != [], what="the report's ack")
            session.put("lubtwin/demo/events/passage",
                        passage_event(T1_PASSAGES[0]).model_dump_json(), congestion_control=BLOCK)
            wait_for(lambda: acks_of(acks, "passage") != [], what="the passage's ack")
            gateway.stop()
    finally:
        daemon.stop()
    live = daemon.lines["demo"].handler.snapshot()
    (path,) = day_files(settings.mcap_dir, "demo")
    day = read_day(path)
    assert [r.kind for r in day.inputs()] == ["command", "report", "passage"]
    desired = [o for o in day.outputs() if o.topic == "lubtwin/demo/device/T1-C4-1/settings"]
    assert [DesiredSettings.model_validate_json(o.payload).command_id for o in desired] == ["log-1"]
    run = replay_offline(day)  # what `lubtwin replay --offline` does
    replayed = run.handler
    assert dict(run.inputs) == {"command": 1, "report": 1, "passage": 1}
    assert replayed.snapshot() == live
    assert replayed.model.settings["T1-C4-1"].controller.pulses == 5  # type: ignore[union-attr]
