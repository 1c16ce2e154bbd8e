"""The channels of a day file: topics, roles and kinds, the JSON Schema of each, message bodies.

Every channel is ``message_encoding="json"`` with a ``jsonschema`` schema, so Foxglove
decodes it; the package docstring (``services.log``) lists them.
"""

import base64
import json
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ValidationError

from schemas.alarms import AlarmMessage
from schemas.events import (
    Ack,
    DesiredSettings,
    DispenseEvent,
    ErrorReport,
    FieldMeta,
    LubricatorCommand,
    PassageEvent,
    ReportedSettings,
    WeatherEvent,
)
from schemas.line import LineConfig
from schemas.measurements import EnergyAttributionReport, MeasurementEvent, Residual
from services.bus.keys import (
    ADHESION_SPREAD_WORD,
    QUANTITY_OF_WORD,
    SPREAD_WORD,
    LineKeys,
    line_prefix,
)
from services.log.errors import McapLogError
from services.log.layout import event_time_of
from services.log.records import StartSnapshot


@dataclass(frozen=True)
class ChannelSpec:
    """One channel of a day file: its topic, ``role`` and ``kind`` metadata, its schema.

    A file registers each (``key``, ``topic``) once, and each schema once.
    """

    role: str  # config, snapshot, input, output
    kind: str | None  # passage, dispense, command, raw, field, summary, ack, error, alarm, other
    schema: str  # a name of ``schema_bytes``
    topic: str

    @property
    def key(self) -> str:
        """``role`` or ``role:kind``: with the topic, what a channel is registered under."""
        return self.role if self.kind is None else f"{self.role}:{self.kind}"

    @property
    def metadata(self) -> dict[str, str]:
        """The channel metadata readers select on."""
        return {"role": self.role} if self.kind is None else {"role": self.role, "kind": self.kind}


def config_channel(line: str) -> ChannelSpec:
    """``lubtwin/<line>/config``: the ``LineConfig``, first message of every file."""
    return ChannelSpec("config", None, "lubtwin.LineConfig", LineKeys(line).config)


def snapshot_channel(line: str) -> ChannelSpec:
    """``lubtwin/<line>/state/snapshot``: the state the file starts from."""
    return ChannelSpec(
        "snapshot", None, "lubtwin.StateSnapshot", LineKeys(line).state_snapshot
    )


def raw_input_channel(line: str) -> ChannelSpec:
    """``lubtwin/<line>/inputs/raw``: inputs that are not strict JSON valid for their channel."""
    return ChannelSpec("input", "raw", "lubtwin.RawInput", LineKeys(line).raw_inputs)


def raw_output_channel(line: str) -> ChannelSpec:
    """``lubtwin/<line>/outputs/raw``: outputs (heard by a recorder) not valid for their channel.

    A log-only topic, like ``inputs/raw``: nothing is published on it.
    """
    return ChannelSpec("output", "raw", "lubtwin.RawInput", f"{line_prefix(line)}outputs/raw")


_INPUT_MODELS: dict[str, type[BaseModel]] = {
    "passage": PassageEvent,
    "dispense": DispenseEvent,
    "command": LubricatorCommand,
    "report": ReportedSettings,
    "weather": WeatherEvent,
    "measurement": MeasurementEvent,
}


def input_channel(kind: str, topic: str) -> ChannelSpec:
    """An input under the key it arrived on, with its pydantic schema (any object if unknown)."""
    model = _INPUT_MODELS.get(kind)
    schema = "lubtwin.JsonObject" if model is None else f"lubtwin.{model.__name__}"
    return ChannelSpec("input", kind, schema, topic)


def output_channel(line: str, topic: str) -> ChannelSpec:
    """An output under its bus key: field samples, summary, acks, errors, or any object."""
    rest = topic.removeprefix(line_prefix(line))
    head = rest.split("/", 1)[0]
    if head in QUANTITY_OF_WORD or head in (SPREAD_WORD, ADHESION_SPREAD_WORD):  # ..._spread
        kind, schema = "field", "lubtwin.FieldSample"
    elif head == "device" and rest.endswith("/settings"):
        kind, schema = "desired", "lubtwin.DesiredSettings"
    else:
        kind, schema = {
            "summary": ("summary", "lubtwin.LineSummary"),
            "acks": ("ack", "lubtwin.Ack"),
            "errors": ("error", "lubtwin.ErrorReport"),
            "alarms": ("alarm", "lubtwin.AlarmMessage"),
            "residuals": ("residual", "lubtwin.Residual"),
            "energy": ("energy", "lubtwin.EnergyAttributionReport"),
        }.get(rest, ("other", "lubtwin.JsonObject"))
    return ChannelSpec("output", kind, schema, topic)


# ----- schemas ------------------------------------------------------------------------------
def _snapshot_schema() -> dict[str, Any]:
    return {
        "title": "StateSnapshot",
        "description": "The exact twin state a file starts from (TwinHandler.snapshot()).",
        "type": "object",
        "properties": {
            "seq": {"type": "integer", "minimum": 0,
                    "description": "Sequence number of the state."},
            "watermark_ns": {"type": "integer",
                             "description": "Event time of the state (ns UTC)."},
            "format": {"const": "npz", "type": "string"},
            "data": {"type": "string", "contentEncoding": "base64",
                     "description": "The .npz bytes."},
        },
        "required": ["seq", "watermark_ns", "format", "data"],
        "additionalProperties": False,
    }


def _field_schema() -> dict[str, Any]:
    schema = FieldMeta.model_json_schema(mode="serialization")
    schema["title"] = "FieldSample"
    schema["description"] = (
        "A field sample: the FieldMeta attachment's fields plus `data`, the payload."
    )
    schema["properties"]["data"] = {
        "type": "string", "contentEncoding": "base64",
        "description": "The `count` values, float32 little-endian.",
    }
    schema["required"] = [*schema["required"], "data"]
    return schema


def _raw_input_schema() -> dict[str, Any]:
    return {
        "title": "RawInput",
        "description": "A message not valid for its own channel (not strict JSON, or not of "
        "that channel's schema), kept byte for byte.",
        "type": "object",
        "properties": {
            "topic": {"type": "string", "description": "Key it arrived on."},
            "kind": {"type": "string", "description": "passage, dispense, command, ..."},
            "data": {"type": "string", "contentEncoding": "base64", "description": "Payload."},
            "reason": {"type": "string",
                       "description": "Why it is not on its own channel (absent in older files)."},
        },
        "required": ["topic", "kind", "data"],
        "additionalProperties": False,
    }


def _any_object(title: str, description: str) -> Callable[[], dict[str, Any]]:
    return lambda: {
        "title": title, "description": description, "type": "object",
        "additionalProperties": True,
    }


_SCHEMAS: dict[str, Callable[[], dict[str, Any]]] = {
    "lubtwin.LineConfig": lambda: LineConfig.model_json_schema(mode="serialization"),
    "lubtwin.StateSnapshot": _snapshot_schema,
    "lubtwin.PassageEvent": PassageEvent.model_json_schema,
    "lubtwin.DispenseEvent": DispenseEvent.model_json_schema,
    "lubtwin.LubricatorCommand": LubricatorCommand.model_json_schema,
    "lubtwin.ReportedSettings": ReportedSettings.model_json_schema,
    "lubtwin.WeatherEvent": WeatherEvent.model_json_schema,
    "lubtwin.MeasurementEvent": MeasurementEvent.model_json_schema,
    "lubtwin.DesiredSettings": lambda: DesiredSettings.model_json_schema(mode="serialization"),
    "lubtwin.RawInput": _raw_input_schema,
    "lubtwin.FieldSample": _field_schema,
    "lubtwin.LineSummary": _any_object(
        "LineSummary", "Per-track figures, lubricator health and counters of the line."
    ),
    "lubtwin.Ack": lambda: Ack.model_json_schema(mode="serialization"),
    "lubtwin.ErrorReport": lambda: ErrorReport.model_json_schema(mode="serialization"),
    "lubtwin.AlarmMessage": lambda: AlarmMessage.model_json_schema(mode="serialization"),
    "lubtwin.Residual": lambda: Residual.model_json_schema(mode="serialization"),
    "lubtwin.EnergyAttributionReport": lambda: EnergyAttributionReport.model_json_schema(
        mode="serialization"
    ),
    "lubtwin.JsonObject": _any_object("JsonObject", "A JSON object of no fixed form."),
}
"""Schema name -> its JSON Schema; inputs as accepted (validation), outputs as dumped."""


@cache
def schema_bytes(name: str) -> bytes:
    """The JSON Schema registered under ``name`` (``lubtwin.PassageEvent``, ...), as bytes."""
    return json.dumps(_SCHEMAS[name](), separators=(",", ":")).encode()


# ----- strict JSON ---------------------------------------------------------------------------
def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON (RFC 8259 has no NaN or Infinity)")


def strict_json_object(payload: bytes) -> tuple[dict[str, Any] | None, str | None]:
    """The payload as an RFC 8259 JSON object, or (None, why it is not one).

    Python's ``json`` reads ``NaN``, ``Infinity`` and ``-Infinity``; JSON (and
    ``JSON.parse``) has none of them: they are refused here.
    """
    try:
        data = json.loads(payload, parse_constant=_refuse_constant)
    except UnicodeDecodeError:
        return None, "not UTF-8 text"
    except json.JSONDecodeError as exc:
        return None, f"not JSON: {exc}"
    except RecursionError:
        return None, "not JSON: nested too deeply"
    except ValueError as exc:
        return None, str(exc)
    if not isinstance(data, dict):
        return None, f"a JSON {type(data).__name__}, not an object"
    return data, None


def as_json_object(payload: bytes) -> dict[str, Any] | None:
    """The payload as a strict JSON object, or None if it is not one (it goes to a raw channel)."""
    return strict_json_object(payload)[0]


def strict_json(data: Any) -> bytes:
    """Compact RFC 8259 JSON of ``data`` (``ValueError`` on NaN or an infinity)."""
    return json.dumps(data, separators=(",", ":"), allow_nan=False).encode()


_OUTPUT_MODELS: dict[str, type[BaseModel]] = {
    "ack": Ack, "error": ErrorReport, "desired": DesiredSettings, "alarm": AlarmMessage,
    "residual": Residual, "energy": EnergyAttributionReport,
}


def channel_problem(channel: ChannelSpec, payload: bytes) -> str | None:
    """Why ``payload`` may not be a message of ``channel`` (None: it may).

    A message of a ``json`` channel is strict JSON (``strict_json_object``) and valid against
    the channel's schema: inputs, acks, errors and desired settings against their pydantic
    model (the model the schema is generated from; the models are strict), other channels
    any object.
    """
    data, why = strict_json_object(payload)
    if data is None:
        return why
    model = (_INPUT_MODELS if channel.role == "input" else _OUTPUT_MODELS).get(channel.kind or "")
    if model is None:
        return None
    try:
        model.model_validate_json(payload)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "the message"
        return f"not a valid {model.__name__} ({where}: {first['msg']})"
    return None


def payload_event_time(kind: str, payload: bytes, default: int) -> int:
    """The event time an input's payload carries (a passage's exit), else ``default``."""
    model = _INPUT_MODELS.get(kind)
    if model is None:
        return default
    try:
        event = model.model_validate_json(payload)
    except ValidationError:
        return default
    return event_time_of(event)  # type: ignore[arg-type]


# ----- message bodies -----------------------------------------------------------------------


def snapshot_message(snapshot: StartSnapshot) -> bytes:
    """The ``lubtwin.StateSnapshot`` message of a start state."""
    return json.dumps({
        "seq": snapshot.seq,
        "watermark_ns": snapshot.watermark_ns,
        "format": "npz",
        "data": base64.b64encode(snapshot.data).decode("ascii"),
    }, separators=(",", ":")).encode()


def decode_snapshot(data: bytes) -> StartSnapshot:
    """The start state of a ``lubtwin.StateSnapshot`` message."""
    body = json.loads(data)
    return StartSnapshot(body["seq"], body["watermark_ns"], base64.b64decode(body["data"]))


def raw_input_message(topic: str, kind: str, payload: bytes, reason: str | None = None) -> bytes:
    """The ``lubtwin.RawInput`` message of a message not valid for its own channel."""
    body = {"topic": topic, "kind": kind, "data": base64.b64encode(payload).decode("ascii")}
    if reason is not None:
        body["reason"] = reason
    return strict_json(body)


def decode_raw_input(data: bytes) -> tuple[str, str, bytes]:
    """(kind, topic, payload) of a ``lubtwin.RawInput`` message, the payload byte for byte."""
    raw = json.loads(data)
    return raw["kind"], raw["topic"], base64.b64decode(raw["data"])


def raw_reason(data: bytes) -> str | None:
    """The ``reason`` of a ``lubtwin.RawInput`` message (None in files older than it)."""
    reason = json.loads(data).get("reason")
    return reason if isinstance(reason, str) else None


def field_sample_message(meta: FieldMeta, payload: bytes) -> bytes:
    """The ``lubtwin.FieldSample`` message: the ``FieldMeta`` fields plus ``data`` (base64)."""
    data = base64.b64encode(payload).decode("ascii")
    return f'{meta.model_dump_json()[:-1]},"data":"{data}"}}'.encode()


def decode_field_sample(data: bytes) -> tuple[FieldMeta, npt.NDArray[np.float32]]:
    """The ``FieldMeta`` and the float32 values of a ``lubtwin.FieldSample`` message, exactly."""
    body = json.loads(data)
    raw = base64.b64decode(body.pop("data"), validate=True)
    meta = FieldMeta.model_validate(body)
    values = np.frombuffer(raw, dtype="<f4")
    if values.shape[0] != meta.count:
        raise McapLogError(
            f"field sample holds {values.shape[0]} values, its metadata says {meta.count}"
        )
    return meta, values
