"""MCAP day logs: round trips, schemas, rotation at local midnight, crash recovery."""

import base64
import datetime as dt
import errno
import json
import os
import random
import re
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import numpy.typing as npt
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from schemas.events import (
    Ack,
    DispenseEvent,
    ErrorReport,
    FieldMeta,
    LubricatorCommand,
    PassageEvent,
)
from schemas.line import LineConfig
from services.log.channels import schema_bytes
from services.log.errors import McapLogError
from services.log.layout import (
    day_bounds_ns,
    day_file_path,
    day_files,
    event_time_of,
    service_day,
)
from services.log.reader import read_day
from services.log.recovery import is_unfinished, recover, recover_unfinished
from services.log.writer import McapDayLog
from twin.line_model import LineModel

ROOT = Path(__file__).resolve().parents[3]
NS = 1_000_000_000
BOGOTA = ZoneInfo("America/Bogota")
DAY = dt.date(2026, 12, 14)
MIDNIGHT_NS = day_bounds_ns(DAY + dt.timedelta(days=1), BOGOTA)[0]
"""Local midnight at the end of DAY in Bogotá (05:00 UTC)."""
T0 = day_bounds_ns(DAY, BOGOTA)[0] + 6 * 3600 * NS  # 06:00 local on DAY


@dataclass
class FakeState:
    """A stand-in for TwinHandler: the log only reads seq, watermark_ns and snapshot()."""

    seq: int = 0
    watermark_ns: int = 0
    data: bytes = b"state-0"
    snapshots: int = 0

    def snapshot(self) -> bytes:
        self.snapshots += 1
        return self.data

    def advance(self, time_ns: int) -> None:
        self.seq += 1
        self.watermark_ns = max(self.watermark_ns, time_ns)
        self.data = f"state-{self.seq}".encode()


@dataclass
class Clock:
    now_ns: int = 1_800_000_000 * NS

    def __call__(self) -> int:
        self.now_ns += 1000
        return self.now_ns


# ----- demo-like messages ------------------------------------------------------------------
def passage(i: int, exit_ns: int) -> bytes:
    return PassageEvent(
        event_id=f"p-{i}", exit_time_ns=exit_ns, entry_time_ns=exit_ns - 300 * NS, track="T1",
        direction="forward", train_id=f"t-{i}", consist="metro_3car",
    ).model_dump_json().encode()


def dispense(i: int, time_ns: int) -> bytes:
    return DispenseEvent(
        event_id=f"d-{i}", time_ns=time_ns, lubricator="L1", mass_g=2.52, train_id=f"t-{i}",
    ).model_dump_json().encode()


def field_values(rng: np.random.Generator, n: int = 5600) -> npt.NDArray[np.float32]:
    values = np.full(n, 0.35, dtype="<f4")
    values[600:1100] = rng.uniform(0.1, 0.35, 500).astype("<f4")
    values[:4] = np.array([-0.0, np.float32(1e-45), np.nan, np.inf], dtype="<f4")  # exact bits
    return values


def field_sample(line: str, track: str, rail: str, quantity: str, seq: int, time_ns: int,
                 values: npt.NDArray[np.float32]) -> tuple[str, bytes, bytes]:
    word = "friction" if quantity == "mu" else "lubricant"
    meta = FieldMeta(
        line=line, track=track, rail=rail, quantity=quantity,
        first_chainage_m=0.0, segment_length_m=1.0, count=int(values.shape[0]), seq=seq,
        event_time_ns=time_ns,
    )
    key = f"lubtwin/{line}/{word}/{track}/{rail}"
    return key, values.tobytes(), meta.model_dump_json().encode()


@dataclass
class Script:
    """What was logged, to compare with what is read back."""

    inputs: list[tuple[str, str, bytes, int, int]] = field(default_factory=list)
    outputs: list[tuple[str, bytes, bytes | None]] = field(default_factory=list)


def log_passages(
    mlog: McapDayLog, state: FakeState, script: Script, times_ns: list[int], first: int = 0,
    rng: np.random.Generator | None = None, clock: Clock | None = None,
) -> None:
    """Log, for each passage: a dispense, the passage, 4 field samples, an ack, a summary."""
    rng = rng or np.random.default_rng(first)
    for i, exit_ns in enumerate(times_ns, start=first):
        for kind, payload, t in (("dispense", dispense(i, exit_ns - NS), exit_ns - NS),
                                 ("passage", passage(i, exit_ns), exit_ns)):
            key = f"lubtwin/{mlog.line}/events/{kind}"
            receive = clock() if clock is not None else time.time_ns()
            mlog.log_input(kind, key, payload, t, receive)
            script.inputs.append((kind, key, payload, t, receive))
            state.advance(t)
        for rail in ("left", "right"):
            for quantity in ("mu", "lubricant_mg"):
                sample = field_sample(mlog.line, "T1", rail, quantity, state.seq,
                                      state.watermark_ns, field_values(rng))
                mlog.log_output(*sample)
                script.outputs.append(sample)
        ack = Ack(event_id=f"p-{i}", kind="passage", seq=state.seq).model_dump_json().encode()
        summary = json.dumps({"line": mlog.line, "seq": state.seq, "tracks": {"T1": {}}}).encode()
        for key, payload in ((f"lubtwin/{mlog.line}/acks", ack),
                             (f"lubtwin/{mlog.line}/summary", summary)):
            mlog.log_output(key, payload)
            script.outputs.append((key, payload, None))


def read_inputs(path: Path) -> list[tuple[str, str, bytes, int, int]]:
    return [(r.kind, r.topic, r.payload, r.event_time_ns, r.receive_time_ns)
            for r in read_day(path).inputs()]


def read_outputs(path: Path) -> list[tuple[str, bytes, bytes | None]]:
    return [(r.topic, r.payload, r.attachment) for r in read_day(path).outputs()]


def file_messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, sequence, data) of every message, in file order."""
    with open(path, "rb") as f:
        return [(c.topic, m.sequence, m.data)
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


# ----- a small JSON Schema checker (jsonschema is not installed here) ----------------------
_TYPES: dict[str, Any] = {
    "object": dict, "array": list, "string": str, "boolean": bool, "null": type(None),
}


def _is_type(value: Any, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, _TYPES[name])


def validate(value: Any, schema: dict[str, Any], root: dict[str, Any], path: str = "$") -> None:
    """Raise AssertionError if ``value`` breaks ``schema`` (the keywords pydantic emits)."""
    if "$ref" in schema:
        assert schema["$ref"].startswith("#/$defs/"), schema["$ref"]
        validate(value, root["$defs"][schema["$ref"].split("/")[-1]], root, path)
    if "anyOf" in schema:
        assert any(_valid(value, s, root) for s in schema["anyOf"]), f"{path}: anyOf"
    if "oneOf" in schema:
        assert sum(_valid(value, s, root) for s in schema["oneOf"]) == 1, f"{path}: oneOf"
    if "allOf" in schema:
        for sub in schema["allOf"]:
            validate(value, sub, root, path)
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        assert any(_is_type(value, t) for t in types), f"{path}: {value!r} is not {types}"
    if "const" in schema:
        assert value == schema["const"], f"{path}: {value!r} != {schema['const']!r}"
    if "enum" in schema:
        assert value in schema["enum"], f"{path}: {value!r} not in {schema['enum']}"
    if isinstance(value, str):
        assert len(value) >= schema.get("minLength", 0), path
        assert len(value) <= schema.get("maxLength", len(value)), path
        if "pattern" in schema:
            assert re.search(schema["pattern"], value), f"{path}: {value!r} !~ {schema['pattern']}"
        if schema.get("contentEncoding") == "base64":
            base64.b64decode(value, validate=True)
    if _is_type(value, "number"):
        assert value >= schema.get("minimum", value), path
        assert value <= schema.get("maximum", value), path
        if "exclusiveMinimum" in schema:
            assert value > schema["exclusiveMinimum"], path
        if "exclusiveMaximum" in schema:
            assert value < schema["exclusiveMaximum"], path
    if isinstance(value, list):
        assert len(value) >= schema.get("minItems", 0), path
        assert len(value) <= schema.get("maxItems", len(value)), path
        if "items" in schema:
            for k, item in enumerate(value):
                validate(item, schema["items"], root, f"{path}[{k}]")
    if isinstance(value, dict):
        for name in schema.get("required", []):
            assert name in value, f"{path}: {name!r} is required"
        properties = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for name, item in value.items():
            if name in properties:
                validate(item, properties[name], root, f"{path}.{name}")
            elif extra is False:
                raise AssertionError(f"{path}: unexpected property {name!r}")
            elif isinstance(extra, dict):
                validate(item, extra, root, f"{path}.{name}")


def _valid(value: Any, schema: dict[str, Any], root: dict[str, Any]) -> bool:
    try:
        validate(value, schema, root)
    except AssertionError:
        return False
    return True


def test_the_schema_checker_catches_what_it_should() -> None:
    root = json.loads(schema_bytes("lubtwin.PassageEvent"))
    good = json.loads(passage(1, T0))
    validate(good, root, root)
    for bad in ({**good, "exit_time_ns": "1"}, {**good, "extra": 1}, {**good, "track": ""},
                {k: v for k, v in good.items() if k != "event_id"}, {**good, "direction": "up"}):
        assert not _valid(bad, root, root), bad


# ----- round trips -------------------------------------------------------------------------
def test_inputs_and_outputs_round_trip_exactly(tmp_path: Path, demo_config: LineConfig) -> None:
    state, script, clock = FakeState(watermark_ns=T0 - NS), Script(), Clock()
    with McapDayLog(tmp_path, demo_config, state, clock=clock) as mlog:
        log_passages(mlog, state, script, [T0 + k * 240 * NS for k in range(5)], clock=clock)
        command = LubricatorCommand(command_id="c-1", time_ns=T0 + 2000 * NS, lubricator="L1",
                                    enabled=False).model_dump_json().encode()
        mlog.log_input("command", "lubtwin/demo/command/lubricator", command, T0 + 2000 * NS, 7)
        script.inputs.append(("command", "lubtwin/demo/command/lubricator", command,
                              T0 + 2000 * NS, 7))
        # an input that is not JSON is kept byte for byte, at the log's watermark
        mlog.log_input("passage", "lubtwin/demo/events/passage", b"\xff\x00not json", None, 8)
        script.inputs.append(("passage", "lubtwin/demo/events/passage", b"\xff\x00not json",
                              T0 + 2000 * NS, 8))
        mlog.log_input("bogus", "lubtwin/demo/events/bogus", b'{"x": 1}', None, 9)
        script.inputs.append(("bogus", "lubtwin/demo/events/bogus", b'{"x": 1}', T0 + 2000 * NS, 9))
        report = ErrorReport(line="demo", topic="lubtwin/demo/events/passage", reason="bad",
                             payload="\\xff")
        mlog.log_error(report)
        script.outputs.append(("lubtwin/demo/errors", report.model_dump_json().encode(), None))
        path = mlog.path
    assert path == day_file_path(tmp_path, "demo", DAY) and not is_unfinished(path)
    day = read_day(path)
    assert day.config_json == demo_config.model_dump_json() and day.config() == demo_config
    assert day.snapshot is not None
    assert (day.snapshot.seq, day.snapshot.watermark_ns, day.snapshot.data) == (
        0, T0 - NS, b"state-0")
    assert day.metadata == {"line": "demo", "service_day": "2026-12-14",
                            "time_zone": "America/Bogota", "part": "1"}
    assert read_inputs(path) == script.inputs
    assert read_outputs(path) == script.outputs
    fields = list(day.fields())
    expected = [(k, p, a) for k, p, a in script.outputs if a is not None]
    assert len(fields) == len(expected) == 20
    for record, (key, payload, attachment) in zip(fields, expected, strict=True):
        assert record.topic == key
        assert record.meta == FieldMeta.model_validate_json(attachment)
        assert record.values.dtype == np.dtype("<f4")
        assert record.values.view("<u4").tolist() == np.frombuffer(payload, "<u4").tolist()


def test_a_real_twin_snapshot_restores_bit_for_bit(tmp_path: Path, demo_line: LineModel) -> None:
    from services.core.handler import TwinHandler
    from twin.model import TwinModel

    handler = TwinHandler(TwinModel(demo_line))
    with McapDayLog(tmp_path, demo_line.config, handler) as mlog:
        path = mlog.open_day(T0)
    snapshot = read_day(path).snapshot
    assert snapshot is not None and snapshot.data == handler.snapshot()
    assert TwinHandler.restore(demo_line, snapshot.data).snapshot() == handler.snapshot()


def test_every_channel_is_json_with_a_schema_that_validates_its_messages(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    state, script = FakeState(watermark_ns=T0), Script()
    with McapDayLog(tmp_path, demo_config, state) as mlog:
        log_passages(mlog, state, script, [T0 + k * 240 * NS for k in range(3)])
        command = LubricatorCommand(command_id="c-1", time_ns=T0 + 999 * NS, lubricator="L1",
                                    enabled=True).model_dump_json().encode()
        mlog.log_input("command", "lubtwin/demo/command/lubricator", command, T0 + 999 * NS)
        mlog.log_input("dispense", "lubtwin/demo/events/dispense", b"[1, 2]", None)
        mlog.log_input("passage", "lubtwin/demo/events/passage", b"\x00", None)
        mlog.log_error(ErrorReport(line="demo", topic="t", reason="r", payload="p"))
        mlog.log_output("lubtwin/demo/other", b'{"free": "form"}')
        path = mlog.path
    assert path is not None
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        names = [s.name for s in summary.schemas.values()]
        assert len(names) == len(set(names)), "a schema registered twice"
        topics = [c.topic for c in summary.channels.values()]
        assert len(topics) == len(set(topics)), "a channel registered twice"
        assert set(names) == {
            "lubtwin.LineConfig", "lubtwin.StateSnapshot", "lubtwin.PassageEvent",
            "lubtwin.DispenseEvent", "lubtwin.LubricatorCommand", "lubtwin.RawInput",
            "lubtwin.FieldSample", "lubtwin.Ack", "lubtwin.LineSummary", "lubtwin.ErrorReport",
            "lubtwin.JsonObject",
        }
        for channel in summary.channels.values():
            assert channel.message_encoding == "json"
            assert channel.metadata["role"] in {"config", "snapshot", "input", "output"}
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        seen: set[str] = set()
        for message_schema, channel, message in reader.iter_messages():
            assert message_schema is not None
            root = json.loads(message_schema.data)
            validate(json.loads(message.data), root, root)
            seen.add(channel.topic)
        assert seen == set(topics)
    field_schema = json.loads(schema_bytes("lubtwin.FieldSample"))
    assert field_schema["properties"]["data"]["contentEncoding"] == "base64"
    assert set(field_schema["properties"]) == set(FieldMeta.model_fields) | {"data"}


def test_chunks_are_zstd_compressed(tmp_path: Path, demo_config: LineConfig) -> None:
    state = FakeState(watermark_ns=T0)
    with McapDayLog(tmp_path, demo_config, state, chunk_size=64 * 1024) as mlog:
        log_passages(mlog, state, Script(), [T0 + k * 240 * NS for k in range(4)])
        path = mlog.path
    assert path is not None
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) > 2
    assert {c.compression for c in chunks} == {"zstd"}
    assert sum(len(c.data) for c in chunks) < sum(c.uncompressed_size for c in chunks) / 3


def test_log_and_publish_times_are_wall_clock_and_event_time(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    state, script, clock = FakeState(watermark_ns=T0), Script(), Clock()
    with McapDayLog(tmp_path, demo_config, state, clock=clock) as mlog:
        log_passages(mlog, state, script, [T0 + 60 * NS], clock=clock)
        path = mlog.path
    assert path is not None
    start = Clock().now_ns
    with open(path, "rb") as f:
        messages = [(c.topic, m) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert [m.sequence for _, m in messages] == list(range(len(messages)))
    for topic, message in messages:
        assert start < message.log_time <= clock.now_ns, topic
    times = {topic: message.publish_time for topic, message in messages}
    assert times["lubtwin/demo/events/passage"] == T0 + 60 * NS
    assert times["lubtwin/demo/events/dispense"] == T0 + 59 * NS
    assert times["lubtwin/demo/friction/T1/left"] == T0 + 60 * NS  # the field's own time
    assert times["lubtwin/demo/acks"] == state.watermark_ns


def test_field_samples_must_match_their_metadata(tmp_path: Path, demo_config: LineConfig) -> None:
    key, payload, attachment = field_sample("demo", "T1", "left", "mu", 1, T0,
                                            np.zeros(10, dtype="<f4"))
    with McapDayLog(tmp_path, demo_config, FakeState(watermark_ns=T0)) as mlog:
        with pytest.raises(ValueError, match="10 float32 values"):
            mlog.log_output(key, payload[:-4], attachment)
        with pytest.raises(ValueError, match="without its FieldMeta"):
            mlog.log_output(key, payload)
        with pytest.raises(ValueError, match="not a JSON object"):
            mlog.log_output("lubtwin/demo/state/friction/T1/left", payload, attachment)


def test_api_keys_never_reach_the_file(tmp_path: Path, demo_config: LineConfig) -> None:
    secret = "s3cr3t-key-value"
    command = LubricatorCommand(command_id="c-1", time_ns=T0, lubricator="L1", enabled=True,
                                api_key=secret).model_dump_json()
    with McapDayLog(tmp_path, demo_config, FakeState(watermark_ns=T0)) as mlog:
        mlog.log_input("command", "lubtwin/demo/command/lubricator", command.encode(), T0)
        mlog.log_input("command", "lubtwin/demo/command/lubricator",
                       command[:-1].encode(), None)  # not JSON any more
        for text in (command, command[: command.index(secret) + 5]):  # also cut inside the key
            report = ErrorReport(line="demo", topic="lubtwin/demo/command/lubricator",
                                 reason="invalid command", payload=text)
            mlog.log_error(report)
        path = mlog.path
    assert path is not None
    payloads = [data for _, _, data in file_messages(path)]
    payloads += [r.payload for r in read_day(path).inputs()]
    assert payloads and not any(secret[:5].encode() in data for data in payloads)
    first = next(read_day(path).inputs())
    assert LubricatorCommand.model_validate_json(first.payload).api_key is None


def test_event_time_of_an_event_is_its_exit_or_its_time() -> None:
    p = PassageEvent.model_validate_json(passage(1, T0))
    d = DispenseEvent.model_validate_json(dispense(1, T0 - 5))
    assert (event_time_of(p), event_time_of(d)) == (T0, T0 - 5)


# ----- days --------------------------------------------------------------------------------
def test_files_rotate_at_local_midnight_each_starting_with_config_and_snapshot(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    assert demo_config.traffic.time_zone == "America/Bogota"
    five_utc = dt.datetime(2026, 12, 15, 5, tzinfo=dt.UTC)
    assert day_bounds_ns(DAY, BOGOTA)[1] == int(five_utc.timestamp()) * NS
    state, before, after = FakeState(watermark_ns=T0), Script(), Script()
    with McapDayLog(tmp_path, demo_config, state) as mlog:
        log_passages(mlog, state, before, [T0, MIDNIGHT_NS - 1])
        assert mlog.day == DAY and not mlog.needs_rotation(MIDNIGHT_NS - 1)
        assert mlog.needs_rotation(MIDNIGHT_NS)
        # outputs never rotate, even with a later event time
        mlog.log_output("lubtwin/demo/summary", b"{}", event_time_ns=MIDNIGHT_NS + NS)
        before.outputs.append(("lubtwin/demo/summary", b"{}", None))
        at_midnight = (state.seq, state.watermark_ns, state.data)
        # the dispense at midnight - 0.5 s stays; its passage at midnight + 0.5 s rotates
        log_passages(mlog, state, after, [MIDNIGHT_NS + NS // 2], first=10)
        assert mlog.day == DAY + dt.timedelta(days=1)
        late = passage(99, MIDNIGHT_NS - 10 * NS)  # late: before the day, stays in the new file
        mlog.log_input("passage", "lubtwin/demo/events/passage", late, MIDNIGHT_NS - 10 * NS, 5)
        after.inputs.append(("passage", "lubtwin/demo/events/passage", late,
                             MIDNIGHT_NS - 10 * NS, 5))
    first, second = day_files(tmp_path, "demo")
    assert first.name == "demo-2026-12-14.mcap" and second.name == "demo-2026-12-15.mcap"
    # the dispense of passage 10 (midnight - 0.5 s) went into the first day's file
    moved = before.inputs + after.inputs[:1]
    assert read_inputs(first) == moved and read_inputs(second) == after.inputs[1:]
    assert read_outputs(first) == before.outputs and read_outputs(second) == after.outputs
    for path in (first, second):
        messages = file_messages(path)
        assert [t for t, _, _ in messages[:2]] == ["lubtwin/demo/config",
                                                   "lubtwin/demo/state/snapshot"]
        assert [s for _, s, _ in messages[:2]] == [0, 1]
        assert json.loads(messages[0][2]) == json.loads(demo_config.model_dump_json())
    snapshot = read_day(second).snapshot
    assert snapshot is not None
    # the state when the first input of the new day arrived, before it was applied
    assert (snapshot.seq, snapshot.watermark_ns, snapshot.data) == (
        at_midnight[0] + 1, MIDNIGHT_NS - 1, f"state-{at_midnight[0] + 1}".encode())


@pytest.mark.parametrize("zone", ["America/Bogota", "America/Santiago", "Europe/Berlin",
                                  "Pacific/Apia"])
def test_service_days_are_local_days_even_across_dst(zone: str) -> None:
    tz = ZoneInfo(zone)
    day = dt.date(2026, 1, 1)
    for _ in range(366):
        start, end = day_bounds_ns(day, tz)
        assert service_day(start, tz) == day == service_day(end - 1, tz)
        assert service_day(start - 1, tz) == day - dt.timedelta(days=1)
        assert 23 * 3600 * NS <= end - start <= 25 * 3600 * NS
        day += dt.timedelta(days=1)
    if zone == "America/Santiago":  # midnight skipped by the change to summer time
        start, end = day_bounds_ns(dt.date(2026, 9, 6), tz)
        assert end - start == 23 * 3600 * NS


def test_a_restart_on_the_same_day_starts_a_new_part(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    state, first, second = FakeState(watermark_ns=T0), Script(), Script()
    with McapDayLog(tmp_path, demo_config, state) as mlog:
        log_passages(mlog, state, first, [T0])
    with McapDayLog(tmp_path, demo_config, state) as mlog:
        log_passages(mlog, state, second, [T0 + 600 * NS], first=1)
    with McapDayLog(tmp_path, demo_config, state, line="demo-replay") as mlog:
        mlog.open_day(T0)
    paths = day_files(tmp_path, "demo")
    assert [p.name for p in paths] == ["demo-2026-12-14.mcap", "demo-2026-12-14.2.mcap"]
    assert read_inputs(paths[0]) == first.inputs and read_inputs(paths[1]) == second.inputs
    assert read_day(paths[1]).metadata["part"] == "2"
    assert [p.name for p in day_files(tmp_path, "demo-replay")] == ["demo-replay-2026-12-14.mcap"]


def test_a_log_without_inputs_opens_on_the_state_day(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    report = ErrorReport(line="demo", topic="t", reason="r", payload="p")
    with McapDayLog(tmp_path, demo_config, FakeState(watermark_ns=MIDNIGHT_NS - 1)) as mlog:
        mlog.log_error(report)
        assert mlog.day == DAY
        mlog.log_input("passage", "lubtwin/demo/events/passage", passage(1, T0), T0)
        assert mlog.day == DAY  # a late event: no rotation back
    # a fresh twin knows no event time: the wall clock's day until the first input says
    clock = Clock(now_ns=MIDNIGHT_NS + 400 * 86_400 * NS)
    with McapDayLog(tmp_path / "fresh", demo_config, FakeState(), clock=clock) as mlog:
        mlog.log_error(report)
        assert mlog.day == service_day(clock.now_ns, BOGOTA)
        mlog.log_input("passage", "lubtwin/demo/events/passage", passage(1, T0), T0)
        assert mlog.day == DAY
        mlog.log_input("passage", "lubtwin/demo/events/passage", passage(2, T0 - 86_400 * NS),
                       T0 - 86_400 * NS)
        assert mlog.day == DAY
    assert [p.name for p in day_files(tmp_path / "fresh", "demo")] == [
        "demo-2026-12-14.mcap", f"demo-{service_day(clock.now_ns, BOGOTA).isoformat()}.mcap"]


# ----- durability and crashes --------------------------------------------------------------
def test_maybe_flush_makes_messages_durable_after_the_interval(
    tmp_path: Path, demo_config: LineConfig
) -> None:
    clock = Clock()
    state = FakeState(watermark_ns=T0)
    with McapDayLog(tmp_path, demo_config, state, clock=clock, flush_interval_s=1.0) as mlog:
        log_passages(mlog, state, Script(), [T0], clock=clock)
        assert mlog.path is not None
        size = mlog.path.stat().st_size
        assert not mlog.maybe_flush() and mlog.path.stat().st_size == size
        clock.now_ns += NS
        assert mlog.maybe_flush() and mlog.path.stat().st_size > size
        assert not mlog.maybe_flush()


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
        assert read_day(out).snapshot is not None


_CHILD = """
import sys, time
from pathlib import Path
import numpy as np
from schemas.loading import load_line
from tests.services.log.test_day_log import FakeState, Script, log_passages, T0, NS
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


def test_a_write_failure_drops_messages_then_starts_a_new_part(
    tmp_path: Path, demo_config: LineConfig, monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock, state = Clock(), FakeState(watermark_ns=T0)
    mlog = McapDayLog(tmp_path, demo_config, state, clock=clock, retry_after_s=10.0)
    log_passages(mlog, state, Script(), [T0], clock=clock)

    def no_space(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", no_space)
    mlog.flush(durable=True)
    monkeypatch.undo()
    assert isinstance(mlog.failure, OSError) and "write failed" in caplog.text
    log_passages(mlog, state, Script(), [T0 + 60 * NS], clock=clock)
    assert mlog.dropped == 8
    clock.now_ns += 10 * NS
    later = Script()
    log_passages(mlog, state, later, [T0 + 120 * NS], first=2, clock=clock)
    mlog.close()
    first, second = day_files(tmp_path, "demo")
    assert second.name == "demo-2026-12-14.2.mcap" and read_inputs(second) == later.inputs
    assert is_unfinished(first)  # abandoned: recover it (the next start does)
    recover(first)
    assert len(read_inputs(first)) == 2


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
