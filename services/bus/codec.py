"""Encoding of bus messages: field samples, events from model objects, JSON helpers."""

import json
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.events import DispenseEvent, FieldMeta, PassageEvent
from services.core.handler import FieldUpdate
from twin.events import Dispense, Passage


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


def passage_event(passage: Passage) -> PassageEvent:
    """The bus event of a model passage."""
    return PassageEvent(
        event_id=passage.event_id,
        exit_time_ns=passage.exit_time_ns,
        entry_time_ns=passage.entry_time_ns,
        track=passage.track,
        direction=passage.direction,
        train_id=passage.train_id,
        consist=passage.consist,
        mean_speed_m_s=passage.mean_speed_m_s,
    )


def dispense_event(dispense: Dispense) -> DispenseEvent:
    """The bus event of a model dispense."""
    return DispenseEvent(
        event_id=dispense.event_id,
        time_ns=dispense.time_ns,
        lubricator=dispense.lubricator,
        mass_g=dispense.mass_g,
        target=dispense.target,
        rails=dispense.rails or None,  # type: ignore[arg-type]
        train_id=dispense.train_id,
        reservoir_kg=dispense.reservoir_kg,
    )


def json_bytes(data: Any) -> bytes:
    """Compact JSON (NaN refused: every published number is finite)."""
    return json.dumps(data, separators=(",", ":"), allow_nan=False).encode()
