"""Spare pre-states (offline replay, issue 18): pruning takes them and gets the same bits.

``EventTimeline.keep_spares``: an item that stops being the newest keeps the pre-state it
was applied on (``AppliedItem.spare``); pruning the history to it then takes that one instead
of restoring the checkpoint before it and re-applying the items in between. The day of
``test_checkpoints`` (five trains on two tracks, shots before and after their passages, a
weather change, events late by up to seven places, so roll-backs re-apply items whose spare
would be stale) is delivered with spares and without: the handler snapshot (every array and
the header: history, pre-states, reading horizon) must be the same bytes, and the state
that of in-order delivery with a pre-state on every item.
"""

import pytest

from services.core.handler import TwinHandler
from services.tools.replay.parallel import state_digest

from .test_checkpoints import day, deliver, handler, late_order, state


def run(every: int, spares: bool) -> tuple[TwinHandler, int]:
    """The late day through a handler with checkpoints every ``every`` items; re-applies."""
    h = handler(every)
    h.timeline.keep_spares = spares
    replays = 0
    replay = h._replay

    def counted(track: str, item: object) -> None:
        nonlocal replays
        replays += 1
        replay(track, item)  # type: ignore[arg-type]

    h.timeline._replay = counted
    deliver(h, late_order(day()))
    return h, replays


@pytest.mark.parametrize("every", [4, 7, 64])
def test_spares_give_the_snapshot_of_a_run_without_them_with_fewer_re_applies(every: int) -> None:
    without, replays_without = run(every, spares=False)
    with_spares, replays_with = run(every, spares=True)
    assert with_spares.counters.reapplied > 0  # shots after their passage: roll-backs ran
    assert state_digest(with_spares.snapshot()) == state_digest(without.snapshot())
    assert state(with_spares) == state(without)
    assert replays_with < replays_without  # pruning re-applied less


def test_spares_give_the_in_order_state_with_a_pre_state_on_every_item() -> None:
    reference = handler(1)
    deliver(reference, day())
    got, _ = run(7, spares=True)
    ours, theirs = state(got), state(reference)
    for part in ("rails", "wheels", "ledgers", "reservoirs", "trains_seen"):
        assert ours[part] == theirs[part], part


def test_no_spare_survives_a_roll_back_of_its_item() -> None:
    """After the day, every spare left is the state before its item, recomputed the long way."""
    h, _ = run(7, spares=True)
    timeline = h.timeline
    checked = 0
    for track, items in h.history.tracks.items():
        for position, item in enumerate(items):
            if item.spare is None:
                continue
            spare, item.spare = item.spare, None
            keep = item.pre
            item.pre = None
            timeline._ensure_pre(track, position)  # the long way: checkpoint + re-applies
            rebuilt = item.pre
            assert rebuilt is not None
            item.pre, item.spare = keep, spare
            assert {r: a.tobytes() for r, a in spare.rail_mg.items()} == {
                r: a.tobytes() for r, a in rebuilt.rail_mg.items()}
            assert spare.ledger.to_meta() == rebuilt.ledger.to_meta()
            assert (spare.trains_seen, spare.reservoir_g, spare.passages) == (
                rebuilt.trains_seen, rebuilt.reservoir_g, rebuilt.passages)
            checked += 1
    assert checked > 0
