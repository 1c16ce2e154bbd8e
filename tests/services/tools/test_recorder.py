"""The recorder on real Zenoh sessions (loopback, no multicast) beside an in-process daemon."""

import datetime as dt
import json
import threading
import time
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import zenoh

from schemas.events import ErrorReport
from schemas.loading import load_line
from services.cli.main import main
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from services.log.layout import day_files
from services.log.reader import DayLog, read_day
from services.tools.recorder import Recorder, RecorderError
from services.tools.replay.bus import replay_to_bus
from services.tools.replay.day import open_day
from services.tools.replay.offline import replay_offline
from services.tools.traffic_day import TrafficDay, generate_day, write_traffic_day
from tests.services.zenoh_util import client_config, free_port, listen_settings, wait_for
from twin.line_model import LineModel

DAY = dt.date(2026, 12, 14)


@cache
def line() -> LineModel:
    return LineModel(load_line("demo"))


@cache
def first_day() -> TrafficDay:
    return generate_day(line(), DAY, seed=21, hours=(dt.time(4, 30), dt.time(5, 30)))


def state_of(day: DayLog) -> bytes:
    """The model state (rails, counters, settings) a file replays to, line id aside."""
    run = replay_offline(day)
    return run.handler.model.snapshot().to_bytes()


def test_records_service_days_each_starting_from_the_twins_state(tmp_path: Path) -> None:
    port = free_port()
    # no assimilation ensemble: the generated days replay offline without one (their config)
    daemon = Daemon(DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(port),
                                   mcap_log=False, ensemble_members=0), [load_line("demo")])
    daemon.start()
    try:
        with zenoh.open(client_config(port)) as rec_session, zenoh.open(client_config(port)) as sender:
            recorder = Recorder(rec_session, load_line("demo"), tmp_path / "rec",
                                snapshot_refresh_s=0.0).start()
            # the next day's morning, continuing from the state after the first
            day1_path = write_traffic_day(first_day(), tmp_path / "day1.mcap")
            end_of_day1 = replay_offline(open_day(day1_path)).handler
            second = generate_day(line(), DAY + dt.timedelta(days=1), seed=22, state=end_of_day1,
                                  hours=(dt.time(4, 30), dt.time(5, 0)))
            day2_path = write_traffic_day(second, tmp_path / "day2.mcap")
            for path in (day1_path, day2_path):
                report = replay_to_bus(open_day(path), sender, speed=None)
                assert report.acks == report.events_sent > 0
            n_events = len(first_day().inputs) + len(second.inputs)
            wait_for(lambda: sum(recorder.stats.inputs.values()) >= n_events, what="all recorded")
            wait_for(recorder.idle.is_set, what="the recorder to write everything")
            stats = recorder.stop()
        live = daemon.read("demo", lambda h: h.model.snapshot().to_bytes())
    finally:
        daemon.stop()
    files = day_files(tmp_path / "rec", "demo")
    assert [f.name for f in files] == ["demo-2026-12-14.mcap", "demo-2026-12-15.mcap"]
    assert stats.files == files and stats.inputs["passage"] > 0 and stats.snapshots == 2
    one, two = read_day(files[0]), read_day(files[1])
    assert one.config() == line().config and two.config() == line().config
    assert one.snapshot is not None and one.snapshot.seq == 0  # the daemon was empty
    # asked for in the pause between the days: (normally exactly) the state after day one
    assert two.snapshot is not None and two.snapshot.seq >= len(first_day().inputs)
    # recorded payloads are the sent ones, in order
    assert [r.payload for r in one.inputs()] == [r.payload for r in first_day().inputs]
    assert [r.payload for r in two.inputs()] == [r.payload for r in second.inputs]
    # day one replays to the state the second file starts from, day two to the daemon's state
    assert state_of(one) == replay_offline(open_day(day1_path)).handler.model.snapshot().to_bytes()
    assert state_of(two) == live


def test_without_a_twin_files_have_no_snapshot_and_rotate_by_size(tmp_path: Path) -> None:
    port = free_port()
    listen = client_config(port)
    listen.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    listen.insert_json5("connect/endpoints", "[]")
    with zenoh.open(listen) as rec_session, zenoh.open(client_config(port)) as sender:
        recorder = Recorder(rec_session, load_line("demo"), tmp_path, line="demo-rec",
                            max_bytes=16 * 1024, snapshot_timeout_s=0.2,
                            flush_interval_s=0.0).start()
        day = open_day(write_traffic_day(first_day(), tmp_path / "day.mcap"))
        time.sleep(0.3)  # the recorder's subscription reaches the sender
        report = replay_to_bus(day, sender, as_line="demo-rec", speed=None, wait_for_acks=False)
        sender.put("lubtwin/demo-rec/events/passage", b"{broken",
                   congestion_control=zenoh.CongestionControl.BLOCK)
        n = report.events_sent + 1
        wait_for(lambda: sum(recorder.stats.inputs.values()) >= n, what="all recorded")
        stats = recorder.stop()
    files = day_files(tmp_path, "demo-rec")
    assert len(files) >= 2 and files[1].name == "demo-rec-2026-12-14.2.mcap"
    assert stats.snapshots == 0
    logs = [read_day(f) for f in files]
    assert all(log.snapshot is None for log in logs)
    assert all(log.config().id == "demo-rec" for log in logs)
    recorded = [r for log in logs for r in log.inputs()]
    assert [r.payload for r in recorded] == [r.payload for r in day.inputs()] + [b"{broken"]
    # the parts replay, one after the other from an empty twin, to the day's state
    handler = replay_offline(logs[0]).handler
    for log in logs[1:]:
        for r in log.inputs():
            handler.handle_raw(r.kind, r.payload, r.topic)  # type: ignore[arg-type]
    assert handler.counters.rejected == 1
    expected = replay_offline(day, line_name="demo-rec").handler
    assert handler.model.snapshot().to_bytes() == expected.model.snapshot().to_bytes()


def test_keys_must_belong_to_the_line(tmp_path: Path) -> None:
    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(config) as session:
        with pytest.raises(RecorderError, match="not below lubtwin/demo/"):
            Recorder(session, load_line("demo"), tmp_path, keys=["lubtwin/other/**"])
        with pytest.raises(RecorderError, match="too small"):
            Recorder(session, load_line("demo"), tmp_path, max_bytes=10)


def test_cli_record_runs_for_a_duration_and_reports(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    port = free_port()
    records = first_day().inputs[:6]

    def send() -> None:
        time.sleep(0.8)  # the recorder is up and listening
        with zenoh.open(client_config(port)) as session:
            time.sleep(0.3)
            for r in records:
                session.put(r.topic, r.payload, congestion_control=zenoh.CongestionControl.BLOCK)

    sender = threading.Thread(target=send)
    sender.start()
    code = main(["record", "--out", str(tmp_path), "--duration", "2", "--snapshot-timeout", "0.1",
                 "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast"])
    sender.join()
    out = capsys.readouterr().out
    assert code == 0, out
    assert "recording lubtwin/demo/events/*, lubtwin/demo/acks" in out
    assert "0 starting from the twin's state" in out
    files = day_files(tmp_path, "demo")
    assert len(files) == 1 and str(files[0]) in out
    assert [r.payload for r in read_day(files[0]).inputs()] == [r.payload for r in records]
    assert main(["record", "--out", str(tmp_path), "--keys", "lubtwin/x/**", "--duration", "0",
                 "--no-multicast", "--listen", f"tcp/127.0.0.1:{free_port()}"]) == 2
    assert "not below lubtwin/demo/" in capsys.readouterr().err


def test_by_default_the_lines_traffic_is_recorded_and_keys_narrow_it(tmp_path: Path) -> None:
    from schemas.events import DesiredSettings, ReportedSettings
    from schemas.lubricator import PulseController
    from tests.services.log.support import NS, T0, field_sample

    port = free_port()
    listen = client_config(port)
    listen.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    listen.insert_json5("connect/endpoints", "[]")
    event = first_day().inputs[0]
    key, values, attachment = field_sample("demo", "T1", "left", "mu", 1, T0,
                                           np.linspace(0.1, 0.4, 50, dtype="<f4"))
    traffic: list[tuple[str, bytes, bytes | None]] = [
        (event.topic, event.payload, None),
        ("lubtwin/demo/acks", b'{"event_id":"e","kind":"passage","seq":1,"duplicate":false}', None),
        ("lubtwin/demo/errors", ErrorReport(line="demo", topic="t", reason="r", payload="p")
         .model_dump_json().encode(), None),
        ("lubtwin/demo/summary", b'{"line":"demo","event_time_ns":%d}' % T0, None),
        (key, values, attachment),
        ("lubtwin/demo/lubricant/T1/right", b"{not json", None),  # kept on outputs/raw
        ("lubtwin/demo/device/T1-C4-1/settings", DesiredSettings(
            command_id="c-1", lubricator="T1-C4-1", enabled=True, time_ns=T0,
            controller=PulseController(pulses=3, every_n_trains=2)).model_dump_json().encode(),
         None),
        ("lubtwin/demo/device/T1-C4-1/reported", ReportedSettings(
            command_id="c-1", lubricator="T1-C4-1", enabled=True, time_ns=T0 + NS,
            controller=PulseController(pulses=3, every_n_trains=2)).model_dump_json().encode(),
         None),
        ("lubtwin/demo/state/summary", b'{"not":"recorded by default"}', None),
    ]
    with zenoh.open(listen) as rec_session, zenoh.open(client_config(port)) as sender:
        everything = Recorder(rec_session, load_line("demo"), tmp_path / "all",
                              snapshot_timeout_s=0.1).start()
        narrow = Recorder(rec_session, load_line("demo"), tmp_path / "events",
                          keys=["lubtwin/demo/events/*"], snapshot_timeout_s=0.1).start()
        time.sleep(0.5)  # the subscriptions reach the sender
        for i, (topic, payload, extra) in enumerate(traffic):
            sender.put(topic, payload, attachment=extra,
                       congestion_control=zenoh.CongestionControl.BLOCK)
            if i == 0:  # the event first: it opens its day's file
                wait_for(lambda: sum(everything.stats.inputs.values()) == 1, what="the event")
        wait_for(lambda: everything.stats.outputs + sum(everything.stats.inputs.values()) >= 8,
                 what="the default recorder to take the traffic")
        wait_for(lambda: sum(narrow.stats.inputs.values()) >= 1, what="the narrow recorder")
        time.sleep(0.3)  # anything else that was (wrongly) going to arrive
        everything.stop()
        narrow.stop()
    (all_file,) = day_files(tmp_path / "all", "demo")
    with open(all_file, "rb") as f:
        from mcap.reader import make_reader

        topics = [c.topic for _, c, _ in make_reader(f).iter_messages(log_time_order=False)]
    # (no twin answered: no snapshot; subscribers' callbacks run on their own threads, so the
    # order across keys is the order of arrival, not of sending)
    assert topics[0] == "lubtwin/demo/config" and sorted(topics[1:]) == sorted([
        event.topic, "lubtwin/demo/acks", "lubtwin/demo/errors", "lubtwin/demo/summary", key,
        "lubtwin/demo/outputs/raw", "lubtwin/demo/device/T1-C4-1/settings",
        "lubtwin/demo/device/T1-C4-1/reported"])
    outputs = {o.topic: o for o in read_day(all_file).outputs()}
    assert {(o.topic, o.payload) for o in outputs.values()} == {
        (t, p) for t, p, _ in traffic[1:7]}
    assert outputs["lubtwin/demo/summary"].event_time_ns == T0  # the summary's own time
    # a gateway's report is an input, as the daemon logs it
    (report,) = [r for r in read_day(all_file).inputs() if r.kind == "report"]
    assert report.topic.endswith("/reported") and report.event_time_ns == T0 + NS and not report.raw
    (events_file,) = day_files(tmp_path / "events", "demo")
    assert [c for c in read_day(events_file).inputs()][0].payload == event.payload
    assert not list(read_day(events_file).outputs())


def test_cli_record_warns_when_it_reaches_no_peer_and_keeps_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from services.cli.record import PEER_WAIT_S

    nobody = f"tcp/127.0.0.1:{free_port()}"
    code = main(["record", "--out", str(tmp_path / "a"), "--duration", str(PEER_WAIT_S + 0.8),
                 "--snapshot-timeout", "0.1", "--connect", nobody, "--no-multicast"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"no Zenoh peer or router reached after {PEER_WAIT_S:.0f} s" in captured.err
    assert nobody in captured.err and "lubtwin record: stopped" in captured.out
    # with a peer there: no warning
    port = free_port()
    listen = client_config(port)
    listen.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    listen.insert_json5("connect/endpoints", "[]")
    with zenoh.open(listen):
        code = main(["record", "--out", str(tmp_path / "b"), "--duration", str(PEER_WAIT_S + 0.8),
                     "--snapshot-timeout", "0.1", "--connect", f"tcp/127.0.0.1:{port}",
                     "--no-multicast"])
    captured = capsys.readouterr()
    assert code == 0 and "no Zenoh peer" not in captured.err, captured.err
