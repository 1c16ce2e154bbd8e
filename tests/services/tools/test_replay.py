"""Replay of day files: offline, onto the bus into a daemon, with overrides; determinism."""

import datetime as dt
import json
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import zenoh

from schemas.loading import ConfigError, load_line
from services.cli.main import main
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from services.log.reader import DayLog, read_day
from services.tools.replay.bus import replay_to_bus
from services.tools.replay.day import ReplayError, Selection, open_day, parse_time
from services.tools.replay.offline import replay_offline
from services.tools.replay.outputs import write_offline_outputs
from services.tools.replay.overrides import load_overrides
from services.tools.traffic_day import generate_day, write_traffic_day
from tests.services.zenoh_util import client_config, free_port, listen_settings
from twin.line_model import LineModel

ROOT = Path(__file__).resolve().parents[3]
DEMO_DAY = ROOT / "configs" / "days" / "demo-2026-12-14.mcap"
DAY = dt.date(2026, 12, 14)
ZONE = load_line("demo").traffic.zone


@cache
def line() -> LineModel:
    return LineModel(load_line("demo"))


@cache
def demo_day() -> DayLog:
    return read_day(DEMO_DAY)


@pytest.fixture(scope="module")
def next_day(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Morning of the day after the demo day, from the twin's state at the demo day's end."""
    end = replay_offline(demo_day(), line=line()).handler
    traffic = generate_day(line(), DAY + dt.timedelta(days=1), seed=11, state=end,
                           hours=(dt.time(4, 30), dt.time(6, 30)))
    return write_traffic_day(traffic, tmp_path_factory.mktemp("days") / "demo-2026-12-15.mcap")


def test_offline_replay_twice_is_bit_identical_and_writes_its_outputs(tmp_path: Path) -> None:
    first = replay_offline(demo_day(), line=line())
    second = replay_offline(read_day(DEMO_DAY))
    assert first.handler.snapshot() == second.handler.snapshot()
    counters = first.handler.counters
    assert counters.accepted == 2325 and counters.passages_applied == 390
    assert counters.rejected == counters.duplicates == counters.late_dispenses == 0
    files = write_offline_outputs(first, tmp_path, figures=True)
    names = {f.name for f in files}
    assert {"state.npz", "snapshot.npz", "summary.json", "mu_T1.png", "day_T2.png"} <= names
    with np.load(tmp_path / "state.npz") as state:
        np.testing.assert_array_equal(state["T1.right.rail_mg"], first.handler.model.rail_mg("T1", "right"))
        assert state["T2.left.mu"].shape == (5600,)
    summary = json.loads((tmp_path / "summary.json").read_text())
    c4 = next(c for c in summary["curves"] if c["track"] == "T1" and c["curve"] == "C4")
    # T1-C4-1 is a top-of-rail unit: its product is the top of rail's, no gauge-face grease
    assert c4["lubricators"] == ["T1-C4-1"] and c4["day"]["tor_grease_g"] > 0
    assert c4["day"]["grease_g"] == 0.0
    assert 0.127 <= c4["end"]["mu_min"] <= c4["end"]["mu_max"] <= 0.45
    assert c4["end"]["lubricated_length_m"] > 0 and c4["day"]["energy_saving_j"] > 0
    totals = summary["totals"]
    assert totals["shots"] + totals["tor_shots"] == 1935 and totals["tor_shots"] > 0
    assert totals["grease_g"] + totals["tor_grease_g"] == pytest.approx(1935 * 2 * 1.4 * 0.9)
    assert summary["inputs"]["fed"] == 2325


def test_selection_by_topic_and_event_time() -> None:
    seven = parse_time("07:00", DAY, ZONE)
    assert parse_time("2026-12-14T07:00", DAY, ZONE) == seven
    assert parse_time("2026-12-14T12:00:00+00:00", DAY, ZONE) == seven
    assert parse_time(str(seven), DAY, ZONE) == seven
    with pytest.raises(ReplayError, match="expected HH:MM"):
        parse_time("seven", DAY, ZONE)
    morning = list(Selection(end_ns=seven).select(demo_day().inputs(), "demo"))
    assert morning and all(r.event_time_ns < seven for r in morning)
    passages = list(Selection(topics=("events/passage",)).select(demo_day().inputs(), "demo"))
    assert len(passages) == 390 and {r.kind for r in passages} == {"passage"}
    run = replay_offline(demo_day(), line=line(), selection=Selection(topics=("events/passage",)))
    assert run.handler.counters.passages_applied == 390 and not run.results.grease_g
    assert run.handler.model.total_on_rails_mg() == 0.0  # no grease without dispenses


@pytest.fixture
def replay_daemon(tmp_path: Path, next_day: Path) -> Iterator[tuple[Daemon, int]]:
    """A daemon serving demo-replay from the state ``next_day`` starts from."""
    port = free_port()
    # the day was generated without the assimilation ensemble (its config: members 0): the
    # daemon runs the same, so its state can equal the offline replay's bit for bit
    settings = DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(port),
                              from_mcap=next_day, mcap_log=False, ensemble_members=0)
    daemon = Daemon(settings, [load_line("demo").model_copy(update={"id": "demo-replay"})])
    daemon.start()
    try:
        yield daemon, port
    finally:
        daemon.stop()


def test_bus_replay_into_a_daemon_from_the_files_state_equals_offline_and_detects_duplicates(
    replay_daemon: tuple[Daemon, int], next_day: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    daemon, port = replay_daemon
    day = open_day(next_day)
    assert day.snapshot is not None and day.snapshot.seq == 2325  # not an empty start
    offline = replay_offline(day, line_name="demo-replay")
    assert offline.handler.snapshot() == replay_offline(day, line_name="demo-replay").handler.snapshot()
    with zenoh.open(client_config(port)) as session:
        report = replay_to_bus(day, session, as_line="demo-replay", speed=None, max_in_flight=16)
        assert report.events_sent == offline.fed and report.acks == offline.fed
        assert report.duplicates == report.errors == report.unanswered == 0
        assert report.held_before == 0
        live = daemon.read("demo-replay", lambda h: h.snapshot())
        assert live == offline.handler.snapshot()  # bit-identical end state
        # the same day again: the twin holds every id, nothing is sent
        again = replay_to_bus(day, session, as_line="demo-replay", speed=None)
        assert again.not_sent and again.held_before == offline.fed
        assert f"already holds {offline.fed} of {offline.fed} events" in again.lines()[0]
        forced = replay_to_bus(day, session, as_line="demo-replay", speed=None, force=True)
        assert forced.duplicates == forced.events_sent == offline.fed
        assert any(f"already held {offline.fed} of {offline.fed} events (same ids): nothing applied"
                   in text for text in forced.lines())
        assert daemon.read("demo-replay", lambda h: h.snapshot()) != live  # duplicates counted
        assert daemon.read("demo-replay", lambda h: h.seq) == offline.handler.seq
    # the command line says so too, and exits 1 without sending
    code = main(["replay", str(next_day), "--asap", "--as-line", "demo-replay",
                 "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast"])
    out = capsys.readouterr()
    assert code == 1 and "nothing sent, nothing applied" in out.out and "--from-mcap" in out.err


def test_bus_replay_keeps_the_recorded_spacing_scaled_by_speed(
    replay_daemon: tuple[Daemon, int], next_day: Path,
) -> None:
    daemon, port = replay_daemon
    day = open_day(next_day)
    start = parse_time("04:30", DAY + dt.timedelta(days=1), ZONE)
    selection = Selection(start_ns=start, end_ns=start + 600 * 10**9)  # ten minutes of events
    records = list(selection.select(day.inputs(), "demo"))
    span_s = (records[-1].receive_time_ns - records[0].receive_time_ns) / 1e9
    assert span_s > 300
    encodings: set[str] = set()
    with zenoh.open(client_config(port)) as session:
        # a third party sees the events as JSON (README, topic table)
        watcher = session.declare_subscriber(
            "lubtwin/demo-replay/events/**", lambda s: encodings.add(str(s.encoding))
        )
        report = replay_to_bus(day, session, as_line="demo-replay", speed=span_s / 0.8,
                               selection=selection)
        watcher.undeclare()
    assert report.acks == len(records)
    assert encodings == {"application/json"}
    assert 0.75 <= report.wall_s < 3.0
    offline = replay_offline(day, line_name="demo-replay", selection=selection)
    assert daemon.read("demo-replay", lambda h: h.snapshot()) == offline.handler.snapshot()


def test_bus_replay_needs_a_twin(next_day: Path) -> None:
    port = free_port()
    config = client_config(port)
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    config.insert_json5("connect/endpoints", "[]")
    with zenoh.open(config) as session, pytest.raises(ReplayError, match="no twin serves"):
        replay_to_bus(open_day(next_day), session, as_line="nobody", speed=None)


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_override_replaces_the_recorded_dosing_of_the_overridden_lubricators(tmp_path: Path) -> None:
    overrides = load_overrides(write(tmp_path / "o.yaml", (
        "lubricators:\n"
        "  T1-C4-1: {controller: {type: pulses, pulses: 3, every_n_trains: 1}}\n"
        "  T2-C2-*: {enabled: false}\n"
    )), line())
    assert set(overrides) == {"T1-C4-1", "T2-C2-1"}
    base = replay_offline(demo_day(), line=line())
    what_if = replay_offline(demo_day(), line=line(), overrides=overrides)
    again = replay_offline(demo_day(), line=line(), overrides=overrides)
    assert what_if.handler.snapshot() == again.handler.snapshot()
    recorded = base.results.shots["T1-C4-1"] + base.results.shots["T2-C2-1"]
    assert what_if.replaced_dispenses == recorded
    assert what_if.results.shots["T1-C4-1"] == 196 and what_if.generated_dispenses == 196
    assert what_if.results.grease_g["T1-C4-1"] == pytest.approx(196 * 3 * 1.4 * 0.9)
    assert what_if.results.grease_g.get("T2-C2-1", 0.0) == 0.0
    for lub in line().lubricators:  # the others keep their recorded shots
        if lub not in overrides:
            assert what_if.results.shots.get(lub) == base.results.shots.get(lub)
    model, base_model = what_if.handler.model, base.handler.model
    c4 = next(c for c in line().curves("T1") if c.id == "C4")
    rail = c4.outer_rail
    # 4.5 times the dose on C4's top of rail (T1-C4-1 is the thesis' top-of-rail unit, issue 12)
    more = model.tor_mg[("T1", rail)][c4.first_segment:c4.end_segment].sum()
    assert more > 1.5 * base_model.tor_mg[("T1", rail)][c4.first_segment:c4.end_segment].sum()
    c2 = next(c for c in line().curves("T2") if c.id == "C2")
    assert model.rail_mg("T2", c2.outer_rail)[c2.first_segment:c2.end_segment].sum() < (
        base_model.rail_mg("T2", c2.outer_rail)[c2.first_segment:c2.end_segment].sum()
    )
    files = write_offline_outputs(what_if, tmp_path / "out", baseline=base, figures=False)
    summary = json.loads(next(f for f in files if f.name == "summary.json").read_text())
    assert summary["override"]["lubricators"]["T1-C4-1"]["controller"]["every_n_trains"] == 1
    recorded = summary["recorded"]["totals"]
    tor_units = {lub.id for lub in line().lubricators.values() if lub.kind == "top_of_rail"}
    assert recorded["grease_g"] == pytest.approx(
        sum(g for lub, g in base.results.grease_g.items() if lub not in tor_units))
    assert recorded["tor_grease_g"] == pytest.approx(
        sum(g for lub, g in base.results.grease_g.items() if lub in tor_units))
    assert summary["totals"]["grease_g"] + summary["totals"]["tor_grease_g"] == pytest.approx(
        sum(what_if.results.grease_g.values()))
    assert summary["totals"]["tor_grease_g"] == pytest.approx(
        what_if.results.grease_g["T1-C4-1"])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("lubricators:\n  L99: {pulses: 3}\n", "no lubricator of line demo is called"),
        ("lubricators:\n  T1-C4-1: {pulses: 0}\n", "lubricators.T1-C4-1.pulses"),
        ("lubricators:\n  T1-C4-1: {nozzles: 3}\n", "lubricators.T1-C4-1.nozzles: Extra inputs"),
        ("lubricators:\n  T1-C4-1: {controller: {type: pulses, pulses: 2, every_n_trains: 0}}\n",
         "lubricators.T1-C4-1.controller.pulses.every_n_trains"),
        ("lubricators:\n  T1-C4-1: {dose_g: 5}\n  T1-*: {enabled: false}\n", "already overridden"),
        ("lubricators:\n  T1-C4-1: {}\n", "give at least one of"),
        ("- just a list\n", "expected a mapping"),
        ("lubricators: {T1-C4-1: [\n", ":2:1: not valid YAML"),
        ("dosing: {}\n", "dosing: Extra inputs"),
    ],
)
def test_override_files_are_validated_with_clear_errors(tmp_path: Path, text: str, message: str) -> None:
    path = write(tmp_path / "bad.yaml", text)
    with pytest.raises(ConfigError) as error:
        load_overrides(path, line())
    assert message in str(error.value) and str(path) in str(error.value)


def test_cli_offline_replay_with_override(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    override = write(tmp_path / "o.yaml", "lubricators:\n  '*': {every_n_trains: 1}\n")
    code = main(["replay", str(DEMO_DAY), "--offline", "--out", str(tmp_path / "out"),
                 "--override", str(override), "--no-figures", "--end", "09:00"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "override of 30 lubricator(s)" in printed and "real time" in printed
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["totals"]["grease_g"] > 2.5 * summary["recorded"]["totals"]["grease_g"]
    bad = write(tmp_path / "bad.yaml", "lubricators:\n  T1-C4-1: {pulses: 0}\n")
    assert main(["replay", str(DEMO_DAY), "--offline", "--out", str(tmp_path / "x"),
                 "--override", str(bad)]) == 2
    assert "pulses" in capsys.readouterr().err
    assert main(["replay", str(DEMO_DAY), "--offline", "--out", str(tmp_path / "x"),
                 "--config", "seed000"]) == 2
    assert "does not fit line" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "missing.mcap"), "--offline", "--out", "x"]) == 2
    assert "no day file" in capsys.readouterr().err
    assert main(["replay", str(DEMO_DAY), "--out", str(tmp_path / "x")]) == 2
    assert "--out applies to --offline" in capsys.readouterr().err


def test_bus_replay_warns_when_the_twin_does_not_start_from_the_files_state(
    tmp_path: Path, next_day: Path,
) -> None:
    port = free_port()
    settings = DaemonSettings(state_dir=tmp_path, zenoh=listen_settings(port), mcap_log=False)
    daemon = Daemon(settings, [load_line("demo").model_copy(update={"id": "demo-empty"})])
    daemon.start()
    try:
        day = open_day(next_day)
        first = next(iter(day.inputs()))
        selection = Selection(end_ns=first.event_time_ns + 1)
        with zenoh.open(client_config(port)) as session:
            report = replay_to_bus(day, session, as_line="demo-empty", speed=None, selection=selection)
        assert report.acks == report.events_sent >= 1
        assert report.lines()[0].startswith("warning: the twin on lubtwin/demo-empty does not hold")
        assert "--from-mcap" in report.lines()[0]
    finally:
        daemon.stop()
