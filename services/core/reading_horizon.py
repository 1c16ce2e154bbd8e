"""The reading horizon: the state of a track as of any event time of the last two days.

A field reading is predicted from the state as of its event time (issue 13). Inside the
roll-back window the timeline has that state at hand (``services.core.ordering``). A reading
that arrives later - a morning tribometer campaign imported in the evening, the normal case -
finds its place gone from the roll-back history. The horizon keeps, per track, what the
history forgets: every change that leaves the history (it is final then: nothing re-applies
it) with what its re-application needs to come out as it did live, and every hour of event
time or so (``HORIZON_CHECKPOINT_S``, ``HORIZON_CHECKPOINT_ITEMS``) a copy of the track's
state before one of them (the pre-state the history held for it).

A late reading restores a COPY of the newest pre-state at or before its time into a scratch
model (never the live one), re-applies the changes after it up to the reading's time, and
is predicted there (``twin.observation``); the copy is dropped. The changes come out bit for
bit as live because their inputs are those the live model applied: the passage, its shots,
the weather, and the wheel version the train's wheels started from (wheel memory: the live
model forgets old wheel versions, ``TwinModel.forget_wheels_before``, so it is taken with
the change when the history forgets it - still held then, as a roll-back may need it).
Nothing else is needed: a passage's doses are its recorded shots, and ``apply_passage`` and
``deposit`` read the line's lubricators, not the settings reported since (checked).

Readings change nothing in open loop, so the horizon keeps none of them. With
assimilation (``readings_change_state``) a reading's correction is a change of the track
too: the horizon keeps it as an item and re-applies it through the ``reapply_reading`` hook.

Bounds: ``reading_horizon_s`` of event time behind the watermark (default 48 h), at most
``MAX_HORIZON_TRACK_BYTES`` per track and ``MAX_HORIZON_LINE_ITEM_BYTES`` of changes per line
(estimated like the history's caps, so the bounds do not depend on the run); beyond them,
a reading is predicted from the newest state and its residual says so (``as_of:
"arrival"``), counted (``Counters.readings_as_of_arrival``).
"""

import bisect
from collections.abc import Callable
from dataclasses import dataclass, field, fields

from schemas.measurements import Measurement
from services.core.history import NS, AppliedItem, state_bytes
from twin.events import Dispense, Passage, Weather
from twin.line_model import LineModel
from twin.model import TrackState, TwinModel, WheelVersion

ItemKey = tuple[int, int]

READING_HORIZON_S = 48 * 3600.0
"""Default reading horizon (s of event time behind the watermark). Assumption: a field
team's readings are imported the same day or the next (a campaign over a night shift, or
before a weekend); two days cover both with margin."""
HORIZON_CHECKPOINT_S = 3600.0
"""Event time between the horizon's kept pre-states (s). An engineering choice: a pre-state
is a copy of the track (about 0.25 MB on the demo line, ``state_bytes``), so 48 of them over
two days; a late reading re-applies at most an hour of the track's changes (some ten passages
on the demo line: p50 29 ms, p95 50 ms, benchmarks/measurements.py)."""
HORIZON_CHECKPOINT_ITEMS = 256
"""Most changes between two kept pre-states, whatever their time (a busy track): bounds a
late reading's re-applied changes."""
MAX_HORIZON_TRACK_BYTES = 64 << 20
"""Most bytes the horizon keeps per track, estimated (``item_bytes``, ``state_bytes``). Two
days of the demo line's T1 are about 14 MB (benchmarks/measurements.py: 5.3 MB over its
18 h day); 64 MiB leaves room for some four times its traffic or a longer track. Over it, the
oldest hour goes first (readings in it: as of arrival, counted)."""
MAX_HORIZON_LINE_ITEM_BYTES = 16 << 20
"""Most bytes of kept changes (``item_bytes``) over every track of a line: they go into the
handler snapshot's JSON header, which a restore accepts up to ``state_codec.MAX_META_BYTES``
(64 MiB); a quarter of it leaves the rest of the header its room. Over it, the oldest hour of
any track goes first."""

def event_fields(event: Passage | Dispense | Weather) -> dict[str, object]:
    """``dataclasses.asdict`` of an event, for its JSON form: the same keys, order and values.

    An event's fields are scalars and tuples of str, which ``json.dumps`` writes as asdict's
    copies; asdict's recursive deep copy made a third of a long line's end snapshot.
    """
    names = _FIELD_NAMES.get(type(event))
    if names is None:
        names = _FIELD_NAMES[type(event)] = tuple(f.name for f in fields(event))
    return {name: getattr(event, name) for name in names}


_FIELD_NAMES: dict[type, tuple[str, ...]] = {}

ReapplyReading = Callable[[TwinModel, str, Measurement], object]
"""Re-apply a reading's change of the state on a scratch model (assimilation only)."""


@dataclass(frozen=True)
class HorizonItem:
    """A change of a track that left the roll-back history, with what re-applying it needs.

    ``wheels_in``: the version the train's wheels started from when the passage was last
    applied live (None: clean wheels, or wheel memory off).
    """

    key: ItemKey
    passage: Passage | None
    dispenses: tuple[Dispense, ...]
    weather: Weather | None
    wheels_in: WheelVersion | None = None
    measurement: Measurement | None = None  # assimilation only (module docstring)


def item_bytes(item: HorizonItem) -> int:
    """Bytes an item holds, estimated: 1024, plus 512 per shot and 128 per wheel of its version.

    A deterministic figure (the cap does not depend on Python's object sizes), above the
    item's JSON in the handler snapshot (about 400 bytes a passage or shot, 45 a wheel).
    """
    wheels = 0 if item.wheels_in is None else len(item.wheels_in.mg) + len(item.wheels_in.tor_mg)
    return 1024 + 512 * len(item.dispenses) + 128 * wheels


@dataclass
class HorizonSegment:
    """A kept pre-state (the track before ``items[0]``) and the changes after it, in order."""

    pre: TrackState
    items: list[HorizonItem] = field(default_factory=list)
    item_meta: list[str] = field(default_factory=list, compare=False, repr=False)
    """The JSON texts of ``items[:len(item_meta)]``, made by the state codec as it first
    encodes them (a kept change never changes; ``services.core.state_codec``)."""

    @property
    def start_key(self) -> ItemKey:
        """Key of its first change."""
        return self.items[0].key

    def bytes(self) -> int:
        """Estimated bytes held."""
        return state_bytes(self.pre) + sum(item_bytes(i) for i in self.items)


@dataclass
class TrackHorizon:
    """One track's horizon.

    ``floor_key``: the newest change forgotten before the first segment (None: nothing
    forgotten, the first segment starts the track's record); a reading at or before it has
    no pre-state left.
    """

    segments: list[HorizonSegment] = field(default_factory=list)
    floor_key: ItemKey | None = None
    held_bytes: int = 0
    item_bytes: int = 0  # of the changes alone (the snapshot header's share)

    def drop_oldest(self) -> None:
        """Forget the oldest segment (another stays)."""
        gone = self.segments.pop(0)
        self.held_bytes -= gone.bytes()
        self.item_bytes -= sum(item_bytes(i) for i in gone.items)
        self.floor_key = gone.items[-1].key


class ReadingHorizon:
    """Per track, sparse pre-states and the changes after them (module docstring)."""

    def __init__(
        self,
        line: LineModel,
        horizon_ns: int,
        *,
        checkpoint_ns: int = int(HORIZON_CHECKPOINT_S * NS),
        checkpoint_items: int = HORIZON_CHECKPOINT_ITEMS,
        max_track_bytes: int = MAX_HORIZON_TRACK_BYTES,
        max_line_item_bytes: int = MAX_HORIZON_LINE_ITEM_BYTES,
    ) -> None:
        """A horizon of ``horizon_ns`` of event time (0: none kept) over ``line``'s tracks."""
        self.line = line
        self.horizon_ns = horizon_ns
        self.checkpoint_ns = checkpoint_ns
        self.checkpoint_items = checkpoint_items
        self.max_track_bytes = max_track_bytes
        self.max_line_item_bytes = max_line_item_bytes
        self.tracks: dict[str, TrackHorizon] = {t: TrackHorizon() for t in line.geometry}
        self.reapply_reading: ReapplyReading | None = None
        self._scratch: TwinModel | None = None

    # ----- taking what the history forgets -------------------------------------------------
    def take(
        self, track: str, forgotten: list[AppliedItem], model: TwinModel,
        *, keep_readings: bool = False,
    ) -> None:
        """Keep the changes the history of ``track`` forgets now (oldest first).

        ``keep_readings``: readings change the state (assimilation), kept as changes.

        Called before they go, so ``model`` still holds the wheel versions their passages
        started from; the first of them holds its pre-state (the history's first item does).
        """
        if self.horizon_ns <= 0:
            return
        held = self.tracks[track]
        for item in forgotten:
            if item.measurement is not None and not keep_readings:
                continue  # open loop: a reading changes nothing
            wheels_in = None
            if item.passage is not None and model.line.params.wheels.memory:
                before = model.wheels_before(item.passage.train_id, item.key)
                wheels_in = None if before is None else before.copy()
            kept = HorizonItem(
                item.key, item.passage, tuple(item.dispenses), item.weather, wheels_in,
                item.measurement,
            )
            if item.pre is not None and self._starts_segment(held, item.key):
                held.segments.append(HorizonSegment(item.pre))
                held.held_bytes += state_bytes(item.pre)
                # packed once here, not all at the next snapshot (the codec imports this module)
                from services.core.state_codec import prepack

                prepack(item.pre)
            if not held.segments:  # no pre-state to start from yet: nothing to re-apply it on
                held.floor_key = item.key
                continue
            held.segments[-1].items.append(kept)
            held.held_bytes += item_bytes(kept)
            held.item_bytes += item_bytes(kept)

    def _starts_segment(self, held: TrackHorizon, key: ItemKey) -> bool:
        if not held.segments:
            return True
        last = held.segments[-1]
        return (
            key[0] - last.start_key[0] >= self.checkpoint_ns
            or len(last.items) >= self.checkpoint_items
        )

    def trim(self, watermark_ns: int) -> None:
        """Forget what is older than the horizon, and the oldest hours over the byte cap.

        A segment goes once the next one starts at or before the horizon's edge (a reading at
        the edge still finds a pre-state at or before it); over ``max_track_bytes``, the
        oldest goes whatever its time; over ``max_line_item_bytes`` (every track's changes),
        the oldest of any track. A track's newest always stays.
        """
        edge_ns = watermark_ns - self.horizon_ns
        for held in self.tracks.values():
            segments = held.segments
            while len(segments) > 1 and (
                segments[1].start_key[0] <= edge_ns or held.held_bytes > self.max_track_bytes
            ):
                held.drop_oldest()
        while sum(h.item_bytes for h in self.tracks.values()) > self.max_line_item_bytes:
            droppable = [(h.segments[0].start_key, t) for t, h in self.tracks.items()
                         if len(h.segments) > 1]
            if not droppable:
                break
            self.tracks[min(droppable)[1]].drop_oldest()

    # ----- the state as of a reading --------------------------------------------------------
    def covers(self, track: str, key: ItemKey, watermark_ns: int) -> bool:
        """Whether the state of ``track`` as of ``key`` can be rebuilt from the horizon."""
        held = self.tracks.get(track)
        if held is None or not held.segments or key[0] < watermark_ns - self.horizon_ns:
            return False
        return held.floor_key is None or key > held.floor_key

    def state_at(self, track: str, key: ItemKey, watermark_ns: int) -> TwinModel | None:
        """A scratch model whose ``track`` is as of ``key``; None if not covered (``covers``).

        As of ``key``: after every change at or before it, rebuilt from the horizon.

        The live model is not touched. The scratch model is this horizon's own, reused: read
        it before the next call.
        """
        if not self.covers(track, key, watermark_ns):
            return None
        segments = self.tracks[track].segments
        index = max(0, bisect.bisect_right(segments, key, key=lambda s: s.start_key) - 1)
        segment = segments[index]
        scratch = self._scratch_model()
        scratch.restore_track_state(segment.pre)  # copies: the kept pre-state stays as it is
        for item in segment.items:
            if item.key > key:
                break
            self._reapply(scratch, track, item)
        return scratch

    def _scratch_model(self) -> TwinModel:
        if self._scratch is None:
            self._scratch = TwinModel(self.line)
        return self._scratch

    def _reapply(self, scratch: TwinModel, track: str, item: HorizonItem) -> None:
        """Re-apply a kept change on the scratch model as the live model applied it."""
        if item.measurement is not None:
            if self.reapply_reading is not None:
                self.reapply_reading(scratch, track, item.measurement)
            return
        if item.weather is not None:
            scratch.apply_weather(track, item.weather)
        if item.passage is None:
            for dispense in item.dispenses:
                scratch.deposit(dispense)
            return
        # the train's wheels as they came in live: only that version, so nothing else of
        # the scratch model's fleet can be taken for it
        train = item.passage.train_id
        scratch.wheels = {} if item.wheels_in is None else {train: [item.wheels_in.copy()]}
        scratch.apply_passage(item.passage, list(item.dispenses), item.key)

    # ----- figures --------------------------------------------------------------------------
    def track_bytes(self, track: str) -> int:
        """Estimated bytes held for ``track``."""
        return self.tracks[track].held_bytes

    def oldest_ns(self, track: str) -> int | None:
        """Event time of the oldest change kept for ``track`` (None: none)."""
        segments = self.tracks[track].segments
        return segments[0].start_key[0] if segments else None
