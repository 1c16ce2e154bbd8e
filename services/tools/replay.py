"""Replay of a recorded (or generated) day: offline into a fresh twin, or onto the bus.

SPEC §5 "Replays and the live twin", "One handler, three drivers". A day file
(``services.log.day_log``) carries the line config and the twin state it started from; its
inputs, in the order they were logged, are what a replay feeds.

**Offline** (``replay_offline``): a ``TwinHandler`` restored from the file's start state (an
empty twin if it has none), on the file's line config (or one given with the same
geometry), is fed every selected input with ``handle_raw`` — the handler the daemon runs,
the way the daemon runs it (an input on an unknown kind is counted as rejected, as the
daemon does). Nothing else touches the state, so the end state of a day is a function of
the file: replaying it twice, or through a daemon, gives the same bytes.

**What-if on a recorded day** (``overrides``, ``load_overrides``): lubricator settings in a
YAML file (``lubricators: {<id or pattern>: <change>}``; a change as in the what-if API,
``schemas.lubricator.LubricatorChange``: ``controller`` as in the line config, or ``dose_g``,
``pulses``, ``every_n_trains``, ``enabled``), validated like a config. The overridden
lubricators' recorded dispenses are dropped; before every recorded passage they get the
dispenses their new settings give it (``twin.controllers.fire_lubricators``: the same
generator a traffic day uses, on the replaying twin's counters), timed as the train passes
them. Commands in the file that would change an overridden lubricator are skipped.

**Onto the bus** (``replay_to_bus``): the selected inputs are published on
``lubtwin/<line>/events/<kind>`` (``line`` the file's or ``as_line``, so a replay can run
beside the live twin against a daemon started ``--as-line NAME --from-mcap FILE``), from one
session with ``CongestionControl.BLOCK``, with their recorded spacing (``log_time``) divided
by ``speed``, or as fast as the twin keeps up (``speed=None``). Every input gets exactly one
answer from the daemon — an ack (``duplicate: true`` for an id it already held) or an error
report — and at most ``max_in_flight`` inputs wait for theirs. Before sending, the twin's
state is queried: one that already holds every event of the selection is not sent it again
(unless ``force``), and the report says how many it held. Recorded commands carry no key:
they are sent (as ``command/lubricator`` queries) only with a key given, else skipped.

Selection (``Selection``): topics (key expressions, relative to ``lubtwin/<line>/`` or
whole) and an event-time window ``[start, end)``.
"""

import datetime as dt
import fnmatch
import json
import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml
import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from schemas.events import DispenseEvent, LubricatorCommand, PassageEvent
from schemas.line import LineConfig
from schemas.loading import ConfigError, _describe
from schemas.lubricator import Lubricator, LubricatorChange, PulseController
from services.bus.codec import dispense_event
from services.core.handler import HandlerSettings, InputError, TwinHandler, parse_event
from services.core.summaries import line_summary, track_summary
from services.log.day_log import DayLog, InputRecord, McapLogError, read_day
from twin.controllers import fire_lubricators
from twin.events import Passage
from twin.geometry import RAILS
from twin.line_model import LineModel
from twin.lubricator_change import SettingsChangeError, apply_change
from twin.model import PassageResult, TwinError, TwinModel
from twin.results import CurveAreas, RunResults, curve_end, curve_lubricators, curve_run, run_totals
from twin.summary import lubricated_length_m

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
NS = 1_000_000_000
EVENT_KINDS = ("passage", "dispense")
SETTLE_S = 0.3
"""Pause between declaring the replay's subscribers and its first publication (s)."""
OVERRIDE_TAG = "/override"
"""Appended to the ids of the dispenses an override generates."""


class ReplayError(ValueError):
    """A replay that cannot run as asked; the message says what was wrong and what to do."""


# ----- opening and selecting -----------------------------------------------------------------
def open_day(path: Path) -> DayLog:
    """``read_day`` with errors a user can act on."""
    path = Path(path)
    if not path.exists():
        raise ReplayError(f"no day file {path}")
    try:
        return read_day(path)
    except (McapLogError, OSError, ValueError) as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from None


def service_day_of(day: DayLog, config: LineConfig) -> dt.date:
    """The file's service day: from its metadata, else from its first input."""
    if "service_day" in day.metadata:
        return dt.date.fromisoformat(day.metadata["service_day"])
    first = next(iter(day.inputs()), None)
    time_ns = first.event_time_ns if first is not None else 0
    return dt.datetime.fromtimestamp(time_ns // NS, tz=config.traffic.zone).date()


def parse_time(text: str, day: dt.date, zone: dt.tzinfo) -> int:
    """A time given on the command line, as ns UTC.

    ``HH:MM[:SS]`` (local time on the file's service day), an ISO 8601 date-time (local
    time of the line when it has no offset) or integer nanoseconds since the epoch.
    """
    text = text.strip()
    if text.isdigit():
        return int(text)
    try:
        if len(text) <= 8 and ":" in text and "T" not in text:
            moment = dt.datetime.combine(day, dt.time.fromisoformat(text), tzinfo=zone)
        else:
            moment = dt.datetime.fromisoformat(text)
            if moment.tzinfo is None:
                moment = moment.replace(tzinfo=zone)
    except ValueError:
        raise ReplayError(
            f"time {text!r}: expected HH:MM[:SS] (on the file's service day {day}), an ISO "
            "date-time such as 2026-12-14T07:30 or nanoseconds since the epoch"
        ) from None
    return (moment - dt.datetime(1970, 1, 1, tzinfo=dt.UTC)) // dt.timedelta(microseconds=1) * 1000


@dataclass(frozen=True)
class Selection:
    """Which inputs of a file a replay takes: topics and an event-time window [start, end)."""

    topics: tuple[str, ...] = ()
    start_ns: int | None = None
    end_ns: int | None = None

    def select(self, inputs: Iterable[InputRecord], line: str) -> Iterator[InputRecord]:
        """The selected inputs, in file order (``line``: the file's namespace)."""
        wanted = [
            zenoh.KeyExpr(t if t.startswith("lubtwin/") else f"lubtwin/{line}/{t.lstrip('/')}")
            for t in self.topics
        ]
        for record in inputs:
            if wanted and not any(w.intersects(zenoh.KeyExpr(record.topic)) for w in wanted):
                continue
            if self.start_ns is not None and record.event_time_ns < self.start_ns:
                continue
            if self.end_ns is not None and record.event_time_ns >= self.end_ns:
                continue
            yield record


def file_line(day: DayLog) -> str:
    """The namespace the file's inputs were logged under (``lubtwin/<line>/...``)."""
    return day.metadata.get("line") or day.config().id


def replay_config(day: DayLog, config: LineConfig | None, line_name: str | None) -> LineConfig:
    """The config a replay runs on: given or the file's, under ``line_name`` if given."""
    chosen = config if config is not None else day.config()
    if line_name is not None and line_name != chosen.id:
        chosen = chosen.model_copy(update={"id": line_name})
        try:
            LineConfig.model_validate(chosen.model_dump())
        except ValidationError as exc:
            raise ReplayError(f"line name {line_name!r} is not valid: {exc.errors()[0]['msg']}") from None
    return chosen


def start_handler(
    day: DayLog, line: LineModel, settings: HandlerSettings | None = None
) -> TwinHandler:
    """The twin at the start of the file: its snapshot, or empty."""
    if day.snapshot is None:
        return TwinHandler(TwinModel(line), settings)
    try:
        return TwinHandler.restore(line, day.snapshot.data, settings)
    except TwinError as exc:
        raise ReplayError(f"the state {day.path} starts from does not fit line {line.id}: {exc}") from None


# ----- overrides -------------------------------------------------------------------------------
class OverrideFile(BaseModel):
    """An override file: new settings of some lubricators, for a what-if on a recorded day."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    lubricators: dict[str, LubricatorChange] = Field(
        min_length=1,
        description="Lubricator id, or a pattern (T1-*), to the change of its settings.",
    )


def load_overrides(path: Path, line: LineModel) -> dict[str, Lubricator]:
    """The overridden lubricators' new settings; ``ConfigError`` names what is wrong."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read override file ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(raw, dict):
        raise ConfigError(
            f"{path}: expected a mapping with 'lubricators: {{<id>: <settings>}}', got "
            f"{type(raw).__name__}"
        )
    try:
        parsed = OverrideFile.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(_describe(path, exc)) from None
    known = list(line.lubricators)
    chosen: dict[str, tuple[str, LubricatorChange]] = {}
    for key, change in parsed.lubricators.items():
        matched = fnmatch.filter(known, key)
        if not matched:
            raise ConfigError(
                f"{path}: lubricators.{key}: no lubricator of line {line.id} is called (or "
                f"matches) {key!r}; expected one of {sorted(known)[:30]}"
                + (f" ({len(known)} in all)" if len(known) > 30 else "")
            )
        for lub_id in matched:
            if lub_id in chosen:
                raise ConfigError(
                    f"{path}: lubricators.{key}: lubricator {lub_id} is already overridden by "
                    f"lubricators.{chosen[lub_id][0]}; give each lubricator one entry"
                )
            chosen[lub_id] = (key, change)
    settings = {}
    for lub_id, (key, change) in chosen.items():
        try:
            settings[lub_id] = apply_change(line.lubricators[lub_id], change)
        except SettingsChangeError as exc:
            raise ConfigError(f"{path}: lubricators.{key}: {exc.message}") from None
    return settings


# ----- the offline run -------------------------------------------------------------------------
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
) -> DayRun:
    """Run the file's inputs through a twin started from its start state (module docs).

    ``line`` may be given to reuse a ``LineModel`` (and its contact cache) of the same config.
    """
    started = time.perf_counter()
    if line is None:
        line = LineModel(replay_config(day, config, line_name))
    handler = start_handler(day, line, handler_settings)
    model = handler.model
    run = DayRun(
        day.path, line, handler, None if day.snapshot is None else day.snapshot.seq,
        {key: model.mu_field(*key) for key in line.rails},
        RunResults.empty(line),
        overrides=dict(overrides or {}),
    )
    for lub_id, settings in run.overrides.items():
        model.settings[lub_id] = settings
    overridden = set(run.overrides)
    areas = CurveAreas(line)
    source = file_line(day)
    for record in (selection or Selection()).select(day.inputs(), source):
        event = _parse(record)
        if overridden and not _keep(event, overridden, run):
            continue
        if overridden and isinstance(event, PassageEvent) and event.event_id not in handler.seen_ids:
            _override_dispenses(handler, event, overridden, run)
        run.inputs[record.kind] += 1
        run.first_event_ns = record.event_time_ns if run.first_event_ns is None else run.first_event_ns
        run.last_event_ns = record.event_time_ns
        if record.kind not in ("passage", "dispense", "command"):
            handler.counters.rejected += 1  # as the daemon: an unknown kind of event
            continue
        out = handler.handle_raw(record.kind, record.payload, record.topic)  # type: ignore[arg-type]
        if out.accepted and isinstance(event, DispenseEvent):
            _count_grease(run, handler, event)
        if out.accepted and isinstance(event, PassageEvent):
            _accumulate(run, handler, event, areas)
        if progress is not None:
            progress()
    run.elapsed_s = time.perf_counter() - started
    log.info("replayed %d inputs of %s offline in %.2f s", run.fed, day.path, run.elapsed_s)
    return run


def _parse(record: InputRecord) -> PassageEvent | DispenseEvent | LubricatorCommand | None:
    if record.kind not in ("passage", "dispense", "command"):
        return None
    try:
        return parse_event(record.kind, record.payload)  # type: ignore[arg-type]
    except InputError:
        return None


def _keep(
    event: PassageEvent | DispenseEvent | LubricatorCommand | None, overridden: set[str],
    run: DayRun,
) -> bool:
    """Whether an input goes to the twin under overrides (recorded shots are replaced)."""
    if isinstance(event, DispenseEvent) and event.lubricator in overridden:
        run.replaced_dispenses += 1
        return False
    if isinstance(event, LubricatorCommand) and event.lubricator in overridden:
        run.skipped_commands += 1
        return False
    return True


def _override_dispenses(
    handler: TwinHandler, event: PassageEvent, overridden: set[str], run: DayRun
) -> None:
    passage = Passage(
        event.event_id, event.track, event.consist, event.train_id, event.entry_time_ns,
        event.exit_time_ns, event.direction or "forward", event.mean_speed_m_s,
    )
    try:
        shots = fire_lubricators(handler.model, passage, overridden, OVERRIDE_TAG)
    except TwinError:
        return  # the passage itself is refused: no train, no shots
    for shot in shots:
        dispense = dispense_event(shot)
        if handler.handle(dispense).accepted:
            run.generated_dispenses += 1
            _count_grease(run, handler, dispense)


def _count_grease(run: DayRun, handler: TwinHandler, event: DispenseEvent) -> None:
    mass_g: float
    if event.mass_g is not None:
        mass_g = event.mass_g
    else:
        controller = handler.model.settings[event.lubricator].controller
        assert isinstance(controller, PulseController) and event.pulses is not None
        mass_g = controller.mass_g(event.pulses)
    run.results.add_dispense(event.lubricator, mass_g)


def _accumulate(run: DayRun, handler: TwinHandler, event: PassageEvent, areas: CurveAreas) -> None:
    """Add an applied passage's figures to its track's sums (its own result only)."""
    result: PassageResult | None = handler.last_results.get(event.track)
    if result is None or result.passage.event_id != event.event_id:
        return  # put in its place among later ones: the re-applied newest is the result
    model = handler.model
    track = run.results.tracks[event.track]
    track.add_passage(result, areas.of(model.passage_contact(result.passage), event.track))
    track.add_lengths(
        run.line, event.exit_time_ns, {rail: model.mu_field(event.track, rail) for rail in RAILS}
    )


# ----- what the offline run writes ---------------------------------------------------------------
def curve_figures(run: DayRun) -> list[dict[str, Any]]:
    """Per curve over its outer rail: the state at the end of the day and the day's totals.

    End: min/mean/max published mu (-), lubricated length (m), lubricant on the rail (g).
    Day: grease of the lubricators standing in the curve (g), consumed (g), friction energy
    and the saving against dry (J), wear (µg), the mean T-gamma/A wear index (N/mm²) and
    its regime, and the lubricated length averaged over the track's passages (m).
    """
    line, model = run.line, run.handler.model
    params, dx = line.params.transport, line.dx_m
    standing = curve_lubricators(line)
    rows = []
    for track in line.geometry:
        for curve in line.curves(track):
            rail = curve.outer_rail
            lubs = standing[(track, curve.id)]
            end = curve_end(curve, model.mu_field(track, rail), model.rail_mg(track, rail), params, dx)
            day = curve_run(run.results, track, curve, lubs)
            rows.append({
                "curve": curve.id, "track": track, "outer_rail": rail,
                "radius_m": float(curve.radius_m), "start_m": float(curve.start_m),
                "end_m": float(curve.end_m), "lubricators": lubs,
                "end": {
                    "mu_min": end.mu_min, "mu_mean": end.mu_mean, "mu_max": end.mu_max,
                    "lubricated_length_m": end.lubricated_length_m, "on_rail_g": end.on_rail_g,
                },
                "day": {
                    "passages": day.passages, "grease_g": day.grease_g,
                    "consumed_g": day.consumed_g, "energy_j": day.energy_j,
                    "dry_energy_j": day.dry_energy_j, "energy_saving_j": day.energy_saving_j,
                    "wear_ug": day.wear_ug, "wear_index_n_mm2": day.wear_index_n_mm2,
                    "wear_regime": day.wear_regime,
                    "lubricated_length_mean_m": run.results.tracks[track].mean_length_m(curve.id),
                },
            })
    return rows


def day_totals(run: DayRun) -> dict[str, Any]:
    """Line totals of the day: grease (g), consumed (g), energy and saving (J), lubricated m."""
    line, model = run.line, run.handler.model
    totals = run_totals([run.results])
    return {
        "grease_g": totals.grease_g,
        "shots": totals.shots,
        "consumed_g": totals.consumed_g,
        "on_rail_g": model.total_on_rails_mg() / 1000.0,
        "energy_j": totals.energy_j, "dry_energy_j": totals.dry_energy_j,
        "energy_saving_j": totals.energy_saving_j,
        "lubricated_length_m": float(sum(
            lubricated_length_m(model.mu_field(*key), line.params.transport, line.dx_m)
            for key in line.rails
        )),
    }


def summary_document(run: DayRun, baseline: DayRun | None = None) -> dict[str, Any]:
    """``summary.json``: what was replayed, per-curve figures, lubricators, totals, counters.

    With ``baseline`` (the same day without the overrides) its curve figures and totals are
    given beside (``recorded``).
    """
    handler, line = run.handler, run.line
    zone = line.config.traffic.zone
    document: dict[str, Any] = {
        "file": str(run.path),
        "line": {"id": line.id, "name": line.config.name},
        "start_state": None if run.start_seq is None else {"seq": run.start_seq},
        "end_state": {"seq": handler.seq, "watermark_ns": handler.watermark_ns,
                      "watermark": _iso(handler.watermark_ns, zone)},
        "inputs": {"fed": run.fed, "by_kind": dict(run.inputs)},
        "event_time": {
            "first": None if run.first_event_ns is None else _iso(run.first_event_ns, zone),
            "last": None if run.last_event_ns is None else _iso(run.last_event_ns, zone),
            "span_s": run.span_s,
        },
        "elapsed_s": run.elapsed_s,
        "counters": dict(line_summary(handler, {})["counters"]),
        "override": None if not run.overrides else {
            "lubricators": {
                k: v.model_dump(mode="json", include={"controller", "enabled"})
                for k, v in sorted(run.overrides.items())
            },
            "recorded_dispenses_replaced": run.replaced_dispenses,
            "dispenses_generated": run.generated_dispenses,
            "commands_skipped": run.skipped_commands,
        },
        "totals": day_totals(run),
        "curves": curve_figures(run),
        "lubricators": {
            lub_id: {**health, "grease_g": float(run.results.grease_g.get(lub_id, 0.0)),
                     "shots": int(run.results.shots.get(lub_id, 0))}
            for lub_id, health in handler.lubricator_health().items()
        },
        "tracks": {track: track_summary(handler, track) for track in line.geometry},
    }
    if baseline is not None:
        document["recorded"] = {"totals": day_totals(baseline), "curves": curve_figures(baseline)}
    return document


def write_state_npz(run: DayRun, path: Path) -> Path:
    """Write ``state.npz``: the end state's fields, and ``meta`` (JSON).

    ``<track>.<rail>.rail_mg`` (mg per segment) and ``<track>.<rail>.mu`` (-), float64 in
    track chainage order, and ``<track>.chainage_m`` (segment centres, m).
    """
    model, line = run.handler.model, run.line
    arrays: dict[str, npt.NDArray[Any]] = {}
    for track, geometry in line.geometry.items():
        arrays[f"{track}.chainage_m"] = geometry.centres_m
        for rail in RAILS:
            arrays[f"{track}.{rail}.rail_mg"] = np.array(model.rail_mg(track, rail))
            arrays[f"{track}.{rail}.mu"] = model.mu_field(track, rail)
    meta = {"line": line.id, "file": str(run.path), "seq": run.handler.seq,
            "watermark_ns": run.handler.watermark_ns, "segment_length_m": line.dx_m,
            "units": {"rail_mg": "mg per segment", "mu": "-", "chainage_m": "m"}}
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(path, allow_pickle=False, **arrays)
    return path


def write_offline_outputs(
    run: DayRun, out_dir: Path, *, baseline: DayRun | None = None, figures: bool = True
) -> list[Path]:
    """Write the outputs of an offline replay to ``out_dir``; the files written.

    ``state.npz`` (``write_state_npz``), ``snapshot.npz`` (the exact end state, for
    ``TwinHandler.restore`` or ``lubtwin traffic --state``), ``summary.json``
    (``summary_document``) and the figures (``write_day_figures``).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = [write_state_npz(run, out_dir / "state.npz")]
    snapshot = out_dir / "snapshot.npz"
    snapshot.write_bytes(run.handler.snapshot())
    files.append(snapshot)
    summary = out_dir / "summary.json"
    summary.write_text(
        json.dumps(summary_document(run, baseline), indent=1, allow_nan=False), encoding="utf-8"
    )
    files.append(summary)
    if figures:
        files.extend(write_day_figures(run, out_dir, baseline))
    return files


def write_day_figures(run: DayRun, out_dir: Path, baseline: DayRun | None = None) -> list[Path]:
    """Write the figures of a replayed day (PNG), per track; the files.

    The published mu at the start and end of the day (``mu_<track>.png``), the rail
    lubricant at the end (``lubricant_<track>.png``) and each curve's lubricated length over
    the day (``day_<track>.png``; beside an override, the recorded dosing dashed).
    """
    from services.tools import figures  # matplotlib only when figures are asked for

    line, model = run.line, run.handler.model
    params = line.params.transport
    margin = 0.05 * (params.mu_dry - params.mu_lub)
    written = []
    for track, geometry in line.geometry.items():
        x = geometry.centres_m
        window = (0.0, geometry.length_m)
        rows = [run.start_mu[(track, r)] for r in RAILS] + [model.mu_field(track, r) for r in RAILS]
        labels = [f"{r} rail, start" for r in RAILS] + [f"{r} rail, end" for r in RAILS]
        written.append(figures.detail(
            out_dir / f"mu_{track}.png", x, np.stack(rows), labels, window,
            "published friction mu (-)", f"{line.id} {track}: friction at the start and end of the day",
            ylim=(params.mu_lub - margin, params.mu_dry + margin),
        ))
        written.append(figures.detail(
            out_dir / f"lubricant_{track}.png", x,
            np.stack([np.array(model.rail_mg(track, r)) for r in RAILS]),
            [f"{r} rail" for r in RAILS], window, "lubricant on rail (mg per segment)",
            f"{line.id} {track}: lubricant on the rails at the end of the day",
        ))
        written.append(_timeline_figure(run, track, out_dir / f"day_{track}.png", baseline))
    return written


def _timeline_figure(run: DayRun, track: str, path: Path, baseline: DayRun | None) -> Path:
    import matplotlib.pyplot as plt

    from services.tools import figures

    zone = run.line.config.traffic.zone
    fig, ax = plt.subplots(figsize=figures.FIGSIZE_IN)
    curves = [c for c in run.line.curves(track)
              if any(lengths[c.id] > 0 for _, lengths in run.results.tracks[track].timeline)
              or (baseline is not None
                  and any(lengths[c.id] > 0 for _, lengths in baseline.results.tracks[track].timeline))]
    colours = figures._colours(len(curves))  # noqa: SLF001 - the same palette as the others
    for curve, colour in zip(curves, colours, strict=True):
        for source, style, suffix in ((run, "-", ""), (baseline, "--", " (recorded)")):
            if source is None:
                continue
            timeline = source.results.tracks[track].timeline
            hours = [_local_hours(t, zone) for t, _ in timeline]
            ax.plot(hours, [lengths[curve.id] for _, lengths in timeline], style, color=colour,
                    lw=1.0, label=f"{curve.id}{suffix}" if len(curves) <= 12 else None)
    ax.set_xlabel("local time (h)")
    ax.set_ylabel("lubricated length of the curve (m)")
    ax.set_title(f"{run.line.id} {track}: lubricated length of each curve over the day")
    if curves and len(curves) <= 12:
        ax.legend(loc="upper left", fontsize="small", ncols=3)
    ax.grid(True, alpha=0.3)
    return figures._save(fig, path)  # noqa: SLF001


def _iso(time_ns: int, zone: dt.tzinfo) -> str:
    return dt.datetime.fromtimestamp(time_ns / NS, tz=zone).isoformat(timespec="milliseconds")


def _local_hours(time_ns: int, zone: dt.tzinfo) -> float:
    local = dt.datetime.fromtimestamp(time_ns / NS, tz=zone)
    return local.hour + local.minute / 60.0 + local.second / 3600.0
