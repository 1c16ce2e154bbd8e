"""A day file started off the caller's thread (``McapDayLog(capture=, executor=)``).

The daemon's state is tens of MB with the ensemble on; its worker must not wait while a new
day's start snapshot is encoded and written. Checked: with the start held back (a gate the
test opens late), messages logged meanwhile wait in memory and the files come out with the
same messages in the same order, numbered the same, as a log that starts in line; the start
snapshot is the state as captured at the rotation, not as it is when it is written; a start
that fails drops the messages held for it, counted, like any failed write.
"""

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from schemas.line import LineConfig
from services.log.layout import day_files
from services.log.reader import read_day
from services.log.writer import McapDayLog
from tests.services.log.support import (
    MIDNIGHT_NS,
    NS,
    T0,
    Clock,
    FakeState,
    Script,
    file_messages,
    log_passages,
)


def run(directory: Path, config: LineConfig, background: bool, gate: threading.Event) -> int:
    """The same day and a half through a log; returns how many messages waited for a start."""
    state, script = FakeState(watermark_ns=T0), Script()
    held_most = 0
    with ThreadPoolExecutor(1) as executor:

        starts: list[bytes] = []

        def capture() -> Callable[[], bytes]:
            data = state.data  # the state now; encoded later (the new day's: after the gate)
            starts.append(data)
            first = len(starts) == 1

            def encode() -> bytes:
                if not first:
                    assert gate.wait(30.0)
                return data

            return encode

        mlog = McapDayLog(
            directory, config, state, clock=Clock(),
            **({"capture": capture, "executor": executor} if background else {}),
        )
        with mlog:
            log_passages(mlog, state, script, [T0, T0 + 60 * NS], clock=Clock())
            log_passages(mlog, state, script, [MIDNIGHT_NS + NS, MIDNIGHT_NS + 90 * NS], first=10,
                         clock=Clock())
            held_most = len(mlog._held)
            assert mlog.maybe_flush() is False  # never waits for a start
            gate.set()
    return held_most


def test_messages_logged_during_a_background_start_follow_it_in_order(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    held = run(tmp_path / "background", demo_config, True, threading.Event())
    assert held > 10  # the new day's messages waited for its start
    run(tmp_path / "in-line", demo_config, False, threading.Event())
    background = day_files(tmp_path / "background", "demo")
    in_line = day_files(tmp_path / "in-line", "demo")
    assert [p.name for p in background] == [p.name for p in in_line] == [
        "demo-2026-12-14.mcap", "demo-2026-12-15.mcap"]
    for got, want in zip(background, in_line, strict=True):
        assert file_messages(got) == file_messages(want)
        assert file_messages(got)[1][0] == "lubtwin/demo/state/snapshot"
    # the state at the rotation (before passage 10's dispense at midnight), not that of the
    # time it was written (state-8)
    snapshot = read_day(background[1]).snapshot
    assert snapshot is not None and snapshot.data == b"state-4"


def test_a_failed_background_start_drops_what_waited_for_it(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    state, script = FakeState(watermark_ns=T0), Script()

    def capture() -> Callable[[], bytes]:
        def encode() -> bytes:
            raise OSError(28, "No space left on device")
        return encode

    with ThreadPoolExecutor(1) as executor:
        mlog = McapDayLog(tmp_path, demo_config, state, clock=Clock(), capture=capture,
                          executor=executor)
        log_passages(mlog, state, script, [T0], clock=Clock())
        mlog.close()
    assert mlog.failure is not None and "No space" in str(mlog.failure)
    assert mlog.dropped == 8  # the dispense, the passage, 4 field samples, the ack, the summary
