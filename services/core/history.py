"""The handler's memory: what can still be rolled back, which trains ran, which shots wait.

Per track, the applied items of the reorder window with the track state before each; the
trains applied inside the window (to find the passage a late dispense belongs to) and, for a
day of event time after it, the trains already past (their late dispenses are not kept
waiting); dispenses that wait for their train's passage.
"""

import heapq
from collections.abc import Callable, Iterable, Iterator
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field

from schemas.measurements import Measurement
from twin.events import Dispense, Passage, Weather
from twin.model import TrackState


def state_bytes(state: TrackState) -> int:
    """Bytes a pre-state holds, estimated: its rail arrays plus 1 KiB of the rest.

    The rail arrays are the gauge face's, the top of rail's (``tor_mg``; empty while the
    top of rail is clean) and the ensemble's members (``members``; empty with it off, and
    ``tor_members``, their top of rail where it holds product): with 16 members a pre-state
    weighs about 9 times more, so the byte cap keeps fewer items.
    """
    arrays = [*state.rail_mg.values(), *state.tor_mg.values(), *state.members.values(),
              *(state.tor_members or {}).values()]
    return sum(int(a.nbytes) for a in arrays) + 1024

NS = 1_000_000_000
PAST_TRAINS_NS = 86_400 * NS
"""How long an applied train is remembered, to recognise its late dispenses (ns)."""

MAX_TRACK_ITEMS = 4096
"""Most items one track keeps for roll-back (assumption: a day-long reorder window of a busy
track is some hundreds of passages and their shots). The oldest go first, as if out of the
window: an event older than what is kept is applied at once and counted late (at the edge)."""
MAX_TRACK_PRE_BYTES = 32 << 20
"""Most bytes of pre-states one track could keep for roll-back, counted as if every item held
one (``state_bytes`` each); reached before ``MAX_TRACK_ITEMS`` on a long track, handled the
same way. Counted so, the caps do not depend on the checkpoint spacing (``CHECKPOINT_EVERY``):
every spacing gives the same result, and the bytes actually held are about 1/K of this."""
CHECKPOINT_EVERY = 16
"""Default spacing of kept pre-states in a track's roll-back history (items).

An engineering choice, not physics: a pre-state is a full copy of the track (its rail arrays,
about 90 kB on the demo line), the inputs of an item some hundred bytes. Keeping one every
K items divides the history's memory by about K; a late event then re-applies at most K - 1
items more than with a pre-state on every item (each some tens of microseconds to a
millisecond). 16 keeps the flood of ``benchmarks/bounds.py`` at a few MB and a late event's
extra work under the daemon's p99 target; 1 is the old behaviour (a pre-state per item)."""
MAX_CHECKPOINT_EVERY = 1024
"""Largest spacing accepted (items): beyond it a late event could re-apply a whole track."""

MAX_WAITING_PER_LUBRICATOR = 64
"""Most dispenses of one lubricator kept waiting for their trains (assumption: a unit fires
for the train on it, a few at most wait at once). One more goes on the rail at its own time,
as if its wait had run out (counted as an orphan)."""
_NONE_WAITING = 2**63  # the next expiry when nothing waits (after every possible event time)


DEDUPE_HORIZON_S = 7 * 86_400.0
"""How long, in event time behind the watermark, an accepted event's id is remembered (s).

A sender re-sends what has no ack: after a lost ack, a network cut or a sender restart,
within minutes; after a wayside unit stored its events through an outage, within days. A
week covers a long weekend's outage with margin, and the set then holds about a week of ids
(some tens of thousands per line), not a year's.
"""


class SeenIds(AbstractSet[str]):
    """The ids of accepted events, each with its event time; the old ones expire.

    An id is kept while its event time is at or after the cutoff ``expire`` is given
    (``watermark - horizon``), and forgotten once it is older. Which ids are held depends only
    on the (id, time) pairs and the cutoff, so a restored set expires exactly as the live one.
    """

    def __init__(self, items: Iterable[tuple[str, int]] = ()) -> None:
        self._time_ns: dict[str, int] = {}
        for event_id, time_ns in items:
            self._time_ns.setdefault(event_id, int(time_ns))
        self._heap = [(t, i) for i, t in self._time_ns.items()]
        heapq.heapify(self._heap)

    @classmethod
    def _from_iterable(cls, it: Iterable[str]) -> set[str]:  # type: ignore[override]
        return set(it)  # set operations (&, -) give plain sets of ids

    def __contains__(self, event_id: object) -> bool:
        return event_id in self._time_ns

    def __iter__(self) -> Iterator[str]:
        return iter(self._time_ns)

    def __len__(self) -> int:
        return len(self._time_ns)

    def add(self, event_id: str, time_ns: int) -> None:
        """Remember an id with its event time (ns); an id already held keeps its first time."""
        if event_id not in self._time_ns:
            self._time_ns[event_id] = time_ns
            heapq.heappush(self._heap, (time_ns, event_id))

    def time_ns(self, event_id: str) -> int:
        """The event time (ns) an id was remembered with."""
        return self._time_ns[event_id]

    def expire(self, cutoff_ns: int) -> int:
        """Forget every id whose event time is before ``cutoff_ns``; how many went."""
        gone = 0
        while self._heap and self._heap[0][0] < cutoff_ns:
            time_ns, event_id = heapq.heappop(self._heap)
            if self._time_ns.get(event_id) == time_ns:
                del self._time_ns[event_id]
                gone += 1
        return gone

    def pairs(self) -> list[tuple[str, int]]:
        """(id, event time ns) of every id held, by id."""
        return sorted(self._time_ns.items())


@dataclass
class AppliedItem:
    """An applied change of one track, kept while it can still be rolled back.

    A passage with the dispenses that belong to it, dispenses on their own (no passage), a
    weather event's part on this track (``weather``), or a field reading (``measurement``:
    it changes nothing, its prediction is taken from the state it meets, services.core
    .handler); ``pre`` is the track's state before
    it, kept only on checkpoints (the first item of a track and then about every
    ``CHECKPOINT_EVERY`` items; ``services.core.ordering``), None on the others.
    """

    time_ns: int
    order: int  # arrival order, to break ties in event time
    passage: Passage | None
    dispenses: list[Dispense]
    pre: TrackState | None = None
    weather: Weather | None = None
    measurement: Measurement | None = None
    spare: TrackState | None = field(default=None, repr=False, compare=False)
    """The track's state before the item as it was applied, kept although the item is no
    checkpoint (``EventTimeline.keep_spares``, offline replay): what ``_ensure_pre`` would
    re-apply the items from the checkpoint to rebuild. Never part of a snapshot; dropped
    when a roll-back re-applies the item (its state before may then change)."""

    @property
    def key(self) -> tuple[int, int]:
        """Sort key: event time (ns), then arrival order."""
        return (self.time_ns, self.order)


@dataclass
class History:
    """The handler's memory of the reorder window (module docstring)."""

    tracks: dict[str, list[AppliedItem]]
    pending: dict[str, list[Dispense]] = field(default_factory=dict)  # train id -> its dispenses
    applied_trains: dict[str, tuple[str, AppliedItem]] = field(default_factory=dict)
    past_trains: dict[str, int] = field(default_factory=dict)  # train id -> exit time (ns)
    # the same as a heap by (exit, train): forgetting does not depend on the order trains were
    # remembered in (a circulating train is remembered again; a restored state has one entry)
    past_order: list[tuple[int, str]] = field(default_factory=list)
    order: int = 0  # arrival order of the newest item
    # per track: the key of the newest item dropped by a cap (MAX_TRACK_*) while still inside
    # the window; an item sorting before it has lost its place and is applied late
    cut_keys: dict[str, tuple[int, int]] = field(default_factory=dict)
    # earliest time among the waiting dispenses, or None (not known: the next call finds it)
    _next_expiry_ns: int | None = None
    # dispenses waiting per lubricator, or None (not known: the next call counts them); the
    # bound of ``wait_for_train`` reads it on every dispense
    _waiting: dict[str, int] | None = field(default=None, repr=False, compare=False)

    @classmethod
    def empty(cls, tracks: Iterable[str]) -> "History":
        """No memory yet, for a line with these tracks."""
        return cls({track: [] for track in tracks})

    def new_item(
        self, time_ns: int, passage: Passage | None, dispenses: list[Dispense],
        weather: Weather | None = None, measurement: Measurement | None = None,
    ) -> AppliedItem:
        """A change not yet applied, numbered in arrival order.

        A reading takes the number of the newest change without counting one of its own:
        the numbers are part of the keys the model stores wheels under, so a run with
        readings numbers its changes as one without. It sorts after the changes that came
        before it at its time, and before those that come after.
        """
        if measurement is None:
            self.order += 1
        return AppliedItem(
            time_ns, self.order, passage, dispenses, weather=weather, measurement=measurement
        )

    # ----- trains --------------------------------------------------------------------------
    def applied(self, train_id: str) -> tuple[str, AppliedItem] | None:
        """(track, item) of the train's passage while it is inside the window, else None."""
        return self.applied_trains.get(train_id)

    def has_run(self, train_id: str) -> bool:
        """Whether the train's passage was applied (inside the window or remembered after)."""
        return train_id in self.applied_trains or train_id in self.past_trains

    def newest_exit_ns(self, train_id: str) -> int | None:
        """Exit time of the train's newest passage applied or remembered (ns; None: not run)."""
        exits = []
        applied = self.applied_trains.get(train_id)
        if applied is not None and applied[1].passage is not None:
            exits.append(applied[1].passage.exit_time_ns)
        if train_id in self.past_trains:
            exits.append(self.past_trains[train_id])
        return max(exits, default=None)

    def mark_applied(self, track: str, item: AppliedItem) -> None:
        """Note the item's passage as its train's."""
        assert item.passage is not None
        self.applied_trains[item.passage.train_id] = (track, item)

    def remember_train(self, train_id: str, exit_ns: int) -> None:
        """Remember a train that left the window, until a day of event time after its exit."""
        exit_ns = max(exit_ns, self.past_trains.get(train_id, exit_ns))  # its newest passage
        self.past_trains[train_id] = exit_ns
        heapq.heappush(self.past_order, (exit_ns, train_id))

    # ----- dispenses waiting for their train ----------------------------------------------------
    def wait_for_train(self, dispense: Dispense) -> bool:
        """Keep a dispense until its train's passage comes (or its wait runs out).

        False, and not kept, if its lubricator has ``MAX_WAITING_PER_LUBRICATOR`` waiting.
        """
        assert dispense.train_id is not None
        waiting = self._waiting_counts()
        if waiting.get(dispense.lubricator, 0) >= MAX_WAITING_PER_LUBRICATOR:
            return False
        self.pending.setdefault(dispense.train_id, []).append(dispense)
        waiting[dispense.lubricator] = waiting.get(dispense.lubricator, 0) + 1
        if self._next_expiry_ns is not None:
            self._next_expiry_ns = min(self._next_expiry_ns, dispense.time_ns)
        return True

    def take_waiting(self, train_id: str, belongs: Callable[[Dispense], bool]) -> list[Dispense]:
        """The dispenses waiting for ``train_id`` that ``belongs`` accepts; the others wait on."""
        waiting = self.pending.pop(train_id, [])
        mine = [d for d in waiting if belongs(d)]
        others = [d for d in waiting if d not in mine]
        if others:
            self.pending[train_id] = others
        self._no_longer_waiting(mine)
        return mine

    def take_expired(self, deadline_ns: int) -> list[Dispense]:
        """The waiting dispenses timed at or before ``deadline_ns``, oldest train first."""
        if self._next_expiry_ns is not None and deadline_ns < self._next_expiry_ns:
            return []  # nothing is due: no scan (this runs on every event)
        expired: list[Dispense] = []
        next_expiry_ns = _NONE_WAITING  # of the shots that wait on, found in the same pass
        for train_id in list(self.pending):
            keep: list[Dispense] = []
            for dispense in self.pending[train_id]:
                if dispense.time_ns <= deadline_ns:
                    expired.append(dispense)
                else:
                    keep.append(dispense)
                    next_expiry_ns = min(next_expiry_ns, dispense.time_ns)
            if keep:
                self.pending[train_id] = keep
            else:
                del self.pending[train_id]
        self._next_expiry_ns = next_expiry_ns
        self._no_longer_waiting(expired)
        return expired

    def _waiting_counts(self) -> dict[str, int]:
        """Dispenses waiting per lubricator (counted once, then kept up to date)."""
        if self._waiting is None:
            self._waiting = {}
            for dispenses in self.pending.values():
                for d in dispenses:
                    self._waiting[d.lubricator] = self._waiting.get(d.lubricator, 0) + 1
        return self._waiting

    def _no_longer_waiting(self, dispenses: list[Dispense]) -> None:
        if self._waiting is not None:
            for d in dispenses:
                self._waiting[d.lubricator] -= 1

    # ----- forgetting ------------------------------------------------------------------------
    def prune(
        self, window_start_ns: int, forget_before_ns: int,
        ensure_pre: Callable[[str, int], None] | None = None,
        forget: Callable[[str, list[AppliedItem]], None] | None = None,
    ) -> None:
        """Drop items older than the window (the newest of a track stays) and old trains.

        A track holding more than its cap (``MAX_TRACK_ITEMS``, ``MAX_TRACK_PRE_BYTES``)
        drops its oldest items too; what sorts before them is late from then on (``cut_keys``).
        The first item kept must hold its pre-state: ``ensure_pre(track, index)`` gives it one
        (re-applying from the checkpoint before it) when it is not a checkpoint (without it, as
        for a bare history of inputs, the items are only dropped). ``forget(track, items)`` is
        given the items dropped, oldest first, before they go (the reading horizon keeps them,
        ``services.core.reading_horizon``).
        """
        for track, history in self.tracks.items():
            cut = 0
            while cut < len(history) - 1 and history[cut].time_ns < window_start_ns:
                cut += 1
            first = history[0].pre if history else None  # the first item is a checkpoint
            if first is not None:
                cap = min(MAX_TRACK_ITEMS, MAX_TRACK_PRE_BYTES // state_bytes(first))
                over = len(history) - max(1, cap)
                if over > cut:
                    cut = over
                    self.cut_keys[track] = history[cut - 1].key
            # the newest item stays so a late event still finds its place after it
            if cut:
                if history[cut].pre is None and ensure_pre is not None:
                    ensure_pre(track, cut)
                if forget is not None:
                    forget(track, history[:cut])
                for item in history[:cut]:
                    if item.passage is not None:
                        train = item.passage.train_id
                        if self.applied_trains.get(train, ("", None))[1] is item:
                            del self.applied_trains[train]  # not a newer passage of the train
                        self.remember_train(item.passage.train_id, item.passage.exit_time_ns)
                del history[:cut]
        while self.past_order and self.past_order[0][0] < forget_before_ns:
            exit_ns, train = heapq.heappop(self.past_order)
            if self.past_trains.get(train) == exit_ns:  # not remembered again since
                del self.past_trains[train]
