"""Offline replay of a recorded (or generated) day into a fresh twin (SPEC §5 "One handler, three drivers").

``replay_offline``: a ``TwinHandler`` restored from the file's start state (an empty twin if
it has none), on the file's line config (or one given with the same geometry), is fed every
selected input with ``handle_raw`` — the handler the daemon runs, the way the daemon runs it
(an input on an unknown kind is counted as rejected, as the daemon does). Nothing else
touches the state, so the end state of a day is a function of the file: replaying it twice,
or through a daemon, gives the same bytes. What each applied passage and accepted dispense
did is added up in one ``twin.results.RunResults``.

**With overrides** (``services.tools.replay.overrides``): the overridden lubricators'
recorded dispenses are dropped; before every recorded passage they get the dispenses their
new settings give it (``twin.controllers.fire_lubricators``: the same generator a traffic
day uses, on the replaying twin's counters), timed as the train passes them. Commands in the
file that would change an overridden lubricator are skipped.
"""

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from schemas.events import DispenseEvent, LubricatorCommand, PassageEvent, ReportedSettings
from schemas.line import LineConfig
from schemas.lubricator import Lubricator
from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import (
    EVENT_MODELS,
    Event,
    InputError,
    dispense_event,
    dispensed_mass_g,
    parse_event,
    passage_of,
)
from services.log.reader import DayLog
from services.log.records import InputRecord
from services.tools.replay.day import NS, Selection, file_line, replay_config, start_handler
from twin.controllers import fire_lubricators
from twin.line_model import LineModel
from twin.model import PassageResult, TwinError
from twin.results import CurveAreas, RunResults, passage_top_of_rail
from twin.summary import GreaseBalance, ZoneBalance, grease_balance, wheel_balance, zone_balances

TOR = "top_of_rail"

log = logging.getLogger(__name__)
INPUT_KINDS = tuple(EVENT_MODELS)
"""The kinds of input the handler takes (passage, dispense, command, report)."""

FloatArray = npt.NDArray[np.float64]


OVERRIDE_TAG = "/override"
"""Appended to the ids of the dispenses an override generates."""


@dataclass
class DayRun:
    """A finished offline replay: the twin at the end, what was fed, the day's figures."""

    path: Path
    line: LineModel
    handler: TwinHandler
    start_seq: int | None
    start_mu: dict[tuple[str, str], FloatArray]
    results: RunResults
    """What the twin's accepted inputs did: per track, and grease per lubricator."""
    inputs: Counter[str] = field(default_factory=Counter)
    """Inputs fed, by kind."""
    overrides: dict[str, Lubricator] = field(default_factory=dict)
    replaced_dispenses: int = 0
    generated_dispenses: int = 0
    skipped_commands: int = 0
    first_event_ns: int | None = None
    last_event_ns: int | None = None
    elapsed_s: float = 0.0
    start_balance: GreaseBalance | None = None
    """The grease balance of the start state (``twin.summary.grease_balance``)."""
    start_parts: tuple[list[ZoneBalance], ZoneBalance] | None = None
    """The start state's zone balances and the wheels' part (``twin.summary.zone_balances``)."""
    tor_start_balance: GreaseBalance | None = None
    """The same of the top of rail (``interface="top_of_rail"``)."""
    tor_start_parts: tuple[list[ZoneBalance], ZoneBalance] | None = None
    """The top of rail's zone balances and the wheels' part at the start."""

    @property
    def fed(self) -> int:
        """Inputs fed to the handler."""
        return sum(self.inputs.values())

    @property
    def span_s(self) -> float:
        """Event time from the first to the last input fed (s)."""
        if self.first_event_ns is None or self.last_event_ns is None:
            return 0.0
        return (self.last_event_ns - self.first_event_ns) / NS


def replay_offline(
    day: DayLog,
    *,
    config: LineConfig | None = None,
    line_name: str | None = None,
    overrides: dict[str, Lubricator] | None = None,
    selection: Selection | None = None,
    handler_settings: HandlerSettings | None = None,
    line: LineModel | None = None,
    progress: Callable[[], None] | None = None,
    accept_old_model: bool = False,
) -> DayRun:
    """Run the file's inputs through a twin started from its start state (module docs).

    ``line`` may be given to reuse a ``LineModel`` (and its contact cache) of the same config.
    ``accept_old_model``: run a start state of an older model on (``start_handler``).
    """
    started = time.perf_counter()
    if line is None:
        line = LineModel(replay_config(day, config, line_name))
    handler = start_handler(day, line, handler_settings, accept_old_model=accept_old_model)
    model = handler.model
    run = DayRun(
        day.path, line, handler, None if day.snapshot is None else day.snapshot.seq,
        {key: model.mu_field(*key) for key in line.rails},
        RunResults.empty(line),
        overrides=dict(overrides or {}),
        start_balance=grease_balance(model, handler.watermark_ns or None),
        start_parts=(zone_balances(model), wheel_balance(model, handler.watermark_ns or None)),
        tor_start_balance=grease_balance(model, handler.watermark_ns or None, TOR),
        tor_start_parts=(zone_balances(model, interface=TOR),
                         wheel_balance(model, handler.watermark_ns or None, TOR)),
    )
    for lub_id, settings in run.overrides.items():
        model.settings[lub_id] = settings
    overridden = set(run.overrides)
    lost_before = model.losses_mg()
    areas = CurveAreas(line)
    source = file_line(day)
    handler.fields_in_outputs = False  # nobody reads an event's fields here: the end state
    handler.timeline.keep_spares = True  # pruning takes kept pre-states, re-applies nothing
    try:
        _feed(day, run, handler, source, selection, overridden, areas, progress)
    finally:
        handler.fields_in_outputs = True
        handler.timeline.keep_spares = False
    run.results.add_losses_between(lost_before, model.losses_mg())
    run.elapsed_s = time.perf_counter() - started
    log.info("replayed %d inputs of %s offline in %.2f s", run.fed, day.path, run.elapsed_s)
    return run


def _feed(
    day: DayLog, run: DayRun, handler: TwinHandler, source: str, selection: Selection | None,
    overridden: set[str], areas: CurveAreas, progress: Callable[[], None] | None,
) -> None:
    """Every selected input of the file through the handler (``replay_offline``)."""
    for record in (selection or Selection()).select(day.inputs(), source):
        event = _parse(record)
        if overridden and not _keep(event, overridden, run):
            continue
        if overridden and isinstance(event, PassageEvent) and event.event_id not in handler.seen_ids:
            _override_dispenses(handler, event, overridden, run)
        run.inputs[record.kind] += 1
        run.first_event_ns = record.event_time_ns if run.first_event_ns is None else run.first_event_ns
        run.last_event_ns = record.event_time_ns
        if record.kind not in INPUT_KINDS:
            handler.reject(record.topic, f"unknown kind of event {record.kind!r}", record.payload)
            continue
        out = (
            handler.handle_raw(record.kind, record.payload, record.topic) if event is None
            # parsed once: handle_raw would parse the same payload again
            else handler.handle(event, topic=record.topic, payload=record.payload)
        )
        if out.accepted and isinstance(event, DispenseEvent):
            _count_grease(run, handler, event)
        if out.accepted and isinstance(event, PassageEvent):
            _accumulate(run, handler, event, areas)
        if progress is not None:
            progress()


def _parse(record: InputRecord) -> Event | None:
    if record.kind not in INPUT_KINDS:
        return None
    try:
        return parse_event(record.kind, record.payload)
    except InputError:
        return None


def _keep(
    event: Event | None, overridden: set[str],
    run: DayRun,
) -> bool:
    """Whether an input goes to the twin under overrides (recorded shots are replaced)."""
    if isinstance(event, DispenseEvent) and event.lubricator in overridden:
        run.replaced_dispenses += 1
        return False
    if isinstance(event, LubricatorCommand | ReportedSettings) and event.lubricator in overridden:
        run.skipped_commands += 1
        return False
    return True


def _override_dispenses(
    handler: TwinHandler, event: PassageEvent, overridden: set[str], run: DayRun
) -> None:
    try:
        shots = fire_lubricators(handler.model, passage_of(event), overridden, OVERRIDE_TAG)
    except TwinError:
        return  # the passage itself is refused: no train, no shots
    for shot in shots:
        dispense = dispense_event(shot)
        if handler.handle(dispense).accepted:
            run.generated_dispenses += 1
            _count_grease(run, handler, dispense)


def _count_grease(run: DayRun, handler: TwinHandler, event: DispenseEvent) -> None:
    """Add an accepted dispense's grease to its lubricator (its settings as it was applied)."""
    lubricator = handler.model.settings[event.lubricator]
    run.results.add_dispense(event.lubricator, dispensed_mass_g(event, lubricator))


def _accumulate(run: DayRun, handler: TwinHandler, event: PassageEvent, areas: CurveAreas) -> None:
    """Add an applied passage's figures to its track's sums (its own result only)."""
    result: PassageResult | None = handler.last_results.get(event.track)
    if result is None or result.passage.event_id != event.event_id:
        return  # put in its place among later ones: the re-applied newest is the result
    model = handler.model
    track = run.results.tracks[event.track]
    track.add_passage(result, areas.of(model.passage_contact(result.passage), event.track),
                      passage_top_of_rail(model, result))
    track.add_lengths(run.line, event.exit_time_ns, model)

