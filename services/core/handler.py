"""The one handler of the twin: state + one event -> new state + outputs (SPEC §5).

The live daemon drives it from Zenoh, offline replay from an MCAP file and what-if from
generated passages; all three see the same behaviour because there is only this one.

Semantics (all windows in event time, so a replay at any speed gives the live result):

- The *watermark* is the latest event time seen. Passages count at their exit time.
- A dispense that names a train waits for that train's passage (``dispense_wait_s``) and is
  applied within it. If the passage was already applied less than ``reorder_window_s``
  before the watermark, the track is rolled back to its state before that passage and the
  passage and everything after it on that track are re-applied with the dose; the corrected
  fields are published with a new sequence number. Later than that it goes on the rail at
  once and is counted as late.
- A dispense that names no train goes on the rail at its own time; so does one whose train
  has not come when its wait runs out. "At its own time" holds exactly while that time is
  inside the reorder window (roll-back and re-apply); older, it is applied at once.
- A passage that arrives out of order inside the window is put in its place the same way;
  one older than the window is applied at once and counted as late.
- Duplicate event ids are ignored and counted. Bad input becomes an error output; the
  handler never raises on input.
"""

import base64
import bisect
import io
import json
import logging
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from schemas.events import (
    MAX_PAYLOAD_BYTES,
    Ack,
    DispenseEvent,
    ErrorReport,
    LubricatorCommand,
    PassageEvent,
)
from schemas.lubricator import PulseController
from twin.controllers import lubricator_dispenses
from twin.events import Dispense, Passage, Target
from twin.line_model import LineModel
from twin.model import PassageResult, TrackState, TwinError, TwinModel, TwinSnapshot

log = logging.getLogger(__name__)

NS = 1_000_000_000
PAST_TRAINS_NS = 86_400 * NS
"""How long an applied train is remembered, to recognise its late dispenses (ns)."""
InputKind = Literal["passage", "dispense", "command"]
Event = PassageEvent | DispenseEvent | LubricatorCommand


@dataclass(frozen=True)
class HandlerSettings:
    """Event-time windows of the handler (s) and health thresholds."""

    reorder_window_s: float = 120.0
    dispense_wait_s: float = 1800.0
    health_window_trains: int = 12
    health_tolerance: float = 0.25


@dataclass
class FieldUpdate:
    """A rail's fields after a state change: mu (-) and lubricant (mg per segment)."""

    track: str
    rail: str
    seq: int
    event_time_ns: int
    mu: npt.NDArray[np.float32]
    lubricant_mg: npt.NDArray[np.float32]


@dataclass
class Outputs:
    """What one handled message produced."""

    fields: list[FieldUpdate] = field(default_factory=list)
    acks: list[Ack] = field(default_factory=list)
    errors: list[ErrorReport] = field(default_factory=list)
    changed_tracks: set[str] = field(default_factory=set)
    accepted: bool = False
    duplicate: bool = False


@dataclass
class _Item:
    """An applied change of one track, kept while it can still be rolled back."""

    time_ns: int
    order: int  # arrival order, to break ties in event time
    passage: Passage | None
    dispenses: list[Dispense]
    pre: TrackState | None = None

    @property
    def key(self) -> tuple[int, int]:
        return (self.time_ns, self.order)


@dataclass
class Counters:
    """Event counts since the state began."""

    accepted: int = 0
    rejected: int = 0
    duplicates: int = 0
    passages_applied: int = 0
    reapplied: int = 0
    late_dispenses: int = 0
    orphan_dispenses: int = 0
    late_passages: int = 0


@dataclass
class LubricatorHealth:
    """Reported shots against what the lubricator is set to do, over recent trains.

    One entry per passage: (passage event id, expected g, reported g); a re-applied passage
    replaces its entry.
    """

    trains: deque[tuple[str, float, float]]

    def record(self, passage_id: str, expected_g: float, reported_g: float) -> None:
        """Record (or correct) one passage's figures."""
        for k, (pid, _, _) in enumerate(self.trains):
            if pid == passage_id:
                self.trains[k] = (passage_id, expected_g, reported_g)
                return
        self.trains.append((passage_id, expected_g, reported_g))


class TwinHandler:
    """The twin state of one line plus the bookkeeping of event-time windows."""

    def __init__(self, model: TwinModel, settings: HandlerSettings | None = None) -> None:
        self.model = model
        self.settings = settings or HandlerSettings()
        self.seq = 0
        self.watermark_ns = 0
        self.seen_ids: set[str] = set()
        self.counters = Counters()
        self.last_event_id: str | None = None
        self._pending: dict[str, list[Dispense]] = {}  # train id -> dispenses waiting for it
        self._history: dict[str, list[_Item]] = {track: [] for track in model.line.geometry}
        self._applied_trains: dict[str, tuple[str, _Item]] = {}
        self._past_trains: dict[str, int] = {}  # train id -> exit time, after the window
        self._past_order: deque[tuple[int, str]] = deque()  # the same, oldest first
        self._order = 0
        window = self.settings.health_window_trains
        self.health: dict[str, LubricatorHealth] = {
            lub: LubricatorHealth(deque(maxlen=window))
            for lub in model.settings
        }
        self.reported_reservoir: set[str] = set()
        self.last_results: dict[str, PassageResult] = {}  # newest applied passage per track

    @property
    def line_id(self) -> str:
        """Id of the line this handler owns."""
        return self.model.line.id

    # ----- entry points ------------------------------------------------------------------
    def handle_raw(self, kind: InputKind, payload: bytes, topic: str = "") -> Outputs:
        """Parse and apply one message from the bus; bad input becomes an error output."""
        try:
            event = parse_event(kind, payload)
        except InputError as exc:
            return self._reject(topic or kind, str(exc), payload)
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
            self._check_references(event)
        except TwinError as exc:
            return self._reject(topic or kind, str(exc), payload or _dump(event), event_id)
        return None

    def handle(self, event: Event, *, topic: str = "", payload: bytes = b"") -> Outputs:
        """Apply one validated event or command (``admit`` first, then the change)."""
        refused = self.admit(event, topic=topic, payload=payload)
        if refused is not None:
            return refused
        event_id, kind = event_identity(event)
        out = Outputs(accepted=True)
        self.seen_ids.add(event_id)
        self.counters.accepted += 1
        self.last_event_id = event_id
        if isinstance(event, PassageEvent):
            self._on_passage(event, out)
        elif isinstance(event, DispenseEvent):
            self._on_dispense(event, out)
        else:
            self._on_command(event)
        self._expire_pending(out)
        self._prune()
        self.seq += 1
        for track in sorted(out.changed_tracks):
            out.fields.extend(self.current_fields(track))
        out.acks.append(Ack(event_id=event_id, kind=kind, seq=self.seq))
        return out

    # ----- events ------------------------------------------------------------------------
    def _on_passage(self, event: PassageEvent, out: Outputs) -> None:
        passage = Passage(
            event_id=event.event_id,
            track=event.track,
            consist=event.consist,
            train_id=event.train_id,
            entry_time_ns=event.entry_time_ns,
            exit_time_ns=event.exit_time_ns,
            direction=event.direction or "forward",
            mean_speed_m_s=event.mean_speed_m_s,
        )
        self._advance_watermark(passage.exit_time_ns)
        waiting = self._pending.pop(passage.train_id, [])
        mine = [d for d in waiting if self.model.line.lubricators[d.lubricator].track == passage.track]
        others = [d for d in waiting if d not in mine]
        if others:
            self._pending[passage.train_id] = others
        item = _Item(passage.exit_time_ns, self._next_order(), passage, mine)
        if not self._insert(passage.track, item, out):
            self.counters.late_passages += 1
        self._applied_trains[passage.train_id] = (passage.track, item)
        self.counters.passages_applied += 1

    def _on_dispense(self, event: DispenseEvent, out: Outputs) -> None:
        dispense = self._dispense(event)
        self._advance_watermark(dispense.time_ns)
        if event.reservoir_kg is not None:
            self.reported_reservoir.add(dispense.lubricator)
        track = self.model.line.lubricators[dispense.lubricator].track
        if dispense.train_id is None:
            self._deposit_at(track, dispense, out)
            return
        applied = self._applied_trains.get(dispense.train_id)
        if applied is None and dispense.train_id not in self._past_trains:
            self._pending.setdefault(dispense.train_id, []).append(dispense)
            return
        applied_track, item = applied if applied is not None else ("", None)
        history = self._history.get(applied_track, [])
        if applied_track == track and item is not None and item in history:
            item.dispenses.append(dispense)
            self._replay_from(track, history.index(item), out)
            self.counters.reapplied += 1
        else:
            self.counters.late_dispenses += 1
            self._apply_late(track, _Item(dispense.time_ns, self._next_order(), None, [dispense]), out)

    def _on_command(self, command: LubricatorCommand) -> None:
        current = self.model.settings[command.lubricator]
        changes: dict[str, object] = {}
        if command.controller is not None:
            changes["controller"] = command.controller
        if command.enabled is not None:
            changes["enabled"] = command.enabled
        self.model.settings[command.lubricator] = current.model_copy(update=changes)
        self._advance_watermark(command.time_ns)

    # ----- the event-time machinery ------------------------------------------------------
    def _insert(self, track: str, item: _Item, out: Outputs) -> bool:
        """Apply ``item`` in its event-time place; False if it came too late for that."""
        history = self._history[track]
        position = bisect.bisect_right([i.key for i in history], item.key)
        if position == len(history):
            self._apply_now(track, item, out)
            return True
        if item.time_ns < self._window_start_ns():
            self._apply_late(track, item, out)
            return False
        history.insert(position, item)
        self._replay_from(track, position, out)
        return True

    def _apply_late(self, track: str, item: _Item, out: Outputs) -> None:
        """Apply at once an item too old for its place; it sorts after the newest."""
        history = self._history[track]
        if history:
            item.time_ns = max(item.time_ns, history[-1].time_ns)
        self._apply_now(track, item, out)

    def _apply_now(self, track: str, item: _Item, out: Outputs) -> None:
        item.pre = self.model.track_state(track)
        self._apply(track, item)
        self._history[track].append(item)
        out.changed_tracks.add(track)

    def _replay_from(self, track: str, position: int, out: Outputs) -> None:
        """Roll the track back to before ``position`` and re-apply everything from there."""
        history = self._history[track]
        start = history[position + 1].pre if history[position].pre is None else history[position].pre
        assert start is not None
        self.model.restore_track_state(start)
        for item in history[position:]:
            item.pre = self.model.track_state(track)
            self._apply(track, item)
        out.changed_tracks.add(track)

    def _apply(self, track: str, item: _Item) -> None:
        if item.passage is None:
            for dispense in item.dispenses:
                self.model.deposit(dispense)
            return
        expected = self._expected_g(item.passage)
        self.last_results[track] = self.model.apply_passage(item.passage, item.dispenses)
        reported: dict[str, float] = {}
        for dispense in item.dispenses:
            reported[dispense.lubricator] = reported.get(dispense.lubricator, 0.0) + dispense.mass_g
        for lub_id, expected_g in expected.items():
            self.health[lub_id].record(
                item.passage.event_id, expected_g, reported.get(lub_id, 0.0)
            )

    def _expected_g(self, passage: Passage) -> dict[str, float]:
        """Grease each lubricator of the track is set to give this passage (g)."""
        contact = self.model.passage_contact(passage)
        expected = {}
        for lub_id, lub in self.model.settings.items():
            if lub.track != passage.track:
                continue
            shots = lubricator_dispenses(
                lub, passage, self.model.trains_seen[lub_id], contact, float("inf")
            )
            expected[lub_id] = sum(d.mass_g for d in shots)
        return expected

    def _deposit_at(self, track: str, dispense: Dispense, out: Outputs) -> None:
        self._insert(track, _Item(dispense.time_ns, self._next_order(), None, [dispense]), out)

    def _expire_pending(self, out: Outputs) -> None:
        wait_ns = int(self.settings.dispense_wait_s * NS)
        for train_id in list(self._pending):
            keep = []
            for dispense in self._pending[train_id]:
                if dispense.time_ns + wait_ns <= self.watermark_ns:
                    self.counters.orphan_dispenses += 1
                    track = self.model.line.lubricators[dispense.lubricator].track
                    self._deposit_at(track, dispense, out)
                else:
                    keep.append(dispense)
            if keep:
                self._pending[train_id] = keep
            else:
                del self._pending[train_id]

    def _prune(self) -> None:
        start = self._window_start_ns()
        for track, history in self._history.items():
            cut = 0
            while cut < len(history) - 1 and history[cut].time_ns < start:
                cut += 1
            if cut:
                for item in history[:cut]:
                    if item.passage is not None:
                        self._applied_trains.pop(item.passage.train_id, None)
                        self._remember_train(item.passage.train_id, item.passage.exit_time_ns)
                del history[:cut]
            # the newest item stays so a late event still finds its place after it
            del track
        # trains whose dispenses can still come late: a day of event time
        forget = self.watermark_ns - PAST_TRAINS_NS
        while self._past_order and self._past_order[0][0] < forget:
            exit_ns, train = self._past_order.popleft()
            if self._past_trains.get(train) == exit_ns:  # not remembered again since
                del self._past_trains[train]

    def _remember_train(self, train_id: str, exit_ns: int) -> None:
        self._past_trains[train_id] = exit_ns
        self._past_order.append((exit_ns, train_id))

    def _window_start_ns(self) -> int:
        return self.watermark_ns - int(self.settings.reorder_window_s * NS)

    def _advance_watermark(self, time_ns: int) -> None:
        self.watermark_ns = max(self.watermark_ns, time_ns)

    def _next_order(self) -> int:
        self._order += 1
        return self._order

    # ----- validation --------------------------------------------------------------------
    def _check_references(self, event: Event) -> None:
        line = self.model.line
        if isinstance(event, PassageEvent):
            probe = Passage(
                event.event_id, event.track, event.consist, event.train_id,
                event.entry_time_ns, event.exit_time_ns, event.direction or "forward",
                event.mean_speed_m_s,
            )
            self.model.passage_contact(probe)  # raises TwinError on unknown track/consist/speed
            return
        if event.lubricator not in line.lubricators:
            raise TwinError(
                f"unknown lubricator {event.lubricator!r}, expected one of "
                f"{sorted(line.lubricators)[:20]}"
            )
        if isinstance(event, DispenseEvent):
            lub = self.model.settings[event.lubricator]
            if event.rails is not None and not set(event.rails) <= set(lub.rails):
                raise TwinError(
                    f"dispense {event.event_id}: lubricator {lub.id} greases rails "
                    f"{list(lub.rails)}, not {list(event.rails)}"
                )
            if event.pulses is not None and not isinstance(lub.controller, PulseController):
                raise TwinError(
                    f"dispense {event.event_id}: pulses given, but lubricator {lub.id} has a "
                    f"{lub.controller.type} controller; give mass_g"
                )

    def _dispense(self, event: DispenseEvent) -> Dispense:
        lub = self.model.settings[event.lubricator]
        if event.mass_g is not None:
            mass_g = event.mass_g
        else:
            assert isinstance(lub.controller, PulseController) and event.pulses is not None
            mass_g = event.pulses * lub.controller.pulse_volume_cm3 * lub.controller.grease_density_g_cm3
        default_target: Target = "rail" if isinstance(lub.controller, PulseController) else "wheels"
        return Dispense(
            event_id=event.event_id,
            lubricator=event.lubricator,
            time_ns=event.time_ns,
            mass_g=mass_g,
            target=event.target or default_target,
            rails=event.rails or lub.rails,
            train_id=event.train_id,
            reservoir_kg=event.reservoir_kg,
        )

    def _reject(self, topic: str, reason: str, payload: bytes, event_id: str | None = None) -> Outputs:
        self.counters.rejected += 1
        out = Outputs()
        out.errors.append(error_report(self.line_id, topic, reason, payload, event_id))
        log.info("rejected message on %s: %s", topic, reason)
        return out

    # ----- snapshots ---------------------------------------------------------------------
    def snapshot(self) -> bytes:
        """The exact full state, as ``.npz`` bytes.

        Model arrays and counters, pending dispenses, roll-back history with its pre-states,
        seen ids, health: ``restore`` gives it back bit for bit.
        """
        arrays: dict[str, npt.NDArray[Any]] = {
            "model": np.frombuffer(self.model.snapshot().to_bytes(), dtype=np.uint8),
        }
        history = {}
        for track, items in self._history.items():
            rows = []
            for k, item in enumerate(items):
                pre_key = None
                if item.pre is not None:
                    pre_key = f"pre/{track}/{k}"
                    for rail, array in item.pre.rail_mg.items():
                        arrays[f"{pre_key}/{rail}"] = array
                rows.append({
                    "time_ns": item.time_ns,
                    "order": item.order,
                    "passage": None if item.passage is None else asdict(item.passage),
                    "dispenses": [asdict(d) for d in item.dispenses],
                    "pre": None if item.pre is None else {
                        "key": pre_key,
                        "trains_seen": item.pre.trains_seen,
                        "reservoir_g": {k2: v.hex() for k2, v in item.pre.reservoir_g.items()},
                        "passages": item.pre.passages,
                    },
                })
            history[track] = rows
        meta = {
            "line_id": self.line_id,
            "seq": self.seq,
            "watermark_ns": self.watermark_ns,
            "seen_ids": sorted(self.seen_ids),
            "counters": asdict(self.counters),
            "last_event_id": self.last_event_id,
            "order": self._order,
            "pending": {t: [asdict(d) for d in ds] for t, ds in self._pending.items()},
            "history": history,
            "applied_trains": {
                train: [track, self._history[track].index(item)]
                for train, (track, item) in self._applied_trains.items()
                if item in self._history[track]
            },
            "past_trains": self._past_trains,
            "health": {lub: list(h.trains) for lub, h in self.health.items()},
            "reported_reservoir": sorted(self.reported_reservoir),
        }
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        buffer = io.BytesIO()
        np.savez(buffer, allow_pickle=False, **arrays)
        return buffer.getvalue()

    @classmethod
    def restore(
        cls, line: LineModel, data: bytes, settings: HandlerSettings | None = None
    ) -> "TwinHandler":
        """A handler holding exactly the state ``snapshot`` saved."""
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            meta = json.loads(npz["meta"].tobytes().decode())
            model = TwinModel.restore(line, TwinSnapshot.from_bytes(npz["model"].tobytes()))
            handler = cls(model, settings)
            for track, rows in meta["history"].items():
                items = []
                for row in rows:
                    pre = None
                    if row["pre"] is not None:
                        key = row["pre"]["key"]
                        pre = TrackState(
                            track=track,
                            rail_mg={r: np.array(npz[f"{key}/{r}"]) for r in ("left", "right")},
                            trains_seen=row["pre"]["trains_seen"],
                            reservoir_g={
                                k: float.fromhex(v) for k, v in row["pre"]["reservoir_g"].items()
                            },
                            passages=row["pre"]["passages"],
                        )
                    items.append(_Item(
                        row["time_ns"], row["order"],
                        None if row["passage"] is None else Passage(**row["passage"]),
                        [_dispense_from_dict(d) for d in row["dispenses"]],
                        pre,
                    ))
                handler._history[track] = items
        handler.seq = meta["seq"]
        handler.watermark_ns = meta["watermark_ns"]
        handler.seen_ids = set(meta["seen_ids"])
        handler.counters = Counters(**meta["counters"])
        handler.last_event_id = meta["last_event_id"]
        handler._order = meta["order"]
        handler._pending = {
            t: [_dispense_from_dict(d) for d in ds] for t, ds in meta["pending"].items()
        }
        handler._applied_trains = {
            train: (track, handler._history[track][index])
            for train, (track, index) in meta["applied_trains"].items()
        }
        for train, exit_ns in meta["past_trains"].items():
            handler._remember_train(train, int(exit_ns))
        for lub, rows in meta["health"].items():
            handler.health[lub].trains.extend(tuple(r) for r in rows)
        handler.reported_reservoir = set(meta["reported_reservoir"])
        return handler

    # ----- outputs -----------------------------------------------------------------------
    def current_fields(self, track: str) -> list[FieldUpdate]:
        """Both rails' fields of a track as they are now."""
        return [
            FieldUpdate(
                track=track,
                rail=rail,
                seq=self.seq,
                event_time_ns=self.watermark_ns,
                mu=self.model.mu_field(track, rail).astype("<f4"),
                lubricant_mg=self.model.rail_mg(track, rail).astype("<f4"),
            )
            for rail in ("left", "right")
        ]

    def lubricator_health(self) -> dict[str, dict[str, object]]:
        """Per lubricator: reservoir level, low-level alert, shots against settings."""
        report: dict[str, dict[str, object]] = {}
        for lub_id, lub in self.model.settings.items():
            level_kg = self.model.reservoir_g[lub_id] / 1000.0
            health = self.health[lub_id]
            expected = float(sum(e for _, e, _ in health.trains))
            reported = float(sum(r for _, _, r in health.trains))
            tolerance = self.settings.health_tolerance
            if not lub.enabled:
                flag = "disabled"
            elif not health.trains:
                flag = "no trains yet"
            elif expected > 0.0 and reported == 0.0:
                flag = "no shots reported (empty, stuck or not reporting)"
            elif abs(reported - expected) > tolerance * max(expected, 1e-9):
                flag = "shots differ from settings"
            else:
                flag = "ok"
            report[lub_id] = {
                "reservoir_kg": level_kg,
                "reservoir_source": "reported" if lub_id in self.reported_reservoir else "modelled",
                "low_level": level_kg < lub.reservoir.low_level_kg,
                "expected_g": expected,
                "reported_g": reported,
                "trains": len(health.trains),
                "status": flag,
            }
        return report


def event_identity(event: Event) -> tuple[str, InputKind]:
    """The id and kind of an event or command."""
    if isinstance(event, PassageEvent):
        return event.event_id, "passage"
    if isinstance(event, DispenseEvent):
        return event.event_id, "dispense"
    return event.command_id, "command"


class InputError(ValueError):
    """A message that is not a valid event; the text says what was wrong and what was expected."""


MODELS: dict[InputKind, type[PassageEvent] | type[DispenseEvent] | type[LubricatorCommand]] = {
    "passage": PassageEvent,
    "dispense": DispenseEvent,
    "command": LubricatorCommand,
}


def parse_event(kind: InputKind, payload: bytes) -> Event:
    """Validate a JSON payload as an event of ``kind``; ``InputError`` says what was wrong."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise InputError(
            f"payload of {len(payload)} bytes is larger than the {MAX_PAYLOAD_BYTES} accepted"
        )
    try:
        text = payload.decode("utf-8")
        json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"payload is not UTF-8 JSON ({exc}); expected a JSON object") from None
    except RecursionError:
        raise InputError("payload is JSON nested too deeply; expected a flat JSON object") from None
    try:
        return MODELS[kind].model_validate_json(text)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(object)'}: {e['msg']}" for e in exc.errors()
        )
        raise InputError(f"invalid {kind} event: {problems}") from None


def error_report(
    line: str, topic: str, reason: str, payload: bytes, event_id: str | None = None
) -> ErrorReport:
    """An error message with the payload truncated to 1 KiB (base64 if not text)."""
    head = payload[:1024]
    try:
        text, encoding = head.decode("utf-8"), "utf-8"
    except UnicodeDecodeError:
        text, encoding = base64.b64encode(head).decode("ascii"), "base64"
    return ErrorReport(
        line=line, topic=topic, reason=reason, payload=text,
        payload_encoding=encoding,
        event_id=event_id,
    )


def _dispense_from_dict(data: dict[str, Any]) -> Dispense:
    return Dispense(**{**data, "rails": tuple(data["rails"])})


def _dump(event: Event) -> bytes:
    return event.model_dump_json().encode()
