"""Event time: every change of a track applied in its place, whatever order it arrives in.

All windows are in event time, so a replay at any speed gives the live result:

- The *watermark* is the latest event time seen. Passages count at their exit time.
- A dispense that names a train waits for that train's passage (the dispense wait) and is
  applied within it. If the passage was already applied inside the reorder window, the track
  is rolled back to its state before that passage and the passage and everything after it on
  that track are re-applied with the dose. Later than that it goes on the rail at once and is
  counted as late.
- A dispense that names no train goes on the rail at its own time; so does one whose train
  has not come when its wait runs out. "At its own time" holds exactly while that time is
  inside the reorder window (roll-back and re-apply); older, it is applied at once.
- A passage that arrives out of order inside the window is put in its place the same way;
  one older than the window is applied at once and counted as late.
- A train's wheels carry lubricant from one passage into its next (``twin.model``, wheel
  memory), on whatever track: when a passage is applied or re-applied, every later passage of
  the same train on another track is re-applied too, with everything after it on that track,
  and so on until nothing depends on a change (earliest first). The result is that of
  in-order delivery, bit for bit, while every item involved is inside the window.
- A weather event is a change of each track it covers, at its own time: put in its place
  on every one of them like a passage (roll-back and re-apply inside the window, at once and
  late before it).

Pre-states are kept only at checkpoints: the first item of each track, then an item at
least every ``checkpoint_every`` (K) items (``services.core.history.CHECKPOINT_EVERY``), and
the newest item while it is the newest (so a track whose window holds one or two items, the
common case, is pruned without re-applying anything). To
put the track back to its state before an item, the timeline restores the newest checkpoint
at or before it and re-applies the items in between (``replay``: the model's change only, no
health record, as they come out as before). Every K gives the in-order result bit for bit;
K = 1 is a pre-state on every item.
"""

import bisect
from collections.abc import Callable
from typing import Literal

from schemas.measurements import Measurement
from services.core.history import (
    MAX_CHECKPOINT_EVERY,
    MAX_WAITING_PER_LUBRICATOR,
    PAST_TRAINS_NS,
    AppliedItem,
    History,
)
from twin.events import Dispense, Passage, Weather
from twin.model import TwinModel

DispensePlace = Literal["deposited", "waiting", "re-applied", "late", "not kept waiting"]
"""Where a dispense went: on the rail in its place, waiting for its train, into its train's
re-applied passage, on the rail at once because its place is gone, or on the rail in its place
because its lubricator already has ``MAX_WAITING_PER_LUBRICATOR`` shots waiting (or already
gave the train's applied passage that many: each one more would re-apply a longer list)."""


def _key(item: AppliedItem) -> tuple[int, int]:
    return item.key


class EventTimeline:
    """Applies the changes of a line's tracks in event-time order (module docstring).

    ``apply(track, item)`` changes the model by one item; the timeline decides when, and
    rolls a track back (``TwinModel.restore_track_state``) to re-apply items in order.
    """

    def __init__(
        self,
        model: TwinModel,
        history: History,
        reorder_window_ns: int,
        dispense_wait_ns: int,
        apply: Callable[[str, AppliedItem], None],
        *,
        checkpoint_every: int = 1,
        replay: Callable[[str, AppliedItem], None] | None = None,
        readings_change_state: bool = False,
    ) -> None:
        """``replay`` re-applies an item that comes out as before (default ``apply``).

        ``readings_change_state``: a reading's item changes the state (assimilation), so one
        placed in the past re-applies every item after it like a passage; False (open loop):
        it changes nothing, and nothing after it is re-applied.
        """
        if not 1 <= checkpoint_every <= MAX_CHECKPOINT_EVERY:
            raise ValueError(
                f"checkpoint_every {checkpoint_every} must be an item count in "
                f"1..{MAX_CHECKPOINT_EVERY}"
            )
        self.model = model
        self.history = history
        self.reorder_window_ns = reorder_window_ns
        self.dispense_wait_ns = dispense_wait_ns
        self._apply = apply
        self._replay = replay or apply
        self.checkpoint_every = checkpoint_every
        self.readings_change_state = readings_change_state
        self.watermark_ns = 0
        # hooks of the reading horizon (services.core.reading_horizon), set by the handler:
        # the items the history forgets, and a reading too old for its place in the history
        self.forget: Callable[[str, list[AppliedItem]], None] | None = None
        self.late_reading: Callable[[str, AppliedItem], None] | None = None
        # offline replay: an item that stops being the newest keeps the pre-state it had as
        # a spare (``AppliedItem.spare``) instead of dropping it, so pruning to it copies
        # nothing and re-applies nothing; memory for CPU (a daemon keeps 1/K of them)
        self.keep_spares = False

    def advance(self, time_ns: int) -> None:
        """Move the watermark to ``time_ns`` if that is later (ns)."""
        self.watermark_ns = max(self.watermark_ns, time_ns)

    def window_start_ns(self) -> int:
        """The oldest event time that still goes in its place (ns)."""
        return self.watermark_ns - self.reorder_window_ns

    # ----- events ------------------------------------------------------------------------------
    def place_passage(self, passage: Passage) -> bool:
        """Apply a passage with the dispenses waiting for it; False if it came too late for its place."""
        self.advance(passage.exit_time_ns)
        lubricators = self.model.line.lubricators
        mine = self.history.take_waiting(
            passage.train_id, lambda d: lubricators[d.lubricator].track == passage.track
        )
        item = self.history.new_item(passage.exit_time_ns, passage, mine)
        in_place = self.place(passage.track, item)
        self.history.mark_applied(passage.track, item)
        return in_place

    def place_dispense(self, dispense: Dispense) -> DispensePlace:
        """Apply a dispense in its place, with its train's passage, or keep it waiting."""
        self.advance(dispense.time_ns)
        track = self.model.line.lubricators[dispense.lubricator].track
        if dispense.train_id is None:
            self._deposit(track, dispense)
            return "deposited"
        applied_track, item = self.history.applied(dispense.train_id) or ("", None)
        items = self.history.tracks.get(applied_track, [])
        if (
            applied_track == track and item is not None and item in items
            and item.passage is not None and dispense.time_ns <= item.passage.exit_time_ns
        ):
            given = sum(1 for d in item.dispenses if d.lubricator == dispense.lubricator)
            if given >= MAX_WAITING_PER_LUBRICATOR:  # bounded: onto the rail in its place
                self._deposit(track, dispense)
                return "not kept waiting"
            item.dispenses.append(dispense)
            self.reapply_from(track, items.index(item), inserted=False)
            return "re-applied"
        # a train runs many passages (trains circulate): a shot timed after the train's newest
        # passage left its track is for its next passage, and waits for it as for a new train
        newest_exit_ns = self.history.newest_exit_ns(dispense.train_id)
        if newest_exit_ns is None or dispense.time_ns > newest_exit_ns:
            if self.history.wait_for_train(dispense):
                return "waiting"
            self._deposit(track, dispense)  # as if its wait had run out
            return "not kept waiting"
        self.apply_late(track, self.history.new_item(dispense.time_ns, None, [dispense]))
        return "late"

    def place_weather(self, weather: Weather, tracks: list[str]) -> bool:
        """Put a weather event in its place on each of ``tracks``.

        False if it came too late for its place on any of them.
        """
        self.advance(weather.time_ns)
        in_place = True
        for track in tracks:
            item = self.history.new_item(weather.time_ns, None, [], weather)
            in_place = self.place(track, item) and in_place
        return in_place

    def place_measurement(self, measurement: Measurement) -> bool:
        """Put a field reading in its event-time place on its track.

        It changes nothing; the handler takes its prediction from the state it meets there
        (when applied, and again whenever a roll-back re-applies it). False if it came too
        late for its place: then ``late_reading`` takes it if set (the reading horizon: the
        state as of its time rebuilt on a copy; it is not kept in the history), else it meets
        the newest state.

        A reading does not move the watermark: it observes the rail and says nothing of the
        trains, so the windows (reorder, dispense wait) and with them every bit of the state
        stay those of a run without it. A reading timed after the newest change meets the
        newest state aged to its time; a passage that comes later with an earlier time
        re-applies it.
        """
        track = measurement.track
        item = self.history.new_item(measurement.time_ns, None, [], measurement=measurement)
        items = self.history.tracks[track]
        position = bisect.bisect_right(items, item.key, key=_key)
        cut_key = self.history.cut_keys.get(track)
        late = position < len(items) and (
            item.time_ns < self.window_start_ns() or (cut_key is not None and item.key < cut_key)
        )
        if late and self.late_reading is not None:
            self.late_reading(track, item)
            return False
        if self.readings_change_state:
            return self.place(track, item)
        if position == len(items):
            self._apply_now(track, item)
            return True
        if late:
            self.apply_late(track, item)
            return False
        # it changes nothing, so nothing after it is re-applied (as ``place`` would): the
        # state before it is its successor's; that one's pre-state where it keeps one
        items.insert(position, item)
        item.pre = items[position + 1].pre
        self._apply_in_place(track, position)
        return True

    def _apply_in_place(self, track: str, position: int) -> None:
        """Apply the change-free item at ``position`` on the state as of it; put the track back.

        From the checkpoint at or before it, the items in between re-applied (``replay``), as
        ``_ensure_pre`` does: at most K - 1 of them, not every item after it.
        """
        items = self.history.tracks[track]
        start = self._checkpoint_at_or_before(items, position)
        now = self.model.track_state(track)
        self.model.restore_track_state(items[start].pre)  # type: ignore[arg-type]
        for item in items[start:position]:
            self._replay(track, item)
        self._apply(track, items[position])
        self.model.restore_track_state(now)

    def deposit_expired(self) -> list[Dispense]:
        """Put on the rail the dispenses whose train did not come within the wait; them."""
        expired = self.history.take_expired(self.watermark_ns - self.dispense_wait_ns)
        for dispense in expired:
            self._deposit(self.model.line.lubricators[dispense.lubricator].track, dispense)
        return expired

    def prune(self) -> None:
        """Forget what can no longer be rolled back, and trains older than a day.

        Wheel versions older than every kept item go too (the newest of each train stays:
        a re-applied passage starts from it), and the wheels of trains off the line for
        ``FORGET_AFTER_TAU`` time constants (their lubricant booked as expired).
        """
        self.history.prune(
            self.window_start_ns(), self.watermark_ns - PAST_TRAINS_NS, self._ensure_pre,
            self.forget,
        )
        # the first kept item of a change: a reading changes nothing, so the wheels kept do not
        # depend on readings (a run with them keeps the bits of one without)
        kept = [
            next((i.key for i in items if i.measurement is None), items[0].key)
            for items in self.history.tracks.values() if items
        ]
        if kept:
            self.model.forget_wheels_before(min(kept))
        self.model.forget_trains_before(self.watermark_ns - self.model.wheel_forget_after_ns())

    # ----- placing items -----------------------------------------------------------------------
    def place(self, track: str, item: AppliedItem) -> bool:
        """Apply ``item`` in its event-time place; False if it came too late for that."""
        items = self.history.tracks[track]
        position = bisect.bisect_right(items, item.key, key=_key)
        if position == len(items):
            self._apply_now(track, item)
            return True
        cut_key = self.history.cut_keys.get(track)
        if item.time_ns < self.window_start_ns() or (cut_key is not None and item.key < cut_key):
            self.apply_late(track, item)
            return False
        items.insert(position, item)
        self.reapply_from(track, position, inserted=True)
        return True

    def apply_late(self, track: str, item: AppliedItem) -> None:
        """Apply at once an item too old for its place; it sorts after the newest."""
        items = self.history.tracks[track]
        if items:
            item.time_ns = max(item.time_ns, items[-1].time_ns)
        self._apply_now(track, item)

    def reapply_from(self, track: str, position: int, *, inserted: bool = False) -> None:
        """Roll the track back to before ``position`` and re-apply everything from there.

        ``inserted``: the item at ``position`` was just put there, not yet applied.
        """
        items = self.history.tracks[track]
        if inserted and position + 1 < len(items) and items[position + 1].pre is not None:
            # the track before the new item is its successor's pre-state
            items[position].pre = items[position + 1].pre
        start = self._checkpoint_at_or_before(items, position)
        self.model.restore_track_state(items[start].pre)  # type: ignore[arg-type]
        last = start
        for index in range(start, len(items)):
            item = items[index]
            item.spare = None  # its state before is re-computed here: one of its own
            if index > start:
                if index - last >= self.checkpoint_every:
                    item.pre = self.model.track_state(track)
                    last = index
                elif index == len(items) - 1:  # the newest: a pre-state while it is
                    item.pre = self.model.track_state(track)
                else:
                    item.pre = None
            (self._replay if index < position else self._apply)(track, item)
        self._reapply_dependents(track, items[position:])

    @staticmethod
    def _checkpoint_at_or_before(items: list[AppliedItem], position: int) -> int:
        """Index of the newest item at or before ``position`` holding a pre-state."""
        for index in range(position, -1, -1):
            if items[index].pre is not None:
                return index
        raise ValueError(f"no pre-state at or before item {position} (the first must hold one)")

    def _ensure_pre(self, track: str, position: int) -> None:
        """Give the item at ``position`` its pre-state (it is to be the track's first).

        Re-applies the items from the checkpoint before it, then puts the track back.
        """
        items = self.history.tracks[track]
        spare = items[position].spare
        if spare is not None:  # the state before it as it was applied: the same bits
            items[position].pre, items[position].spare = spare, None
            return
        start = self._checkpoint_at_or_before(items, position)
        now = self.model.track_state(track)
        self.model.restore_track_state(items[start].pre)  # type: ignore[arg-type]
        for item in items[start:position]:
            self._replay(track, item)
        items[position].pre = self.model.track_state(track)
        self.model.restore_track_state(now)

    def _apply_now(self, track: str, item: AppliedItem) -> None:
        items = self.history.tracks[track]
        item.pre = self.model.track_state(track)  # the newest holds one while it is the newest
        if items and not self._is_checkpoint(items, len(items) - 1):
            if self.keep_spares:
                items[-1].spare = items[-1].pre
            items[-1].pre = None  # no longer the newest, and not a checkpoint
        self._apply(track, item)
        items.append(item)
        self._reapply_dependents(track, [item])

    def _is_checkpoint(self, items: list[AppliedItem], index: int) -> bool:
        """Whether the item at ``index`` keeps a pre-state as a checkpoint.

        It does if it is the first, or if the K - 1 items before it hold none (the newest
        item holds one too, while it is the newest).
        """
        recent = range(max(0, index - self.checkpoint_every + 1), index)
        return all(items[k].pre is None for k in recent)

    def _reapply_dependents(self, track: str, applied: list[AppliedItem]) -> None:
        """Re-apply, on the other tracks, the later passages of the trains of ``applied``.

        Their wheels started from what these passages left (wheel memory). The earliest
        dependent track goes first; each re-application does the same for its own trains.
        """
        if not self.model.line.params.wheels.memory:
            return
        first_key: dict[str, tuple[int, int]] = {}
        for item in applied:
            if item.passage is not None:
                first_key.setdefault(item.passage.train_id, item.key)
        if not first_key:
            return
        starts: list[tuple[tuple[int, int], str, int]] = []
        for other, items in self.history.tracks.items():
            if other == track:
                continue
            for position, item in enumerate(items):
                passage = item.passage
                if passage is None or passage.train_id not in first_key:
                    continue
                if item.key > first_key[passage.train_id]:
                    starts.append((item.key, other, position))
                    break
        for _, other, position in sorted(starts):
            self.reapply_from(other, position)

    def _deposit(self, track: str, dispense: Dispense) -> None:
        self.place(track, self.history.new_item(dispense.time_ns, None, [dispense]))
