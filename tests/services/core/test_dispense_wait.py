"""A dispense waits for its train as long as the line's trains take to clear a track."""

from functools import cache
from pathlib import Path

import pytest

from schemas.events import DispenseEvent, PassageEvent
from schemas.loading import load_line
from services.core.dispense_wait import (
    DEFAULT_DISPENSE_WAIT_S,
    line_dispense_wait_s,
    longest_run_time_s,
)
from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.tools.network.generate import NetworkSettings, generate_network
from tests.services.demo_day import demo_line
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import TwinModel

NS = 1_000_000_000


@cache
def long_line(root: Path) -> LineModel:
    """A generated 60 km double-track line: a train takes over half an hour per track."""
    manifest = generate_network(
        root, seed=18, settings=NetworkSettings(lines=1, min_km=60.0, max_km=60.0, daemons=1)
    )
    return LineModel(load_line(root / manifest.lines[0].file))


@pytest.fixture(scope="module")
def line(tmp_path_factory: pytest.TempPathFactory) -> LineModel:
    return long_line(tmp_path_factory.mktemp("long") / "net")


def test_the_demo_line_keeps_the_default_wait() -> None:
    demo = demo_line()
    assert longest_run_time_s(demo) < DEFAULT_DISPENSE_WAIT_S / 2  # 5.6 km tracks
    assert line_dispense_wait_s(demo, None) == DEFAULT_DISPENSE_WAIT_S == 1800.0
    assert TwinHandler(TwinModel(demo)).dispense_wait_s == 1800.0  # the golden days' wait


def test_a_long_lines_wait_is_twice_its_longest_run(line: LineModel) -> None:
    # the run times the model's own passages run on (each passage type's contact profile)
    runs = [
        line.contact(track, direction, consist.id).speed.run_time_s
        for track in line.geometry for consist in line.config.consists
        for direction in ("forward", "reverse")
    ]
    track = line.config.tracks[0]
    assert track.line_speed_kmh is not None and track.length_m is not None
    fastest = min(track.line_speed_kmh, *(c.max_speed_kmh for c in line.config.consists)) / 3.6
    dwell_s = sum(s.dwell_s for s in track.stations)
    assert max(runs) > track.length_m / fastest + dwell_s > DEFAULT_DISPENSE_WAIT_S  # 60 km
    assert line_dispense_wait_s(line, None) == 2.0 * max(runs)
    assert line_dispense_wait_s(line, 60.0) == 60.0  # configured: as given
    assert TwinHandler(TwinModel(line), HandlerSettings(dispense_wait_s=90.0)).dispense_wait_s == 90.0


def run_shot_before_its_passage(line: LineModel, settings: HandlerSettings) -> TwinHandler:
    """A shot for train x, 2,500 s of event time before x's passage leaves the track."""
    handler = TwinHandler(TwinModel(line), settings)
    lub = next(lub for lub in line.lubricators.values() if lub.track == "T1" and lub.kind == "flange")
    t0 = 1_800_000_000 * NS
    events: list[DispenseEvent | PassageEvent] = [
        dispense_event(Dispense("d1", lub.id, t0, 2.0, "rail", train_id="x")),
        # a shot of no train, 2,400 s later: moves the watermark past 1800 s after d1
        dispense_event(Dispense("d2", lub.id, t0 + 2400 * NS, 0.0, "rail")),
        passage_event(
            Passage("p1", "T1", line.config.consists[0].id, "x", t0 - 100 * NS, t0 + 2500 * NS)
        ),
    ]
    for event in events:
        out = handler.handle(event)
        assert out.accepted and not out.errors, out.errors
    return handler


def test_a_shot_fired_long_before_its_passage_ends_goes_with_its_passage(line: LineModel) -> None:
    handler = run_shot_before_its_passage(line, HandlerSettings())
    assert handler.counters.orphan_dispenses == 0
    assert handler.counters.passages_applied == 1
    result = handler.last_results["T1"]
    assert sum(float(r.rail_deposit_mg.sum()) for r in result.rails.values()) == pytest.approx(2000.0)
    # with the old fixed wait the shot gives up on its train half-way through the run
    fixed = run_shot_before_its_passage(line, HandlerSettings(dispense_wait_s=1800.0))
    assert fixed.counters.orphan_dispenses == 1
    assert sum(float(r.rail_deposit_mg.sum()) for r in fixed.last_results["T1"].rails.values()) == 0.0
