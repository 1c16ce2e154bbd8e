"""Crashed day files: cut anywhere or killed, every durable message is recovered."""

import os
import random
import signal
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader

from schemas.line import LineConfig
from services.log.errors import McapLogError
from services.log.layout import (
    day_files,
)
from services.log.reader import read_day
from services.log.recovery import is_unfinished, recover, recover_unfinished
from services.log.writer import McapDayLog
from tests.services.log.support import (
    NS,
    ROOT,
    T0,
    FakeState,
    Script,
    file_messages,
    log_passages,
    read_inputs,
    read_outputs,
)


def test_files_cut_anywhere_are_recovered_with_every_durable_message(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    state, script = FakeState(watermark_ns=T0), Script()
    durable: list[tuple[int, int, int]] = []  # (file size, inputs, outputs) after each flush
    mlog = McapDayLog(tmp_path, demo_config, state, chunk_size=48 * 1024)
    path = mlog.open_day(T0)
    opened = path.stat().st_size  # config and snapshot, durable
    for batch in range(6):
        log_passages(mlog, state, script, [T0 + (3 * batch + k) * 60 * NS for k in range(3)],
                     first=3 * batch)
        mlog.flush(durable=True)
        assert mlog.path is not None
        durable.append((mlog.path.stat().st_size, len(script.inputs), len(script.outputs)))
    log_passages(mlog, state, script, [T0 + 3600 * NS], first=100)  # not flushed
    crashed = path.read_bytes()  # what a crash now would leave on disk
    mlog.close()
    finished = path.read_bytes()
    metadata = read_day(path).metadata
    assert metadata["line"] == "demo" and metadata["part"] == "1"
    assert crashed == finished[: len(crashed)] and not is_unfinished(path)
    summary_start = struct.unpack_from("<Q", finished, len(finished) - 8 - 20)[0]
    data_end = summary_start - 13  # every chunk is complete before the data-end record
    rng = random.Random(20261214)
    cuts = sorted({0, 7, 8, 100, opened - 1, opened, data_end, *(s for s, _, _ in durable),
                   *(s - 1 for s, _, _ in durable),
                   *(rng.randrange(len(crashed)) for _ in range(25)),
                   *(rng.randrange(len(crashed), len(finished)) for _ in range(4))})
    for cut in cuts:
        cut_path = tmp_path / "cut" / f"demo-2026-12-14-{cut}.mcap"
        cut_path.parent.mkdir(exist_ok=True)
        cut_path.write_bytes(finished[:cut])
        assert is_unfinished(cut_path), cut
        with pytest.raises(McapLogError, match="recover it first"):
            read_day(cut_path)
        out = recover(cut_path)
        assert out == cut_path and not is_unfinished(out)
        assert (cut_path.parent / (cut_path.name + ".unfinished")).read_bytes() == finished[:cut]
        if not file_messages(out):
            assert cut < opened, cut
            with pytest.raises(McapLogError, match="no line config"):
                read_day(out)
            continue
        got_in, got_out = read_inputs(out), read_outputs(out)
        assert got_in == script.inputs[: len(got_in)], cut
        assert got_out == script.outputs[: len(got_out)], cut
        ins, outs = max(((i, o) for s, i, o in durable if s <= cut), default=(0, 0))
        assert len(got_in) >= ins and len(got_out) >= outs, cut
        if cut >= data_end:  # cut in the summary: every message is in a chunk
            assert (got_in, got_out) == (script.inputs, script.outputs)
        messages = file_messages(out)
        assert [s for _, s, _ in messages] == list(range(len(messages)))
        recovered = read_day(out)
        assert recovered.snapshot is not None
        assert recovered.metadata == metadata, cut  # the lubtwin metadata record is kept


_CHILD = """
import sys, time
from pathlib import Path
import numpy as np
from schemas.loading import load_line
from tests.services.log.support import FakeState, Script, log_passages, T0, NS
from services.log.writer import McapDayLog

state = FakeState(watermark_ns=T0)
mlog = McapDayLog(Path(sys.argv[1]), load_line("demo"), state, chunk_size=32 * 1024)
script = Script()
batch = 0
while True:
    log_passages(mlog, state, script, [T0 + (2 * batch + k) * 60 * NS for k in range(2)],
                 first=2 * batch, rng=np.random.default_rng(batch))
    mlog.flush(durable=True)
    print(len(script.inputs), len(script.outputs), flush=True)
    batch += 1
    log_passages(mlog, state, script, [T0 + (2 * batch + k) * 60 * NS for k in range(2)],
                 first=2 * batch, rng=np.random.default_rng(batch))  # left unflushed
    batch += 1
"""


def expected_script(batches: int) -> Script:
    """What the child logs in its first ``batches`` batches (the same messages)."""
    state, script = FakeState(watermark_ns=T0), Script()

    class Sink:
        line = "demo"

        def log_input(self, *args: Any) -> None:
            pass

        def log_output(self, *args: Any) -> None:
            pass

    for batch in range(batches):
        log_passages(Sink(), state, script,  # type: ignore[arg-type]
                     [T0 + (2 * batch + k) * 60 * NS for k in range(2)], first=2 * batch,
                     rng=np.random.default_rng(batch))
    return script


def test_a_writer_killed_with_sigkill_leaves_a_recoverable_file(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(tmp_path)], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert child.stdout is not None and child.stderr is not None
    reported = (0, 0)
    try:
        for _ in range(12):
            line = child.stdout.readline()
            assert line, child.stderr.read()
            ins, outs = map(int, line.split())
            reported = (ins, outs)
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
        child.stdout.close()
        child.stderr.close()
    assert child.returncode == -signal.SIGKILL
    (path,) = day_files(tmp_path, "demo")
    assert is_unfinished(path)
    # the next log on the directory recovers it before writing
    with McapDayLog(tmp_path, demo_config, FakeState(watermark_ns=T0)) as mlog:
        mlog.open_day(T0)
    assert (path.parent / (path.name + ".unfinished")).exists()
    assert not is_unfinished(path) and recover_unfinished(path.parent) == []
    got_in, got_out = read_inputs(path), read_outputs(path)
    assert len(got_in) >= reported[0] and len(got_out) >= reported[1]
    expected = expected_script(len(got_in) // 4 + 2)
    strip = [(k, t, p, e) for k, t, p, e, _ in got_in]
    assert strip == [(k, t, p, e) for k, t, p, e, _ in expected.inputs[: len(got_in)]]
    assert got_out == expected.outputs[: len(got_out)]
    assert [p.name for p in day_files(tmp_path, "demo")] == ["demo-2026-12-14.mcap",
                                                               "demo-2026-12-14.2.mcap"]

def test_recover_refuses_nothing_and_leaves_finished_files_alone(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    state = FakeState(watermark_ns=T0)
    with McapDayLog(tmp_path, demo_config, state) as mlog:
        log_passages(mlog, state, Script(), [T0])
        path = mlog.path
    assert path is not None
    before = path.read_bytes()
    assert recover_unfinished(path.parent) == []
    assert path.read_bytes() == before
    junk = tmp_path / "demo" / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all, but long enough to have a tail.....")
    assert is_unfinished(junk)
    recover(junk, tmp_path / "junk-recovered.mcap")
    assert file_messages(tmp_path / "junk-recovered.mcap") == []


def test_unfinished_files_are_not_readable_without_recovery(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    state = FakeState(watermark_ns=T0)
    mlog = McapDayLog(tmp_path, demo_config, state)
    log_passages(mlog, state, Script(), [T0])
    mlog.flush(durable=True)
    assert mlog.path is not None and is_unfinished(mlog.path)
    with open(mlog.path, "rb") as f:  # the chunks written so far stream out, then it ends
        messages = NonSeekingReader(f).iter_messages(log_time_order=False)
        assert len([next(messages) for _ in range(10)]) == 10
        with pytest.raises(EndOfFile):
            next(messages)
    with pytest.raises(McapLogError, match="unfinished"):
        read_day(mlog.path)
    mlog.close()
    assert len(read_inputs(mlog.path)) == 2


def test_a_file_killed_before_its_start_was_durable_is_set_aside_not_left_without_config(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    """SIGKILL between creating a part and its first fsync: no config, no input can be in it."""
    state = FakeState(watermark_ns=T0)
    with McapDayLog(tmp_path, demo_config, state) as mlog:
        path = mlog.open_day(T0)
    finished = path.read_bytes()
    opened_without_chunk = finished[:40]  # the header and the start of the first chunk
    path.write_bytes(opened_without_chunk)
    kept = tmp_path / "demo" / "kept-2026-12-14.mcap"
    with McapDayLog(tmp_path / "other", demo_config, state) as other:
        log_passages(other, state, Script(), [T0])
    assert other.path is not None
    kept.write_bytes(other.path.read_bytes()[:-200])  # its footer cut, its chunks whole
    assert recover_unfinished(path.parent) == [kept]
    assert not path.exists() and path.with_name(path.name + ".unfinished").exists()
    assert read_day(kept).config().id == demo_config.id
