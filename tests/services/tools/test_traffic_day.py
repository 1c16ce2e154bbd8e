"""Traffic-day generator: deterministic for a seed, realistic, in the day-log format."""

import datetime as dt
import json
from collections import Counter, defaultdict
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from schemas.events import DispenseEvent, PassageEvent
from schemas.loading import load_line
from services.cli.main import main
from services.core.state_codec import restore_handler
from services.log.reader import read_day
from services.log.records import InputRecord
from services.log.writer import McapDayLog
from services.tools.traffic_day import TrafficDay, TrafficError, generate_day, start_state, write_traffic_day
from twin.line_model import LineModel

ROOT = Path(__file__).resolve().parents[3]
DEMO_DAY = ROOT / "configs" / "days" / "demo-2026-12-14.mcap"
DAY = dt.date(2026, 12, 14)
NS = 1_000_000_000


@cache
def line() -> LineModel:
    return LineModel(load_line("demo"))


@cache
def generated(seed: int = 0) -> TrafficDay:
    return generate_day(line(), DAY, seed=seed)


def local(time_ns: int) -> dt.datetime:
    return dt.datetime.fromtimestamp(time_ns / NS, tz=line().config.traffic.zone)


def as_tuples(records: list[InputRecord]) -> list[tuple[str, str, bytes, int, int]]:
    return [(r.kind, r.topic, r.payload, r.event_time_ns, r.receive_time_ns) for r in records]


def test_a_seed_gives_the_same_file_byte_for_byte(tmp_path: Path) -> None:
    first = write_traffic_day(generate_day(line(), DAY, seed=5, hours=(dt.time(6), dt.time(9))),
                              tmp_path / "a.mcap")
    second = write_traffic_day(generate_day(line(), DAY, seed=5, hours=(dt.time(6), dt.time(9))),
                               tmp_path / "b.mcap")
    other = write_traffic_day(generate_day(line(), DAY, seed=6, hours=(dt.time(6), dt.time(9))),
                              tmp_path / "c.mcap")
    assert first.read_bytes() == second.read_bytes()
    assert first.read_bytes() != other.read_bytes()


def test_the_shipped_demo_day_is_what_the_command_generates() -> None:
    shipped = read_day(DEMO_DAY)
    assert shipped.metadata["generator"] == "lubtwin traffic" and shipped.metadata["seed"] == "0"
    assert shipped.config() == line().config
    assert as_tuples(list(shipped.inputs())) == as_tuples(generated(0).inputs)
    assert not list(shipped.outputs())
    assert DEMO_DAY.stat().st_size < 300_000


def test_timetable_is_realistic_night_pause_peaks_and_every_run() -> None:
    traffic = generated(0)
    passages = traffic.passages
    assert len(passages) == 390
    by_run = defaultdict(list)
    for p in passages:
        by_run[(p.track, p.direction)].append(p)
        assert p.consist == "metro_3car"
        entry = local(p.entry_time_ns)
        # no train in the night pause (23:00 - 04:30), up to the ±60 s jitter
        minutes = entry.hour * 60 + entry.minute + entry.second / 60
        assert 4 * 60 + 29 <= minutes <= 23 * 60 + 1, entry
        assert entry.date() == DAY
    assert set(by_run) == {("T1", "forward"), ("T2", "forward")}
    for runs in by_run.values():
        entries = sorted(local(p.entry_time_ns) for p in runs)

        def headways(h0: int, h1: int, runs_: list[dt.datetime] = entries) -> np.ndarray:
            inside = [t for t in runs_ if h0 <= t.hour < h1]
            return np.diff([t.timestamp() for t in inside]) / 60.0

        peak, off_peak, evening = headways(7, 8), headways(10, 16), headways(20, 23)
        assert abs(peak.mean() - 4.0) < 0.2 and peak.min() > 2.0 and peak.max() < 6.0
        assert abs(off_peak.mean() - 6.0) < 0.2
        assert abs(evening.mean() - 10.0) < 0.5
        assert np.std(peak) > 0.05  # jittered, not the bare timetable
    measured = [p for p in passages if p.mean_speed_m_s is not None]
    assert 0.15 < len(measured) / len(passages) < 0.35
    for p in measured:
        assert p.mean_speed_m_s is not None
        run_s = (p.exit_time_ns - p.entry_time_ns) / NS
        assert abs(p.mean_speed_m_s * run_s - 5600.0) < 5.0


def test_dispenses_fire_while_their_train_passes_and_arrive_before_its_passage() -> None:
    traffic = generated(0)
    records = traffic.inputs
    assert all(a.receive_time_ns <= b.receive_time_ns for a, b in zip(records, records[1:], strict=False))
    passages: dict[str, list[tuple[int, PassageEvent]]] = {}  # trains circulate: many each
    dispenses: list[tuple[int, DispenseEvent]] = []
    for k, record in enumerate(records):
        assert record.topic == f"lubtwin/demo/events/{record.kind}"
        if record.kind == "passage":
            event = PassageEvent.model_validate_json(record.payload)
            assert record.event_time_ns == record.receive_time_ns == event.exit_time_ns
            passages.setdefault(event.train_id, []).append((k, event))
        else:
            shot = DispenseEvent.model_validate_json(record.payload)
            assert record.event_time_ns == record.receive_time_ns == shot.time_ns
            dispenses.append((k, shot))
    shots_per_lubricator: Counter[str] = Counter()
    for k, shot in dispenses:
        assert shot.train_id is not None
        # sent before its train's passage event: the train's next one after the shot
        k_passage, passage = next((kp, p) for kp, p in passages[shot.train_id] if kp > k)
        assert passage.entry_time_ns <= shot.time_ns <= passage.exit_time_ns
        lub = line().lubricators[shot.lubricator]
        assert lub.track == passage.track
        fraction = (shot.time_ns - passage.entry_time_ns) / (passage.exit_time_ns - passage.entry_time_ns)
        assert abs(fraction - lub.chainage_m / 5600.0) < 1e-3  # where the lubricator stands
        assert shot.pulses == 2 and shot.mass_g is None and shot.target == "rail"
        assert shot.reservoir_kg is not None and 0.0 < shot.reservoir_kg < 25.0
        shots_per_lubricator[shot.lubricator] += 1
    trains = Counter(p.track for runs in passages.values() for _, p in runs)
    for lub_id, lub in line().lubricators.items():  # "2x3": a shot every third train
        assert shots_per_lubricator[lub_id] == trains[lub.track] // 3


def test_the_file_is_in_the_daemon_log_format(tmp_path: Path) -> None:
    traffic = generate_day(line(), DAY, seed=1, hours=(dt.time(5), dt.time(6)))
    path = write_traffic_day(traffic, tmp_path / "day.mcap")
    # a daemon log of the same inputs, for the layout
    handler = restore_handler(line(), traffic.snapshot.data)
    with McapDayLog(tmp_path / "log", line().config, handler, clock=lambda: 1) as daemon_log:
        for r in traffic.inputs:
            daemon_log.log_input(r.kind, r.topic, r.payload, r.event_time_ns, r.receive_time_ns)
    assert daemon_log.path is not None

    def layout(p: Path) -> list[tuple[str, dict[str, str], str, str]]:
        with p.open("rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None
        return [
            (c.topic, dict(c.metadata), summary.schemas[c.schema_id].name, c.message_encoding)
            for c in sorted(summary.channels.values(), key=lambda c: c.id)
        ]

    assert layout(path) == layout(daemon_log.path)
    ours, theirs = read_day(path), read_day(daemon_log.path)
    assert ours.config_json == theirs.config_json
    assert ours.snapshot == theirs.snapshot
    assert [(r.kind, r.payload, r.event_time_ns) for r in ours.inputs()] == [
        (r.kind, r.payload, r.event_time_ns) for r in theirs.inputs()
    ]
    assert ours.metadata["service_day"] == "2026-12-14" and ours.metadata["part"] == "1"
    assert ours.metadata["time_zone"] == "America/Bogota"


def test_a_day_can_start_from_a_given_state_and_not_before_it(tmp_path: Path) -> None:
    first = generate_day(line(), DAY, seed=2, hours=(dt.time(5), dt.time(7)))
    handler = restore_handler(line(), first.snapshot.data)
    for r in first.inputs:
        assert handler.handle_raw(r.kind, r.payload, r.topic).accepted  # type: ignore[arg-type]
    state_file = tmp_path / "snapshot.npz"
    state_file.write_bytes(handler.snapshot())
    restored = start_state(line(), state_file)
    second = generate_day(line(), DAY + dt.timedelta(days=1), seed=2, state=restored,
                          hours=(dt.time(5), dt.time(6)))
    assert second.snapshot.seq == handler.seq and second.snapshot.data == handler.snapshot()
    # the counters carry on: the lubricators' every-third-train rhythm continues
    before = Counter(json.loads(r.payload)["lubricator"] for r in first.inputs if r.kind == "dispense")
    assert before  # the state is not empty
    path = write_traffic_day(second, tmp_path / "next.mcap")
    assert read_day(path).snapshot is not None
    with pytest.raises(TrafficError, match="after the first train"):
        generate_day(line(), DAY, seed=2, state=restored)
    with pytest.raises(TrafficError, match="cannot start from"):
        start_state(line(), tmp_path / "missing.npz")


def test_cli_traffic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "day.mcap"
    code = main(["traffic", "--config", "demo", "--date", "2026-12-14", "--seed", "3",
                 "--hours", "06:00-07:00", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "passages (T1" in printed and str(out) in printed
    assert read_day(out).metadata["seed"] == "3"
    assert main(["traffic", "--config", "demo", "--date", "2026-12-14", "--hours", "six",
                 "--out", str(out)]) == 2
    assert "expected HH:MM-HH:MM" in capsys.readouterr().err


def test_a_day_of_per_wheel_lubricators_replays_to_the_generators_own_state() -> None:
    """Per-wheel shots go to one rail each (the outer rail's wheels): the recorded events must
    name that rail, or the replay spreads the dose over both rails of the lubricator."""
    from schemas.lubricator import Lubricator
    from services.core.handler import TwinHandler
    from twin.model import TwinModel

    config = load_line("seed000")
    both = Lubricator(id="C2-both", track="T1", chainage_m=1950.0, rails=("left", "right"))
    seed_line = LineModel(config.model_copy(update={"lubricators": (both,)}))
    traffic = generate_day(seed_line, dt.date(2026, 12, 14), hours=(dt.time(6), dt.time(9)))
    assert any(d.lubricator == "C2-both" and len(d.rails) == 1 for d in traffic.dispenses)
    expected = TwinModel(seed_line)
    for passage in traffic.passages:
        expected.apply_passage(passage, [d for d in traffic.dispenses if d.train_id == passage.train_id])
    replayed = TwinHandler(TwinModel(seed_line))
    for record in traffic.inputs:
        assert replayed.handle_raw(record.kind, record.payload, record.topic).accepted  # type: ignore[arg-type]
    for key in seed_line.rails:
        assert np.array_equal(replayed.model.rail_mg(*key), expected.rail_mg(*key)), key


def test_cli_network_day_refuses_bad_hours_as_traffic_does(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    # one parser of --hours (services.cli.traffic.parse_hours) for both commands
    assert main(["network", "day", "--network", str(tmp_path), "--date", "2026-12-14",
                 "--hours", "six"]) == 2
    err = capsys.readouterr().err
    assert "--hours 'six': expected HH:MM-HH:MM" in err and "network day" in err
