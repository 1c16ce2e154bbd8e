"""Encoding of bus messages: field samples and JSON helpers."""

import json
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.events import FieldMeta
from services.core.outputs import FieldUpdate


def topic(line: str, *parts: str) -> str:
    """A key expression under ``lubtwin/<line>/``."""
    return "/".join(("lubtwin", line, *parts))


def encode_field(
    update: FieldUpdate, line: str, quantity: str, segment_length_m: float
) -> tuple[bytes, bytes]:
    """(payload, attachment) of one field sample: float32 LE values and JSON metadata."""
    values = update.mu if quantity == "mu" else update.lubricant_mg
    meta = FieldMeta(
        line=line,
        track=update.track,
        rail=update.rail,
        quantity=quantity,
        first_chainage_m=0.0,
        segment_length_m=segment_length_m,
        count=int(values.shape[0]),
        seq=update.seq,
        event_time_ns=update.event_time_ns,
    )
    return np.ascontiguousarray(values, dtype="<f4").tobytes(), meta.model_dump_json().encode()


def decode_field(payload: bytes, attachment: bytes) -> tuple[FieldMeta, npt.NDArray[np.float32]]:
    """Inverse of ``encode_field``."""
    meta = FieldMeta.model_validate_json(attachment)
    values = np.frombuffer(payload, dtype="<f4")
    if values.shape[0] != meta.count:
        raise ValueError(f"field payload holds {values.shape[0]} values, metadata says {meta.count}")
    return meta, values


def json_bytes(data: Any) -> bytes:
    """Compact JSON (NaN refused: every published number is finite)."""
    return json.dumps(data, separators=(",", ":"), allow_nan=False).encode()
