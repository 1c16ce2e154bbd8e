"""The one handler of the twin: state + one event -> new state + outputs (SPEC §5).

The live daemon drives it from Zenoh, offline replay from an MCAP file and what-if from
generated passages; all three see the same behaviour because there is only this one.

A message is parsed (``services.core.inputs``), admitted (not a duplicate, names what the
line has), put in its event-time place (``services.core.ordering``) and answered with
``Outputs``: the changed tracks' fields under a new sequence number, an ack, or an error.
Duplicate event ids are ignored and counted; an id is remembered for the dedupe horizon
in event time behind the watermark (``services.core.history.DEDUPE_HORIZON_S``). Bad
input becomes an error output; the handler never raises on input. ``snapshot()`` and
``services.core.state_codec.restore_handler`` round-trip the full state exactly.
"""

import logging
from dataclasses import dataclass

from schemas.events import (
    Ack,
    DesiredSettings,
    DispenseEvent,
    LubricatorCommand,
    PassageEvent,
    ReportedSettings,
    WeatherEvent,
)
from schemas.measurements import EnergyAttributionReport, EnergyReading, Measurement, Residual
from services.core.device import CONFIRM_TIMEOUT_S, DeviceSettings
from services.core.dispense_wait import line_dispense_wait_s
from services.core.health import LineHealth, expected_grease_g
from services.core.history import (
    CHECKPOINT_EVERY,
    DEDUPE_HORIZON_S,
    NS,
    AppliedItem,
    History,
    SeenIds,
)
from services.core.inputs import (
    MEASUREMENTS,
    Event,
    InputError,
    InputKind,
    check_event,
    dispense_of,
    error_report,
    event_identity,
    event_json,
    parse_event,
    passage_of,
    weather_of,
    weather_tracks,
)
from services.core.ordering import EventTimeline
from services.core.outputs import Counters, FieldUpdate, Outputs, track_fields
from services.core.reading_horizon import READING_HORIZON_S, ReadingHorizon
from services.core.residuals import MAX_RESIDUALS, ResidualStore
from twin.assimilation import assimilate
from twin.energy_attribution import attribute_energy
from twin.model import PassageResult, TwinError, TwinModel
from twin.observation import observe, predict, reading_curve

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HandlerSettings:
    """Event-time windows of the handler (s) and health thresholds."""

    reorder_window_s: float = 120.0
    dispense_wait_s: float | None = None  # None: the line's own (services.core.dispense_wait)
    dedupe_horizon_s: float = DEDUPE_HORIZON_S
    health_window_trains: int = 12
    health_tolerance: float = 0.25
    confirm_timeout_s: float = CONFIRM_TIMEOUT_S
    checkpoint_every: int = CHECKPOINT_EVERY  # items between kept pre-states (roll-back)
    reading_horizon_s: float = READING_HORIZON_S  # late readings at event time (0: none)


def event_time_ns(event: Event) -> int:
    """The event time (ns) an event's id is remembered with: a passage's exit, else its time."""
    return event.exit_time_ns if isinstance(event, PassageEvent) else event.time_ns


class TwinHandler:
    """The twin state of one line plus the bookkeeping of event-time windows."""

    def __init__(self, model: TwinModel, settings: HandlerSettings | None = None) -> None:
        self.model = model
        model.record_wheels = False  # published nowhere; the state is the same without them
        self.settings = settings or HandlerSettings()
        self.seq = 0
        self.seen_ids = SeenIds()
        self.dedupe_horizon_ns = int(self.settings.dedupe_horizon_s * NS)
        self.counters = Counters()
        self.last_event_id: str | None = None
        self.history = History.empty(model.line.geometry)
        self.dispense_wait_s = line_dispense_wait_s(model.line, self.settings.dispense_wait_s)
        """The event time a dispense waits for its train's passage (s), as configured or the
        line's own."""
        self.timeline = EventTimeline(
            model,
            self.history,
            reorder_window_ns=int(self.settings.reorder_window_s * NS),
            dispense_wait_ns=int(self.dispense_wait_s * NS),
            apply=self._apply,
            checkpoint_every=self.settings.checkpoint_every,
            replay=self._replay,
            # with the ensemble a reading corrects the state: one placed in the past
            # re-applies what follows it (twin.assimilation)
            readings_change_state=model.ensemble is not None,
        )
        # readings older than the roll-back window: the state as of their time, rebuilt
        self.horizon = ReadingHorizon(model.line, int(self.settings.reading_horizon_s * NS))
        self.timeline.forget = self._forget_items
        self.timeline.late_reading = self._on_late_reading
        self.horizon.reapply_reading = self._reassimilate
        self.health = LineHealth(
            model.settings, self.settings.health_window_trains, self.settings.health_tolerance
        )
        self.last_results: dict[str, PassageResult] = {}  # newest applied passage per track
        self.device = DeviceSettings()  # desired and reported settings per lubricator
        self.residuals = ResidualStore()  # of field readings, with their per-curve aggregates
        self._new_residuals: list[Residual] = []  # computed while handling the current event
        self._assimilated_tracks: set[str] = set()  # tracks a reading corrected meanwhile
        self.energy: dict[str, EnergyAttributionReport] = {}  # energy readings, by event id
        self._new_energy: list[EnergyAttributionReport] = []
        # the changed tracks' fields in every event's outputs: a daemon publishes them; an
        # offline replay reads the state at the end and turns this off (whole-track mu
        # fields per event that nobody reads)
        self.fields_in_outputs = True

    @property
    def line_id(self) -> str:
        """Id of the line this handler owns."""
        return self.model.line.id

    @property
    def watermark_ns(self) -> int:
        """The latest event time seen (ns)."""
        return self.timeline.watermark_ns

    # ----- entry points ------------------------------------------------------------------
    def handle_raw(self, kind: InputKind, payload: bytes, topic: str = "") -> Outputs:
        """Parse and apply one message from the bus; bad input becomes an error output."""
        try:
            event = parse_event(kind, payload)
        except InputError as exc:
            return self.reject(topic or kind, str(exc), payload)
        return self.handle(event, topic=topic, payload=payload)

    def admit(self, event: Event, *, topic: str = "", payload: bytes = b"") -> Outputs | None:
        """Check an event without applying it.

        None if it would be applied, else the outputs of its refusal (a duplicate, or an
        error naming what was wrong).
        """
        event_id, kind = event_identity(event)
        if event_id in self.seen_ids:
            self.counters.duplicates += 1
            out = Outputs(duplicate=True)
            out.acks.append(Ack(event_id=event_id, kind=kind, seq=self.seq, duplicate=True))
            return out
        try:
            check_event(self.model, event)
            if isinstance(event, ReportedSettings):
                self.device.check_report(event)
        except TwinError as exc:
            return self.reject(topic or kind, str(exc), payload or event_json(event), event_id)
        return None

    def handle(self, event: Event, *, topic: str = "", payload: bytes = b"") -> Outputs:
        """Apply one validated event or command (``admit`` first, then the change)."""
        refused = self.admit(event, topic=topic, payload=payload)
        if refused is not None:
            return refused
        event_id, kind = event_identity(event)
        out = Outputs(accepted=True)
        self.seen_ids.add(event_id, event_time_ns(event))
        self.counters.accepted += 1
        self.last_event_id = event_id
        if isinstance(event, PassageEvent):
            self._on_passage(event, out)
        elif isinstance(event, DispenseEvent):
            self._on_dispense(event, out)
        elif isinstance(event, ReportedSettings):
            self._on_report(event)
        elif isinstance(event, WeatherEvent):
            self._on_weather(event, out)
        elif isinstance(event, MEASUREMENTS):
            self._on_measurement(event)
        else:
            out.desired.append(self._on_command(event))
        for orphan in self.timeline.deposit_expired():
            self.counters.orphan_dispenses += 1
            out.changed_tracks.add(self.model.line.lubricators[orphan.lubricator].track)
        self.timeline.prune()
        self.horizon.trim(self.watermark_ns)
        self.seen_ids.expire(self.watermark_ns - self.dedupe_horizon_ns)
        self.seq += 1
        out.changed_tracks |= self._assimilated_tracks  # a reading corrected their fields
        self._assimilated_tracks = set()
        for track in sorted(out.changed_tracks) if self.fields_in_outputs else ():
            # the deterministic fields at once; the ensemble's spread when asked for
            # (current_fields): a daemon publishes it after them (docs/model.md, section 10)
            out.fields.extend(self.current_fields(track, spread=False))
        out.acks.append(Ack(event_id=event_id, kind=kind, seq=self.seq))
        out.residuals, self._new_residuals = self._new_residuals, []
        out.energy, self._new_energy = self._new_energy, []
        return out

    def reject(self, topic: str, reason: str, payload: bytes, event_id: str | None = None) -> Outputs:
        """Refuse a message (counted): the outputs carry an error report naming ``reason``."""
        self.counters.rejected += 1
        out = Outputs()
        out.errors.append(error_report(self.line_id, topic, reason, payload, event_id))
        log.info("rejected message on %s: %s", topic, reason)
        return out

    # ----- events ------------------------------------------------------------------------
    def _on_passage(self, event: PassageEvent, out: Outputs) -> None:
        passage = passage_of(event)
        if not self.timeline.place_passage(passage):
            self.counters.late_passages += 1
        self.counters.passages_applied += 1
        out.changed_tracks.add(passage.track)

    def _on_dispense(self, event: DispenseEvent, out: Outputs) -> None:
        dispense = dispense_of(event, self.model.settings[event.lubricator])
        if event.reservoir_kg is not None:
            self.health.reported_reservoir.add(dispense.lubricator)
        place = self.timeline.place_dispense(dispense)
        if place == "waiting":
            return
        if place == "not kept waiting":
            self.counters.orphan_dispenses += 1
            log.info(
                "dispense %s: %s already has the most shots waiting for their trains; "
                "on the rail at its own time", event.event_id, dispense.lubricator,
            )
        if place == "re-applied":
            self.counters.reapplied += 1
        elif place == "late":
            self.counters.late_dispenses += 1
        out.changed_tracks.add(self.model.line.lubricators[dispense.lubricator].track)

    def _on_weather(self, event: WeatherEvent, out: Outputs) -> None:
        """Weather in force from its time on the tracks it covers, each in its place."""
        tracks = weather_tracks(self.model, event)
        if not self.timeline.place_weather(weather_of(event), tracks):
            log.info("weather %s came too late for its place: applied at once", event.event_id)
        out.changed_tracks.update(tracks)

    def _on_measurement(self, reading: Measurement) -> None:
        """A field reading in its event-time place on its track; it changes no field.

        Older than the roll-back window, it is predicted from the reading horizon
        (``_on_late_reading``).
        """
        self.timeline.place_measurement(reading)

    def _forget_items(self, track: str, items: list[AppliedItem]) -> None:
        """Items leaving the roll-back history go to the reading horizon."""
        self.horizon.take(
            track, items, self.model, keep_readings=self.timeline.readings_change_state
        )

    def _on_late_reading(self, track: str, item: AppliedItem) -> None:
        """A reading too old for its place in the roll-back history.

        Predicted from the state as of its event time rebuilt by the reading horizon (a copy;
        the live model is not touched); beyond the horizon (older than ``reading_horizon_s``
        or its byte cap), from the newest state, marked ``as_of="arrival"`` with its age, and
        counted. The reading is not kept in the history: a later roll-back does not re-apply
        it (its state is older than any roll-back reaches).
        """
        reading = item.measurement
        assert reading is not None
        scratch = self.horizon.state_at(track, item.key, self.watermark_ns)
        if scratch is not None:
            self.counters.readings_from_horizon += 1
            residual = self._record_reading(track, reading, scratch)
        else:
            self.counters.readings_as_of_arrival += 1
            age_s = (self.watermark_ns - reading.time_ns) / NS
            log.warning(
                "measurement %s is %.0f s behind the watermark, beyond the reading horizon "
                "(%.0f s, or its byte cap): predicted from the newest state (as_of arrival)",
                reading.event_id, age_s, self.settings.reading_horizon_s,
            )
            residual = self._record_reading(track, reading, self.model, age_s=age_s)
        if self.timeline.readings_change_state:
            self._correct_at_arrival(track, reading, residual)

    def _correct_at_arrival(self, track: str, reading: Measurement, residual: Residual | None) -> None:
        """Assimilation of a reading older than the roll-back window (the one place for it).

        It corrects nothing: its residual is the event-time one (from the reading horizon),
        but a correction of the newest state could not be re-applied exactly by a later
        roll-back (the reading holds no place in the history), so the ensemble leaves it
        out and counts it (``readings_not_assimilated``). Open loop changes nothing anyway.
        """
        if self.model.ensemble is not None and not isinstance(reading, EnergyReading):
            self.counters.readings_not_assimilated += 1

    def _on_measurement_applied(self, track: str, item: AppliedItem) -> None:
        """A reading meets the track's state as of its event time: its residual, kept.

        The one place a reading touches the twin: called when its item is applied in its
        place, and again whenever a roll-back re-applies it (a late passage before it); the
        state it meets is then the re-computed one. Open loop: nothing of the model changes.
        An energy reading has no residual here (no attribution of P_rest yet).
        """
        reading = item.measurement
        if reading is None:
            return
        self._record_reading(track, reading, self.model)
        self._assimilate(track, item)

    def _record_reading(
        self, track: str, reading: Measurement, model: TwinModel, *, age_s: float | None = None
    ) -> Residual | None:
        """The residual of a reading predicted from ``model``'s state of ``track``, kept.

        ``age_s``: the reading meets the newest state, this far behind the watermark (s):
        marked ``as_of="arrival"``. An energy reading is attributed instead (None).
        """
        if isinstance(reading, EnergyReading):
            self._attribute_energy(track, reading, model)
            return None
        seen = observe(reading)
        predicted = predict(model, reading)
        residual = seen.measured - predicted
        entry = Residual(
            line=self.line_id, event_id=reading.event_id, time_ns=reading.time_ns, track=track,
            rail=reading.rail, chainage_m=reading.chainage_m, from_m=reading.from_m,
            to_m=reading.to_m, interface=reading.interface,
            curve=reading_curve(model, reading), quantity=seen.quantity,
            measured=seen.measured, sigma=seen.sigma, predicted=predicted, residual=residual,
            normalised=residual / seen.sigma, seq=self.seq + 1,  # the state after this event
            **({} if age_s is None else {"as_of": "arrival", "age_s": age_s}),
        )
        if self.residuals.record(entry):
            self._new_residuals = [r for r in self._new_residuals if r.event_id != entry.event_id]
            self._new_residuals.append(entry)
        return entry

    def _assimilate(self, track: str, item: AppliedItem) -> None:
        """With the ensemble on, the reading corrects the members and the twin (closed loop).

        After its residual (the innovation: the prediction before the update). The same
        on a roll-back's re-apply (``_replay``): the state before it is the same, so is the
        update. Off (``EnsembleParameters.members`` 0) nothing changes (open loop).
        """
        reading = item.measurement
        if reading is not None and self._reassimilate(self.model, track, reading):
            self._assimilated_tracks.add(track)

    @staticmethod
    def _reassimilate(model: TwinModel, track: str, reading: Measurement) -> bool:
        """A reading's correction of ``model`` (with an ensemble); whether it changed it.

        The live twin's (``_assimilate``) and the reading horizon's re-apply on its scratch
        model: the horizon keeps a corrected reading as an item (``keep_readings``) and its
        pre-states carry the members, so the rebuilt state is corrected as the live one was.
        """
        if isinstance(reading, EnergyReading) or model.ensemble is None:
            return False
        return assimilate(model, reading) is not None

    def _attribute_energy(self, track: str, reading: EnergyReading, model: TwinModel) -> None:
        """``P_rest`` of an energy reading attributed at the state it meets (kept, bounded).

        The consist and direction are those of the train's newest passage on the track in
        the roll-back history; without one there (not come yet, or older than the reorder
        window), a line of one consist is taken to run it forward (assumption: a train id
        does not say its consist); otherwise the reading is not attributed (a passage that
        comes later with an earlier time re-applies it).
        """
        passage = next(
            (i.passage for i in reversed(self.history.tracks[track])
             if i.passage is not None and i.passage.train_id == reading.train_id),
            None,
        )
        consists = self.model.line.config.consists
        if passage is not None:
            consist, direction = passage.consist, passage.direction
        elif len(consists) == 1:
            consist, direction = consists[0].id, "forward"
        else:
            log.info("energy reading %s: no passage of train %s on %s known: not attributed",
                     reading.event_id, reading.train_id, track)
            return
        try:
            found = attribute_energy(
                model.line, model, reading, consist=consist, direction=direction,
            )
        except ValueError as exc:  # a speed far from the consist's profile, say
            log.info("energy reading %s not attributed: %s", reading.event_id, exc)
            return
        report = EnergyAttributionReport(
            line=self.line_id, event_id=reading.event_id, time_ns=reading.time_ns,
            track=track, train_id=reading.train_id, from_m=reading.from_m, to_m=reading.to_m,
            p_rest_w=found.p_rest_w, sigma_w=found.sigma_w, contact_w=found.contact_w,
            dry_contact_w=found.dry_contact_w, predicted_change_w=found.predicted_change_w,
            per_curve_w=found.per_curve_w, shares=found.shares, seq=self.seq + 1,
        )
        old = self.energy.get(reading.event_id)
        if old is not None and old.model_dump(exclude={"seq"}) == report.model_dump(exclude={"seq"}):
            return
        self.energy[reading.event_id] = report
        if len(self.energy) > MAX_RESIDUALS:
            oldest = min(self.energy.values(), key=lambda r: (r.time_ns, r.event_id))
            del self.energy[oldest.event_id]
        self._new_energy = [r for r in self._new_energy if r.event_id != reading.event_id]
        self._new_energy.append(report)

    def _on_command(self, command: LubricatorCommand) -> DesiredSettings:
        """A command is a desired setting for the unit; the model's settings stay."""
        desired = self.device.desire(command, self.model.settings[command.lubricator])
        self.timeline.advance(command.time_ns)
        return desired

    def _on_report(self, report: ReportedSettings) -> None:
        """The unit applied a desired setting: from now on the model runs what it reports."""
        self.device.confirm(report)
        current = self.model.settings[report.lubricator]
        self.model.settings[report.lubricator] = current.model_copy(
            update={"controller": report.controller, "enabled": report.enabled}
        )
        self.timeline.advance(report.time_ns)

    def _apply(self, track: str, item: AppliedItem) -> None:
        """Change the model by one item (the timeline decides when); record health."""
        if item.measurement is not None:
            self._on_measurement_applied(track, item)
            return
        if item.weather is not None:
            self.model.apply_weather(track, item.weather)
        if item.passage is None:
            for dispense in item.dispenses:
                self.model.deposit(dispense)
            return
        expected = expected_grease_g(self.model, item.passage)
        self.last_results[track] = self.model.apply_passage(
            item.passage, item.dispenses, item.key
        )
        self.health.record_passage(item.passage.event_id, expected, item.dispenses)

    def _replay(self, track: str, item: AppliedItem) -> None:
        """Re-apply an item on the way from a checkpoint: the model's change only.

        It comes out as when it was last applied (its inputs are unchanged), so its health
        record and the track's newest result stay as they are (a reading's residual too).
        """
        if item.measurement is not None:
            self._assimilate(track, item)  # the model's change of a reading (ensemble on)
            return
        if item.weather is not None:
            self.model.apply_weather(track, item.weather)
        if item.passage is None:
            for dispense in item.dispenses:
                self.model.deposit(dispense)
            return
        self.model.apply_passage(item.passage, item.dispenses, item.key)

    # ----- state and views ---------------------------------------------------------------
    def snapshot(self) -> bytes:
        """The exact full state as ``.npz`` bytes; ``restore_handler`` gives it back bit for bit."""
        # the codec builds handlers, so it imports this module: import it when first used
        from services.core.state_codec import encode_handler

        return encode_handler(self)

    def current_fields(self, track: str, *, spread: bool = True) -> list[FieldUpdate]:
        """Both rails' fields of a track as they are now (``spread``: with the ensemble's)."""
        return track_fields(self.model, track, self.seq, self.watermark_ns, spread=spread)

    def lubricator_settings(self) -> dict[str, dict[str, object]]:
        """Per lubricator: reported (in use) and desired settings, pending and unconfirmed."""
        return self.device.view(
            self.model.settings, self.watermark_ns, int(self.settings.confirm_timeout_s * NS)
        )

    def lubricator_health(self) -> dict[str, dict[str, object]]:
        """Per lubricator: reservoir level, low-level alert, shots against settings."""
        return self.health.report(self.model)
