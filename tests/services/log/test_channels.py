"""Day-log channels: every channel is JSON with a schema that validates its messages."""

import json
from pathlib import Path

from mcap.reader import make_reader

from schemas.events import (
    ErrorReport,
    FieldMeta,
    LubricatorCommand,
)
from schemas.line import LineConfig
from services.log.channels import schema_bytes
from services.log.writer import McapDayLog
from tests.services.log.support import (
    NS,
    T0,
    FakeState,
    Script,
    is_valid,
    log_passages,
    passage,
    validate,
)


def test_the_schema_checker_catches_what_it_should() -> None:
    root = json.loads(schema_bytes("lubtwin.PassageEvent"))
    good = json.loads(passage(1, T0))
    validate(good, root, root)
    for bad in ({**good, "exit_time_ns": "1"}, {**good, "extra": 1}, {**good, "track": ""},
                {k: v for k, v in good.items() if k != "event_id"}, {**good, "direction": "up"}):
        assert not is_valid(bad, root, root), bad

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
