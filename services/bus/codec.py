"""Every message on the bus, both ways: bytes <-> schemas (``services.bus.keys`` names where).

- fields: float32 little-endian values, a ``FieldMeta`` JSON attachment (with the rail's
  flange-contact spans; an adhesion field's span is the whole rail: the tread touches it
  wherever a train runs);
- events and commands: their ``schemas.events`` model as JSON (reading an *input* strictly,
  with the twin's error wording, is ``services.core.inputs.parse_event``);
- acks, error reports: ``Ack`` and ``ErrorReport`` JSON;
- a unit's settings: ``DesiredSettings`` down, ``ReportedSettings`` up (JSON);
- summaries and query answers: compact JSON (``json_bytes``);
- the state snapshot: ``TwinHandler.snapshot()`` bytes with ``{"seq": n}`` attached.

Every sample and reply says which with its Zenoh encoding (``ENCODING_*``):
``application/json`` for JSON, ``application/octet-stream;f32le`` for a field (the
``FieldMeta`` attachment gives its layout), ``application/octet-stream;npz`` for the snapshot.
"""

import json
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import zenoh

from schemas.events import (
    Ack,
    DesiredSettings,
    DispenseEvent,
    ErrorReport,
    FieldMeta,
    LubricatorCommand,
    PassageEvent,
    ReportedSettings,
)
from services.bus.keys import Quantity
from services.core.outputs import FieldUpdate
from twin.line_model import ContactSpans

# ----- encodings ---------------------------------------------------------------------------
ENCODING_JSON = zenoh.Encoding.APPLICATION_JSON
"""Events, commands, acks, error reports, summaries, query answers."""
ENCODING_FIELD = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("f32le")
"""A rail's field: float32 little-endian values, one per segment, ``FieldMeta`` attached."""
ENCODING_SNAPSHOT = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("npz")
"""The twin state: a numpy ``.npz`` archive (``TwinHandler.snapshot()``), ``{"seq"}`` attached."""
ENCODING_TEXT = zenoh.Encoding.TEXT_PLAIN
"""A query's error reply that is a plain message."""



# ----- fields ----------------------------------------------------------------------------
def field_sample(
    values: npt.NDArray[Any],
    *,
    line: str,
    track: str,
    rail: str,
    quantity: Quantity | Literal["mu_spread", "adhesion_spread"],
    segment_length_m: float,
    seq: int,
    event_time_ns: int,
    contact_spans: ContactSpans,
) -> tuple[bytes, bytes]:
    """(payload, attachment) of a whole rail's field: float32 LE values and JSON metadata.

    ``contact_spans``: where a flange touches the rail (``LineModel.contact_spans``), in the
    metadata so the payload stays one float32 per segment.
    """
    meta = FieldMeta(
        line=line,
        track=track,
        rail=rail,
        quantity=quantity,
        first_chainage_m=0.0,
        segment_length_m=segment_length_m,
        count=int(values.shape[0]),
        seq=seq,
        event_time_ns=event_time_ns,
        contact_spans=contact_spans,
    )
    return np.ascontiguousarray(values, dtype="<f4").tobytes(), meta.model_dump_json().encode()


def encode_field(
    update: FieldUpdate, line: str, quantity: Quantity, segment_length_m: float
) -> tuple[bytes, bytes]:
    """(payload, attachment) of one quantity of a handler's field update."""
    values = {"mu": update.mu, "lubricant_mg": update.lubricant_mg,
              "adhesion_mu": update.adhesion_mu}[quantity]
    return field_sample(
        values, line=line, track=update.track, rail=update.rail, quantity=quantity,
        segment_length_m=segment_length_m, seq=update.seq, event_time_ns=update.event_time_ns,
        contact_spans=spans_of(quantity, update.contact_spans, int(values.shape[0])),
    )


def encode_spread(update: FieldUpdate, line: str, segment_length_m: float) -> tuple[bytes, bytes]:
    """(payload, attachment) of a field update's ensemble spread: p10, p50, p90 of mu.

    Three arrays of one float32 per segment, one after the other (``FieldMeta`` quantity
    ``mu_spread``, count 3 x segments); the flange's contact spans, of each third.
    """
    assert update.mu_spread is not None
    return field_sample(
        update.mu_spread.reshape(-1), line=line, track=update.track, rail=update.rail,
        quantity="mu_spread", segment_length_m=segment_length_m, seq=update.seq,
        event_time_ns=update.event_time_ns, contact_spans=update.contact_spans,
    )


def spans_of(quantity: Quantity, flange_spans: ContactSpans, count: int) -> ContactSpans:
    """The contact spans a field of ``quantity`` carries.

    The flange's for the gauge face, the whole rail for the top of rail (the tread touches
    wherever a train runs).
    """
    if quantity != "adhesion_mu":
        return flange_spans
    return ((0, count),) if count else ()


def decode_field(payload: bytes, attachment: bytes) -> tuple[FieldMeta, npt.NDArray[np.float32]]:
    """Inverse of ``field_sample``; ``ValueError`` if values and metadata disagree."""
    meta = FieldMeta.model_validate_json(attachment)
    values = np.frombuffer(payload, dtype="<f4")
    if values.shape[0] != meta.count:
        raise ValueError(f"field payload holds {values.shape[0]} values, metadata says {meta.count}")
    return meta, values


# ----- events, commands, acks, errors -----------------------------------------------------
def encode_message(
    message: PassageEvent | DispenseEvent | LubricatorCommand | Ack | ErrorReport
    | DesiredSettings | ReportedSettings,
) -> bytes:
    """The JSON bytes of a schema message as published."""
    return message.model_dump_json().encode()


def decode_ack(payload: bytes) -> Ack:
    """An ``Ack`` from ``acks``; ``pydantic.ValidationError`` if it is not one."""
    return Ack.model_validate_json(payload)


def decode_desired(payload: bytes) -> DesiredSettings:
    """A ``DesiredSettings`` from ``device/<id>/settings``; ``pydantic.ValidationError`` if not."""
    return DesiredSettings.model_validate_json(payload)


def decode_error_report(payload: bytes) -> ErrorReport:
    """An ``ErrorReport`` from ``errors``; ``pydantic.ValidationError`` if it is not one."""
    return ErrorReport.model_validate_json(payload)


# ----- JSON: summaries, answers, the snapshot's attachment ---------------------------------
def json_bytes(data: Any) -> bytes:
    """Compact JSON (NaN refused: every published number is finite)."""
    return json.dumps(data, separators=(",", ":"), allow_nan=False).encode()


def decode_json(payload: bytes) -> Any:
    """Inverse of ``json_bytes`` (``ValueError`` if it is not JSON)."""
    return json.loads(payload)


def snapshot_attachment(seq: int) -> bytes:
    """What a ``state/snapshot`` answer carries besides the state: its sequence number."""
    return json_bytes({"seq": seq})


def snapshot_seq(attachment: bytes | None) -> int:
    """The sequence number of a ``state/snapshot`` answer, -1 if it carries none."""
    meta = {} if attachment is None else json.loads(attachment)
    return int(meta.get("seq", -1))


def encode_adhesion_spread(
    update: FieldUpdate, line: str, segment_length_m: float
) -> tuple[bytes, bytes]:
    """(payload, attachment) of a field update's spread of adhesion mu: p10, p50, p90.

    As ``encode_spread`` (``FieldMeta`` quantity ``adhesion_spread``, count 3 x segments), the
    tread's contact span (the whole rail, as ``adhesion_mu``'s), of each third.
    """
    assert update.adhesion_spread is not None
    n = int(update.adhesion_spread.shape[-1])
    return field_sample(
        update.adhesion_spread.reshape(-1), line=line, track=update.track, rail=update.rail,
        quantity="adhesion_spread", segment_length_m=segment_length_m, seq=update.seq,
        event_time_ns=update.event_time_ns,
        contact_spans=spans_of("adhesion_mu", update.contact_spans, n),
    )
