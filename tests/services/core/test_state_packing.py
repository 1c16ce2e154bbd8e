"""The handler state's packed pre-states and its capture: exact, and independent of what follows.

A pre-state's arrays are stored packed (``state_codec.pack_array``: a bit per element that is
not +0.0, and those elements' values). Checked against a plain-Python packer; a state round
trips byte for byte with its members and its reading horizon; a state of the older layout
(plain arrays, format 5) still restores to the same state; packed arrays that do not fit are
refused. A capture (``capture_handler``) taken before more events are handled encodes to the
bytes the state had when it was taken (the daemon encodes it on another thread).
"""

import io
import json
import math
import struct
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from schemas.loading import load_line
from services.core.handler import HandlerSettings, TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.core.state_codec import (
    StateError,
    capture_handler,
    encode_handler,
    pack_array,
    restore_handler,
    unpack_array,
)
from tests.services.demo_day import controlled_day
from twin.ensemble import with_members
from twin.line_model import LineModel
from twin.model import TrackState, TwinModel

MEMBERS = 4


def naive_pack(values: list[float]) -> tuple[bytes, list[bytes]]:
    """Bits (most significant first, as numpy.packbits) and the kept values' 8 bytes each."""
    words = [struct.pack("<d", v) for v in values]
    kept = [w != b"\0" * 8 for w in words]
    bits = bytearray((len(values) + 7) // 8)
    for i, keep in enumerate(kept):
        if keep:
            bits[i // 8] |= 0x80 >> (i % 8)
    return bytes(bits), [w for w, keep in zip(words, kept, strict=True) if keep]


def test_packing_is_exact_against_a_plain_packer() -> None:
    values = [0.0, -0.0, 1.5, 0.0, math.nan, 5e-324, -math.inf, 0.0, 2.0**-1074, 3.25, 0.0]
    array = np.array(values)
    bits, nonzero = pack_array(array)
    want_bits, want_values = naive_pack(values)
    assert bits.tobytes() == want_bits
    assert [struct.pack("<d", v) for v in nonzero] == want_values
    back = unpack_array(bits, nonzero, array.shape, "test")
    assert back.tobytes() == array.tobytes()  # -0.0 and NaN by their bits
    matrix = np.arange(24, dtype=np.float64).reshape(3, 8) % 5 - 2.0
    bits, nonzero = pack_array(matrix)
    assert unpack_array(bits, nonzero, (3, 8), "test").tobytes() == matrix.tobytes()


def test_unpacking_refuses_what_does_not_fit() -> None:
    array = np.array([0.0, 1.0, 0.0, 2.0, 3.0])
    bits, nonzero = pack_array(array)
    with pytest.raises(ValueError, match="values for 3 elements"):
        unpack_array(bits, nonzero[:2], (5,), "x")
    with pytest.raises(ValueError, match="bits are"):
        unpack_array(bits, nonzero, (9,), "x")
    with pytest.raises(ValueError, match="past its 5 elements"):
        unpack_array(np.array([bits[0] | 1], dtype=np.uint8), np.append(nonzero, 4.0), (5,), "x")


def events(n: int) -> list[tuple[str, bytes]]:
    groups, _ = controlled_day(n)
    out = []
    for passage, dispenses in groups:
        out += [("dispense", dispense_event(d).model_dump_json().encode()) for d in dispenses]
        out.append(("passage", passage_event(passage).model_dump_json().encode()))
    return out


def member_line() -> LineModel:
    return LineModel(with_members(load_line("demo"), MEMBERS))


def busy_handler(n: int) -> TwinHandler:
    """A handler with members after ``n`` demo passages, its horizon holding pre-states.

    A roll-back window of 300 s and horizon checkpoints every 10 minutes, so the horizon
    holds several segments within the first hours of the day.
    """
    handler = TwinHandler(TwinModel(member_line()), HandlerSettings(reorder_window_s=300.0))
    handler.horizon.checkpoint_ns = 600 * 1_000_000_000
    for kind, payload in events(n):
        assert handler.handle_raw(kind, payload).accepted
    assert sum(len(h.segments) for h in handler.horizon.tracks.values()) >= 4
    return handler


def same_pre(a: TrackState, b: TrackState) -> None:
    for field in ("rail_mg", "tor_mg", "members"):
        got, want = getattr(a, field), getattr(b, field)
        assert got.keys() == want.keys()
        for rail in want:
            assert got[rail].shape == want[rail].shape
            assert got[rail].tobytes() == want[rail].tobytes(), (field, rail)


def test_a_state_with_members_and_a_horizon_round_trips_exactly() -> None:
    handler = busy_handler(40)
    data = encode_handler(handler)
    assert encode_handler(handler) == data  # the second time from the cache: the same bytes
    restored = restore_handler(member_line(), data)
    assert encode_handler(restored) == data
    for track, held in handler.horizon.tracks.items():
        kept = restored.horizon.tracks[track]
        assert len(kept.segments) == len(held.segments)
        for segment, back in zip(held.segments, kept.segments, strict=True):
            assert segment.pre.members  # the ensemble's members are in the horizon
            same_pre(back.pre, segment.pre)
            assert back.items == segment.items
    for track, items in handler.history.tracks.items():
        for item, back in zip(items, restored.history.tracks[track], strict=True):
            assert (item.pre is None) == (back.pre is None)
            if item.pre is not None and back.pre is not None:
                same_pre(back.pre, item.pre)
    # the horizon forgets its oldest hour: its segments' keys move, the cached pieces stay right
    for held in handler.horizon.tracks.values():
        held.drop_oldest()
    again = restore_handler(member_line(), encode_handler(handler))
    for track, held in handler.horizon.tracks.items():
        for segment, back in zip(held.segments, again.horizon.tracks[track].segments, strict=True):
            same_pre(back.pre, segment.pre)
    assert encode_handler(again) == encode_handler(handler)
    # the header is what json.dumps gives for its content (pieces of it are cached text)
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        header = npz["meta"].tobytes().decode()
    assert json.dumps(json.loads(header)) == header


def plain_layout(data: bytes) -> bytes:
    """The state in the layout before packing: plain float64 pre-state arrays (format 5)."""
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        arrays: dict[str, npt.NDArray[Any]] = {name: npz[name] for name in npz.files}
    meta = json.loads(arrays.pop("meta").tobytes())
    pres = [row["pre"] for rows in meta["history"].values() for row in rows if row["pre"]]
    pres += [s["pre"] for held in meta["horizon"].values() for s in held["segments"]]
    for pre in pres:
        for name, shape in pre.pop("packed").items():
            bits = arrays.pop(f"{pre['key']}/{name}.bits")
            nonzero = arrays.pop(f"{pre['key']}/{name}.nz")
            size = int(np.prod(shape))
            plain = np.zeros(size)
            plain[np.unpackbits(bits, count=size).astype(bool)] = nonzero
            arrays[f"{pre['key']}/{name}"] = plain.reshape(shape)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **arrays)
    return buffer.getvalue()


def test_a_state_of_plain_arrays_format_5_restores_to_the_same_state() -> None:
    handler = busy_handler(30)
    data = encode_handler(handler)
    old = plain_layout(data)
    assert len(old) > len(data)  # packing is smaller: most of a rail is clean
    restored = restore_handler(member_line(), old)
    assert encode_handler(restored) == data


def test_packed_arrays_that_do_not_fit_are_refused() -> None:
    data = encode_handler(busy_handler(20))
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    name = next(n for n in arrays if n.startswith("horizon/") and n.endswith(".nz")
                and arrays[n].size)
    arrays[name] = arrays[name][:-1]
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **arrays)
    with pytest.raises(StateError, match="values for"):
        restore_handler(member_line(), buffer.getvalue())


def test_a_capture_encodes_the_state_as_of_its_taking() -> None:
    inputs = events(40)
    handler = TwinHandler(TwinModel(member_line()), HandlerSettings(reorder_window_s=300.0))
    handler.horizon.checkpoint_ns = 600 * 1_000_000_000
    for kind, payload in inputs[:-30]:
        handler.handle_raw(kind, payload)
    want = encode_handler(handler)
    captured = capture_handler(handler)
    for kind, payload in inputs[-30:]:  # the state goes on: rails, members, history, horizon
        handler.handle_raw(kind, payload)
    assert encode_handler(handler) != want
    assert captured.to_bytes() == want
