"""The full handler state as bytes and back: ``encode_handler`` and ``restore_handler``.

One ``.npz`` (no pickles): ``model`` (``TwinSnapshot.to_bytes``), the rail arrays of every
kept pre-state under ``pre/<track>/<k>/<rail>``, and ``meta``, a JSON header with the rest:
sequence number, watermark, seen ids with their event times (the dedupe horizon expires
them), counters, pending dispenses, the roll-back history, the trains applied and past,
lubricator health, desired and reported settings (``services.core.device``), the residuals
of field readings (``services.core.residuals``, once there is one; a history item of a reading
carries it as ``measurement``), the reading horizon (``services.core.reading_horizon``, its
pre-states' arrays under ``horizon/<track>/<k>/<rail>``); and ``model_version``
(``twin.model_version``). The model part carries the fleet's wheels and each track's grease
ledger with its zones' ledgers, every pre-state its track's ledger (snapshot
format 4, ``twin.model.SNAPSHOT_FORMAT``, with the top of rail: its arrays ``tor_<i>`` in the
model, ``pre/<track>/<k>/tor_<rail>`` in the pre-states; a format-1 snapshot is migrated with
clean wheels, formats 1 and 2 with zones opening on their rails, formats 1-3 with a clean top
of rail). Floats are
stored exactly (arrays as they are, scalars as ``float.hex``), so a restored handler continues
bit for bit.

A state of an older model is refused (``OldModelError``, saying what it is, what this twin
runs and what to do) unless the caller accepts it (``accept_old_model``: its lubricant,
counters and history go on under this model). One exception is exact: a state that has taken
no event and holds no lubricant is the same under every model and is taken as it is. A state
of a newer model is always refused.
"""

import io
import json
import re
import threading
import weakref
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import IO, Any

import numpy as np
import numpy.typing as npt

from schemas.measurements import EnergyAttributionReport, MeasurementEvent
from schemas.parameters import MAX_ENSEMBLE_MEMBERS
from services.core.device import DeviceSettings
from services.core.handler import HandlerSettings, TwinHandler
from services.core.history import AppliedItem, SeenIds
from services.core.outputs import Counters
from services.core.reading_horizon import (
    HorizonItem,
    HorizonSegment,
    ItemKey,
    ReadingHorizon,
    event_fields,
    item_bytes,
)
from services.core.residuals import ResidualStore
from twin.climate import TrackClimate
from twin.ensemble import PERTURBED
from twin.events import Dispense, Passage, Weather
from twin.geometry import RAILS
from twin.line_model import LineModel
from twin.model import (
    Ledger,
    TrackState,
    TwinError,
    TwinModel,
    TwinSnapshot,
    wheels_from_meta,
    wheels_to_meta,
)
from twin.model_version import MODEL_HISTORY, MODEL_VERSION

NORMALS_MOST = MAX_ENSEMBLE_MEMBERS * len(PERTURBED) * 8 + 4096
"""Most bytes of the ensemble's normals in a model snapshot (``twin.ensemble``)."""
_NOT_A_STATE = (
    ValueError, KeyError, TypeError, IndexError, AttributeError, EOFError, OSError,
    zipfile.BadZipFile,
)
"""What reading bytes that are no handler state can raise (numpy, zip, JSON, the dataclasses)."""


class StateError(ValueError):
    """Bytes that are not a lubtwin handler state, or the state of a line of other geometry."""


class OldModelError(StateError):
    """A state computed by another model version than this twin's (``twin.model_version``)."""

    def __init__(self, found: int, how_to_accept: str = "") -> None:
        self.found = found
        what = MODEL_HISTORY.get(found, "unknown to this twin")
        runs = f"this twin runs model {MODEL_VERSION} ({MODEL_HISTORY[MODEL_VERSION]})"
        if found > MODEL_VERSION:
            advice = "upgrade lubtwin to read it"
        else:
            advice = (
                "start from its events instead (re-record the day, or replay its inputs onto a "
                "fresh state)" + (f", or {how_to_accept} to run its lubricant, counters and "
                "history on under the new model" if how_to_accept else "")
            )
        super().__init__(f"state written by model {found} ({what}); {runs}: {advice}")


# ----- sizes checked before anything is expanded ------------------------------------------
# A state arrives from a file or a query answer. Before numpy reads any member, the archive's
# directory is checked: only the members a state has, each within its size (a rail array:
# its track's segments, float64), each member's declared array no larger than the member, and
# all members together no larger than the archive itself plus a little (``np.savez`` stores,
# it does not compress: a state that expands is not one of ours). So a small compressed
# archive can no longer make the reader allocate gigabytes (issue 17).
NPY_HEADER_MAX = 4096
"""Largest ``.npy`` member header accepted (bytes; numpy writes 128, or 256 for long ones)."""
MAX_META_BYTES = 64 * 1024 * 1024
"""Largest JSON header of a state (bytes). Assumption, not a measurement of a limit: the
demo day ends with a 0.2 MB header (mostly the 7-day dedupe ids), so this leaves room for
a line with some hundred times its traffic."""
EXPANSION_SLACK = 64 * 1024
"""How far the members together may exceed the archive's own size (bytes): none should."""
MAX_MEMBERS = 1_000_000
"""Most members of a state archive (the roll-back pre-states, two rails each)."""

_PRE = re.compile(r"^(?:pre|horizon)/([^/]+)/(\d{1,9})/([^/]+)\.npy$")
"""A roll-back pre-state's array (``pre/``) or a reading horizon's (``horizon/``)."""
_RAIL = re.compile(r"^(?:rail|tor)_(\d{1,6})\.npy$")
_ENSEMBLE = re.compile(r"^ens_(\d{1,6})\.npy$")
_ENSEMBLE_TOR = re.compile(r"^ens_tor_(\d{1,6})\.npy$")  # format 7: the members' top of rail
TOR_PREFIX = "tor_"
"""A pre-state's top-of-rail array of rail ``r`` is ``pre/<track>/<k>/tor_<r>`` (format 4)."""
ENSEMBLE_PREFIX = "ens_"
"""A pre-state's ensemble members of rail ``r`` (members x segments) are
``pre/<track>/<k>/ens_<r>`` (format 5, ``twin.ensemble``; absent with the ensemble off)."""
PARAMETERS_MEMBER = ENSEMBLE_PREFIX + "parameters"
"""A pre-state's members' parameter normals (members x 5): ``pre/<track>/<k>/ens_parameters``
(format 6, ``TrackState.member_normals``; absent: the line's draw)."""
ENSEMBLE_TOR_PREFIX = ENSEMBLE_PREFIX + TOR_PREFIX
"""A pre-state's members' top of rail of rail ``r`` (members x segments) is
``pre/<track>/<k>/ens_tor_<r>``, for the rails its meta's ``tor_members`` lists (format 7,
``TrackState.tor_members``; no ``tor_members``: none kept, drawn around on restore)."""
_PRE_NAMES = (
    *RAILS, *(TOR_PREFIX + r for r in RAILS), *(ENSEMBLE_PREFIX + r for r in RAILS),
    PARAMETERS_MEMBER, *(ENSEMBLE_TOR_PREFIX + r for r in RAILS),
)
"""The arrays of a pre-state, by name."""
BITS_SUFFIX = ".bits"
"""A packed pre-state array ``<name>`` (``pack_array``) is ``<key>/<name>.bits`` (which elements
are not +0.0, a bit each) and ``<key>/<name>.nz`` (their values); its shape is in the
pre-state's meta (``packed``). States before packing hold ``<key>/<name>`` plainly."""
NONZERO_SUFFIX = ".nz"
_PRE_MEMBERS = (*_PRE_NAMES, *(n + BITS_SUFFIX for n in _PRE_NAMES),
                *(n + NONZERO_SUFFIX for n in _PRE_NAMES))


def _check_npz(
    data: bytes, limit: Callable[[str], int | None], what: str, line: LineModel | None = None,
    segments: Callable[[str], int | None] = lambda name: None,
) -> None:
    """``StateError`` unless ``data`` is a zip of members ``limit`` allows, within size.

    ``limit``: a member's name -> its most bytes (None: no such member). The members together
    may not expand beyond the archive itself (module notes). ``segments``: a member's name ->
    the length of the float64 rail array it must hold (None: any array).
    """
    def refused(why: str) -> StateError:
        if line is not None:  # the sizes of another line's arrays
            return StateError(f"{what} does not fit line {line.id!r} ({why}): tracks, "
                              "segments or lubricators differ")
        return StateError(f"not a lubtwin state ({len(data)} bytes): {why}")

    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        infos = archive.infolist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise refused(f"not an .npz: {exc}") from None
    if len(infos) > MAX_MEMBERS:
        raise refused(f"{what} has {len(infos)} members, at most {MAX_MEMBERS} expected")
    total = 0
    for info in infos:
        most = limit(info.filename)
        if most is None:
            raise refused(f"{what} holds {info.filename!r}, which no state of this line has")
        if info.file_size > most:
            raise refused(
                f"{what}: {info.filename} expands to {info.file_size} bytes, at most {most} "
                "expected" + (" for this line" if line is not None else "")
            )
        total += info.file_size
    if total > len(data) + EXPANSION_SLACK:
        raise refused(
            f"{what} expands from {len(data)} to {total} bytes: a lubtwin state is stored "
            "uncompressed, so this is not one (refused before expanding it)"
        )
    for info in infos:
        try:
            with archive.open(info) as member:
                version = np.lib.format.read_magic(member)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(member)
                else:
                    shape, _, dtype = np.lib.format.read_array_header_2_0(member)
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise refused(f"{what}: {info.filename} is not a .npy array: {exc}") from None
        if dtype.hasobject:
            raise refused(f"{what}: {info.filename} holds Python objects")
        rail = segments(info.filename)
        if rail is not None and (tuple(shape) != (rail,) or dtype != np.dtype("<f8")):
            raise refused(f"{what}: {info.filename} is {dtype} {tuple(shape)}, expected "
                          f"float64 ({rail},): one value per segment of its track")
        claimed = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize if shape else dtype.itemsize
        if claimed > info.file_size:
            raise refused(
                f"{what}: {info.filename} declares {claimed} bytes of {dtype} {shape} in a "
                f"{info.file_size}-byte member"
            )


def check_state(data: bytes, line: LineModel | None = None) -> None:
    """``StateError`` unless ``data`` has the members and sizes of a handler state.

    Of any line first (the members a state has, no expansion beyond the archive), then, given
    ``line``, of its arrays' sizes; checked before any member is expanded (module notes).
    """
    def any_line(name: str) -> int | None:
        if name in ("meta.npy", "model.npy"):
            return MAX_META_BYTES + NPY_HEADER_MAX if name == "meta.npy" else len(data)
        found = _PRE.match(name)
        return len(data) if found is not None and found.group(3) in _PRE_MEMBERS else None

    _check_npz(data, any_line, "the state")
    if line is None:
        return
    rail_bytes = {t: g.n_segments * 8 + NPY_HEADER_MAX for t, g in line.geometry.items()}
    # the model: its header, two arrays per rail of the line (gauge face, top of rail) and
    # the ensemble's members of each rail (at most MAX_ENSEMBLE_MEMBERS rows) and normals
    model_most = (
        MAX_META_BYTES + NPY_HEADER_MAX + (4 + 4 * MAX_ENSEMBLE_MEMBERS) * sum(rail_bytes.values())
        + NORMALS_MOST
    )

    def this_line(name: str) -> int | None:
        if name == "meta.npy":
            return MAX_META_BYTES + NPY_HEADER_MAX
        if name == "model.npy":
            return model_most
        found = _PRE.match(name)
        if found is None or found.group(3) not in _PRE_MEMBERS:
            return None
        most = rail_bytes.get(found.group(1))
        if most is not None and found.group(3).startswith(ENSEMBLE_PREFIX):
            return MAX_ENSEMBLE_MEMBERS * most
        return most

    def pre_segments(name: str) -> int | None:
        found = _PRE.match(name)
        if found is None or found.group(3).startswith(ENSEMBLE_PREFIX) or found.group(3).endswith(
            (BITS_SUFFIX, NONZERO_SUFFIX)
        ):
            return None  # members x segments, or packed: sized by the limit, shaped when restored
        return line.geometry[found.group(1)].n_segments

    _check_npz(data, this_line, "the state", line, pre_segments)


def _check_model(data: bytes, line: LineModel) -> None:
    """``StateError`` unless a model snapshot (``TwinSnapshot``) fits ``line``'s sizes."""
    rails = [g.n_segments * 8 + NPY_HEADER_MAX for g in line.geometry.values() for _ in RAILS]
    # rail_<i> and tor_<i> (format 4) share the indices of the header's rails

    def limit(name: str) -> int | None:
        if name == "meta.npy":
            return MAX_META_BYTES + NPY_HEADER_MAX
        if name == "ens_normals.npy":
            return NORMALS_MOST
        if name == "ens_track_normals.npy":
            return NORMALS_MOST * len(line.geometry)
        if name == "ens_tor_normals.npy":
            return NORMALS_MOST
        found = _RAIL.match(name) or _ENSEMBLE.match(name) or _ENSEMBLE_TOR.match(name)
        if found is None or int(found.group(1)) >= len(rails):
            return None
        return max(rails) * (MAX_ENSEMBLE_MEMBERS if name.startswith(ENSEMBLE_PREFIX) else 1)

    sizes = sorted({g.n_segments for g in line.geometry.values()})

    def rail_segments(name: str) -> int | None:  # which rail is which: in the model's header
        return sizes[0] if len(sizes) == 1 and _RAIL.match(name) else None

    _check_npz(data, limit, "the state's model", line, rail_segments)


def state_model_version(data: bytes) -> int:
    """The model version a handler state was written by (1 if it names none); ``StateError``."""
    check_state(data)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            meta = json.loads(npz["meta"].tobytes().decode())
        if not (isinstance(meta, dict) and "seq" in meta and "history" in meta):
            raise KeyError("no handler header (a model's snapshot, or a cut one)")
        return int(meta.get("model_version", 1))
    except _NOT_A_STATE as exc:
        raise StateError(f"not a lubtwin state ({len(data)} bytes): {type(exc).__name__}: {exc}") from None


def restore_handler(
    line: LineModel,
    data: bytes,
    settings: HandlerSettings | None = None,
    *,
    accept_old_model: bool = False,
    how_to_accept: str = "",
) -> TwinHandler:
    """A handler of ``line`` holding exactly the state ``encode_handler`` saved in ``data``.

    ``StateError`` if ``data`` is no lubtwin state ("not a lubtwin state ...") or one of
    another geometry ("snapshot of line ... does not fit line ..."); the line id may differ.
    ``OldModelError`` (a ``StateError``) if it was written by another model version
    (module docstring); ``how_to_accept`` names the caller's option that sets
    ``accept_old_model`` (e.g. "start the daemon with --accept-old-model").
    """
    check_state(data, line)
    found = state_model_version(data)
    if found > MODEL_VERSION:
        raise OldModelError(found)
    try:
        handler = _decode(line, data, settings)
    except TwinError as exc:  # the model refuses a snapshot of other tracks or lubricators
        raise StateError(str(exc)) from None
    except _NOT_A_STATE as exc:
        if found < MODEL_VERSION:  # an older layout: say so rather than "not a state"
            raise OldModelError(found) from None
        raise StateError(f"not a lubtwin state ({len(data)} bytes): {type(exc).__name__}: {exc}") from None
    if found == MODEL_VERSION or accept_old_model or _untouched(handler):
        return handler
    raise OldModelError(found, how_to_accept)


def _untouched(handler: TwinHandler) -> bool:
    """No event taken and no lubricant anywhere: the same state under every model."""
    return (
        handler.seq == 0
        and handler.model.total_on_rails_mg() == 0.0
        and not any(handler.history.tracks.values())
        and not any(handler.history.pending.values())
    )


def encode_handler(handler: TwinHandler) -> bytes:
    """The exact full state of ``handler`` as ``.npz`` bytes (module docstring)."""
    return capture_handler(handler).to_bytes()


@dataclass(frozen=True)
class CapturedState:
    """A handler's state taken at one instant, not yet encoded (``capture_handler``).

    It shares nothing the handler changes afterwards: the model is a copy, the pre-states are
    the history's and the horizon's own (never changed in place: a roll-back or a new
    checkpoint puts a new one in their place), and the header holds fresh containers of
    values that do not change. So ``to_bytes`` may run on another thread while the handler
    goes on (the daemon's snapshots, ``services.daemon.daemon``).
    """

    model: TwinSnapshot
    pre_states: tuple[tuple[str, TrackState], ...]
    meta: dict[str, Any]
    horizon: "HorizonCapture"
    """The header's last entry, ``horizon``: its JSON text is made by ``to_bytes``."""

    def to_bytes(self) -> bytes:
        """The ``.npz`` bytes ``encode_handler`` gives for the captured state."""
        buffer = io.BytesIO()
        self.write_to(buffer)
        return buffer.getvalue()

    def write_to(self, file: IO[bytes]) -> None:
        """Write the ``to_bytes`` bytes to ``file`` (seekable), without holding them all.

        The daemon's snapshot thread writes a snapshot file so: no copy of tens of MB in
        memory, and the writes leave the GIL to the worker (``services.daemon.journal``).
        """
        arrays: dict[str, npt.NDArray[Any]] = {
            "model": np.frombuffer(self.model.to_bytes(), dtype=np.uint8),
        }
        for key, pre in self.pre_states:
            for name, array in _packed_arrays(pre).items():
                arrays[f"{key}/{name}"] = array
        header = json.dumps(self.meta)[:-1] + ', "horizon": ' + self.horizon.text() + "}"
        arrays["meta"] = np.frombuffer(header.encode(), dtype=np.uint8)
        np.savez(file, allow_pickle=False, **arrays)


def capture_handler(handler: TwinHandler) -> CapturedState:
    """The state of ``handler`` now, to encode later (``CapturedState.to_bytes``)."""
    pre_states: list[tuple[str, TrackState]] = []
    memory = handler.history
    history = {}
    for track, items in memory.tracks.items():
        rows = []
        for k, item in enumerate(items):
            pre_key = None
            if item.pre is not None:
                pre_key = f"pre/{track}/{k}"
                pre_states.append((pre_key, item.pre))
            rows.append({
                "time_ns": item.time_ns,
                "order": item.order,
                "passage": None if item.passage is None else event_fields(item.passage),
                "dispenses": [event_fields(d) for d in item.dispenses],
                "weather": None if item.weather is None else event_fields(item.weather),
                # a field reading's item only (states without readings keep their bytes)
                **({"measurement": item.measurement.model_dump(mode="json")}
                   if item.measurement is not None else {}),
                "pre": None if item.pre is None or pre_key is None else _pre_meta(item.pre, pre_key),
            })
        history[track] = rows
    meta = {
        "line_id": handler.line_id,
        "seq": handler.seq,
        "watermark_ns": handler.watermark_ns,
        "seen_ids": handler.seen_ids.pairs(),
        "counters": asdict(handler.counters),
        "last_event_id": handler.last_event_id,
        "order": memory.order,
        "pending": {t: [event_fields(d) for d in ds] for t, ds in memory.pending.items()},
        "history": history,
        "applied_trains": {
            train: [track, memory.tracks[track].index(item)]
            for train, (track, item) in memory.applied_trains.items()
            if item in memory.tracks[track]
        },
        "past_trains": dict(memory.past_trains),
        # only once a cap cut a track's history (states without it keep their bytes)
        **({"history_cut": dict(memory.cut_keys)} if memory.cut_keys else {}),
        "health": {lub: list(h.trains) for lub, h in handler.health.lubricators.items()},
        "reported_reservoir": sorted(handler.health.reported_reservoir),
        "device": handler.device.to_meta(),
        "model_version": MODEL_VERSION,
        # the residuals of field readings, once there is one (services.core.residuals)
        **({"residuals": handler.residuals.to_meta()} if len(handler.residuals) else {}),
        **({"energy": [r.model_dump(mode="json") for r in handler.energy.values()]}
           if handler.energy else {}),
    }
    # the reading horizon (services.core.reading_horizon), the header's last entry; always
    # written, so a state without one is known to be older than the horizon (its forgotten
    # changes are gone)
    horizon = capture_horizon(handler.horizon, pre_states)
    return CapturedState(handler.model.snapshot(), tuple(pre_states), meta, horizon)


def _decode(line: LineModel, data: bytes, settings: HandlerSettings | None) -> TwinHandler:
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        meta = json.loads(npz["meta"].tobytes().decode())
        model_bytes = npz["model"].tobytes()
        _check_model(model_bytes, line)
        model = TwinModel.restore(line, TwinSnapshot.from_bytes(model_bytes))
        handler = TwinHandler(model, settings)
        memory = handler.history
        for track, rows in meta["history"].items():
            if track not in memory.tracks:
                raise KeyError(f"history of track {track!r}, which the line does not have")
            segments = line.geometry[track].n_segments
            memory.tracks[track] = [_item(track, row, npz, segments) for row in rows]
        _restore_horizon(handler, meta, npz)
    handler.seq = meta["seq"]
    handler.timeline.watermark_ns = meta["watermark_ns"]
    handler.seen_ids = SeenIds(
        # a state saved before ids carried their time: each is kept a horizon from now
        (row, meta["watermark_ns"]) if isinstance(row, str) else (row[0], int(row[1]))
        for row in meta["seen_ids"]
    )
    handler.counters = Counters(**meta["counters"])
    handler.last_event_id = meta["last_event_id"]
    memory.order = meta["order"]
    memory.pending = {t: [_dispense(d) for d in ds] for t, ds in meta["pending"].items()}
    memory.applied_trains = {
        train: (track, memory.tracks[track][index])
        for train, (track, index) in meta["applied_trains"].items()
    }
    memory.cut_keys = {t: (int(k[0]), int(k[1])) for t, k in meta.get("history_cut", {}).items()}
    for train, exit_ns in meta["past_trains"].items():
        memory.remember_train(train, int(exit_ns))
    for lub, rows in meta["health"].items():
        handler.health.lubricators[lub].trains.extend(tuple(r) for r in rows)
    handler.health.reported_reservoir = set(meta["reported_reservoir"])
    handler.device = DeviceSettings.from_meta(meta.get("device"), set(line.lubricators))
    handler.residuals = ResidualStore.from_meta(meta.get("residuals"))
    handler.energy = {
        r["event_id"]: EnergyAttributionReport.model_validate(r) for r in meta.get("energy", [])
    }
    return handler


CapturedSegment = tuple[str, HorizonSegment, tuple[HorizonItem, ...]]
"""A horizon segment's key in the snapshot, the segment, and its items when captured."""


@dataclass(frozen=True)
class HorizonCapture:
    """The reading horizon at one instant; its JSON text made later (``text``).

    Per track: its floor key and, per segment, its key, the segment and its items then (a
    tuple: the horizon appends to the list afterwards). Kept changes and pre-states never
    change, so the text can be made on the snapshot thread: the worker's capture only copies
    the lists (the items' JSON was most of its 20-30 ms with 16 members).
    """

    tracks: tuple[tuple[str, ItemKey | None, tuple[CapturedSegment, ...]], ...]

    def text(self) -> str:
        """What ``json.dumps`` gives for the horizon's JSON form, made of pieces made once.

        A kept change's text is cached (``HorizonSegment.item_meta``), as is a kept
        pre-state's (``_cached``) and the join of a segment's item texts (``_joined_items``).
        """
        out: list[str] = []
        for track, floor_key, held in self.tracks:
            segments = []
            for key, segment, items in held:
                with _JOINED_LOCK:  # the texts a segment caches: one thread at a time
                    cached = segment.item_meta
                    cached.extend(
                        json.dumps(_horizon_item_meta(item)) for item in items[len(cached):]
                    )
                    joined = _joined_items(segment, len(items))
                segments.append('{"pre": ' + _pre_meta_text(segment.pre, key) + ', "items": ['
                                + joined + "]}")
            floor = None if floor_key is None else list(floor_key)
            out.append(json.dumps(track) + ': {"floor_key": ' + json.dumps(floor)
                       + ', "segments": [' + ", ".join(segments) + "]}")
        return "{" + ", ".join(out) + "}"


def capture_horizon(
    horizon: ReadingHorizon, pre_states: list[tuple[str, TrackState]]
) -> HorizonCapture:
    """The horizon now (``HorizonCapture``); its pre-states go into ``pre_states``."""
    tracks = []
    for track, held in horizon.tracks.items():
        if not held.segments and held.floor_key is None:
            continue
        segments = []
        for k, segment in enumerate(held.segments):
            key = f"horizon/{track}/{k}"
            pre_states.append((key, segment.pre))
            segments.append((key, segment, tuple(segment.items)))
        tracks.append((track, held.floor_key, tuple(segments)))
    return HorizonCapture(tuple(tracks))


_JOINED: dict[int, tuple["weakref.ref[HorizonSegment]", int, str]] = {}
"""Per segment alive (by ``id``): how many of its items' texts are joined, and the join."""
_JOINED_LOCK = threading.RLock()  # reentrant: a segment freed inside the block calls forget


def _joined_items(segment: HorizonSegment, count: int) -> str:
    """``", ".join(segment.item_meta[:count])``, extended from the last one made.

    A segment's items are only ever appended (``services.core.reading_horizon``), so the
    join of its first n texts never changes: a snapshot joins only the new ones (the worker
    joined every segment's texts again at every snapshot, 7-10 ms of its capture).
    """
    key = id(segment)
    with _JOINED_LOCK:
        found = _JOINED.get(key)
        if found is not None and found[0]() is segment and found[1] <= count:
            ref, done, text = found
            if done < count:
                more = ", ".join(segment.item_meta[done:count])
                text = more if not text else text + ", " + more
        else:
            text = ", ".join(segment.item_meta[:count])

            def forget(_: object) -> None:
                with _JOINED_LOCK:
                    entry = _JOINED.get(key)
                    if entry is not None and entry[0]() is None:
                        del _JOINED[key]

            ref = weakref.ref(segment, forget)
        _JOINED[key] = (ref, count, text)
    return text


def _horizon_item_meta(item: HorizonItem) -> dict[str, Any]:
    """A kept change's JSON form (``_restore_horizon`` reads it back)."""
    return {
        "key": list(item.key),
        "passage": None if item.passage is None else event_fields(item.passage),
        "dispenses": [event_fields(d) for d in item.dispenses],
        "weather": None if item.weather is None else event_fields(item.weather),
        "wheels_in": None if item.wheels_in is None
        else wheels_to_meta({"": [item.wheels_in]})[""][0],
        **({"measurement": item.measurement.model_dump(mode="json")}
           if item.measurement is not None else {}),
    }


def _restore_horizon(handler: TwinHandler, state_meta: dict[str, Any], npz: Any) -> None:
    """The horizon of ``_horizon_meta``; a state without one has a horizon from its history on.

    Such a state (saved before the horizon existed) cannot rebuild what it forgot: a reading
    before its first history item is beyond the horizon (``floor_key``).
    """
    horizon = handler.horizon
    meta = state_meta.get("horizon")
    if meta is None:
        if state_meta["seq"]:
            for track, held in horizon.tracks.items():
                items = handler.history.tracks[track]
                first = items[0].key if items else (int(state_meta["watermark_ns"]), 0)
                held.floor_key = (first[0], first[1] - 1)
        return
    for track, row in meta.items():
        if track not in horizon.tracks:
            raise KeyError(f"reading horizon of track {track!r}, which the line does not have")
        held = horizon.tracks[track]
        floor = row["floor_key"]
        held.floor_key = None if floor is None else (int(floor[0]), int(floor[1]))
        for segment_row in row["segments"]:
            segments = handler.model.line.geometry[track].n_segments
            segment = HorizonSegment(_pre_state(track, segment_row["pre"], npz, segments))
            for item in segment_row["items"]:
                wheels = item["wheels_in"]
                segment.items.append(HorizonItem(
                    (int(item["key"][0]), int(item["key"][1])),
                    None if item["passage"] is None else Passage(**item["passage"]),
                    tuple(_dispense(d) for d in item["dispenses"]),
                    None if item["weather"] is None else Weather(**item["weather"]),
                    None if wheels is None else wheels_from_meta({"": [wheels]})[""][0],
                    None if item.get("measurement") is None
                    else MeasurementEvent.model_validate(item["measurement"]).root,
                ))
            if not segment.items:
                raise ValueError(f"reading horizon of {track}: a segment without items")
            held.segments.append(segment)
            held.held_bytes += segment.bytes()
            held.item_bytes += sum(item_bytes(i) for i in segment.items)


def _pre_named_arrays(pre: TrackState) -> dict[str, npt.NDArray[Any]]:
    """A pre-state's arrays by member name: the rails, the top of rail's, the members'."""
    return {
        **pre.rail_mg,
        **{TOR_PREFIX + rail: array for rail, array in pre.tor_mg.items()},
        **{ENSEMBLE_PREFIX + rail: array for rail, array in pre.members.items()},
        **({} if pre.member_normals is None else {PARAMETERS_MEMBER: pre.member_normals}),
        **{ENSEMBLE_TOR_PREFIX + rail: array for rail, array in (pre.tor_members or {}).items()},
    }


_PRE_CACHE: dict[int, tuple["weakref.ref[TrackState]", dict[str, Any]]] = {}
"""What was made of each pre-state alive (by ``id``): its packed arrays, JSON form and text."""
_PRE_CACHE_LOCK = threading.Lock()


def _cached(pre: TrackState, what: str, make: Callable[[], Any]) -> Any:
    """``make()`` for ``pre``, made once while ``pre`` lives (by ``what``).

    A pre-state never changes once kept (``CapturedState``), so what is made of it holds as
    long as it lives; most of a snapshot are the reading horizon's pre-states, which stay two
    days. Thread-safe (the daemon encodes on its snapshot thread).
    """
    key = id(pre)
    with _PRE_CACHE_LOCK:
        found = _PRE_CACHE.get(key)
        if found is not None and found[0]() is pre and what in found[1]:
            return found[1][what]
    value = make()

    def forget(_: object) -> None:
        with _PRE_CACHE_LOCK:
            if key in _PRE_CACHE and _PRE_CACHE[key][0]() is None:
                del _PRE_CACHE[key]

    with _PRE_CACHE_LOCK:
        found = _PRE_CACHE.get(key)
        if found is None or found[0]() is not pre:
            found = (weakref.ref(pre, forget), {})
            _PRE_CACHE[key] = found
        found[1][what] = value
    return value


def _packed_arrays(pre: TrackState) -> dict[str, npt.NDArray[Any]]:
    """A pre-state's arrays packed (``pack_array``), by member name (``<name>.bits``/``.nz``)."""
    def make() -> dict[str, npt.NDArray[Any]]:
        packed: dict[str, npt.NDArray[Any]] = {}
        for name, array in _pre_named_arrays(pre).items():
            bits, nonzero = pack_array(array)
            packed[name + BITS_SUFFIX] = bits
            packed[name + NONZERO_SUFFIX] = nonzero
        return packed

    packed: dict[str, npt.NDArray[Any]] = _cached(pre, "packed", make)
    return packed


def pack_array(array: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64]]:
    """(bits, nonzero) of a float64 array: which elements are not +0.0, and their values.

    Exact: a value is kept by its bits (-0.0 and NaN are values), every other element is
    +0.0. Most of a rail is clean (three quarters of the demo line's elements after a day),
    so a pre-state packs to about a third of its bytes.
    """
    flat = np.ascontiguousarray(array, dtype=np.float64).reshape(-1)
    kept = flat.view(np.uint64) != 0
    return np.packbits(kept), flat[kept]


def unpack_array(
    bits: npt.NDArray[Any], nonzero: npt.NDArray[Any], shape: tuple[int, ...], what: str,
) -> npt.NDArray[np.float64]:
    """The array ``pack_array`` packed; ``ValueError`` (saying ``what``) if they do not fit."""
    size = int(np.prod(shape, dtype=np.int64))
    if bits.dtype != np.uint8 or bits.shape != ((size + 7) // 8,):
        raise ValueError(f"{what}: bits are {bits.dtype} {bits.shape}, expected uint8 "
                         f"({(size + 7) // 8},) for {shape}")
    if np.unpackbits(bits)[size:].any():
        raise ValueError(f"{what}: bits set past its {size} elements")
    kept = np.unpackbits(bits, count=size).astype(bool)
    if nonzero.dtype != np.dtype("<f8") or nonzero.shape != (int(kept.sum()),):
        raise ValueError(f"{what}: {nonzero.dtype} {nonzero.shape} values for {int(kept.sum())} "
                         "elements marked")
    out = np.zeros(size, dtype=np.float64)
    out[kept] = nonzero
    return out.reshape(shape)


def _pre_meta(pre: TrackState, key: str) -> dict[str, Any]:
    """A pre-state's JSON form, its arrays stored under ``key`` (exact floats)."""
    return {"key": key, **_cached(pre, "meta", lambda: _pre_meta_of(pre))}


def _pre_meta_text(pre: TrackState, key: str) -> str:
    """``json.dumps(_pre_meta(pre, key))``, its bulk made once."""
    rest: str = _cached(pre, "text", lambda: json.dumps(_cached(pre, "meta", lambda: _pre_meta_of(pre))))
    return '{"key": ' + json.dumps(key) + ", " + rest[1:]


def _pre_meta_of(pre: TrackState) -> dict[str, Any]:
    return {
        "trains_seen": pre.trains_seen,
        "reservoir_g": {lub: v.hex() for lub, v in pre.reservoir_g.items()},
        "passages": pre.passages,
        "ledger": pre.ledger.to_meta(),
        "climate": pre.climate.to_json(),
        "tor_ledger": pre.tor_ledger.to_meta(),
        # the members' top of rail: each rail's block and its first segment (format 7)
        **({} if pre.tor_members is None else {"tor_members": {
            rail: pre.tor_offsets.get(rail, 0) for rail in pre.tor_members
        }}),
        # packed arrays (``pack_array``) and their shapes; a state before them: plain arrays
        "packed": {name: list(array.shape) for name, array in _pre_named_arrays(pre).items()},
    }


def _item(track: str, row: dict[str, Any], npz: Any, segments: int) -> AppliedItem:
    pre = None if row["pre"] is None else _pre_state(track, row["pre"], npz, segments)
    return AppliedItem(
        row["time_ns"], row["order"],
        None if row["passage"] is None else Passage(**row["passage"]),
        [_dispense(d) for d in row["dispenses"]],
        pre,
        None if row.get("weather") is None else Weather(**row["weather"]),
        None if row.get("measurement") is None
        else MeasurementEvent.model_validate(row["measurement"]).root,
    )


def _pre_state(track: str, meta: dict[str, Any], npz: Any, segments: int) -> TrackState:
    """The pre-state of ``_pre_meta``, its arrays read from ``npz`` (``segments``: its track's)."""
    arrays, packed = _pre_state_arrays(meta, npz, segments)
    pre = TrackState(
        track=track,
        rail_mg={rail: arrays[rail] for rail in RAILS},
        trains_seen=meta["trains_seen"],
        reservoir_g={lub: float.fromhex(v) for lub, v in meta["reservoir_g"].items()},
        passages=meta["passages"],
        ledger=Ledger(),
        climate=TrackClimate.from_json(meta.get("climate")),
        # before format 4: no top-of-rail arrays, a clean top of rail (twin.model)
        tor_mg={rail: arrays[TOR_PREFIX + rail] for rail in RAILS if TOR_PREFIX + rail in arrays},
        tor_ledger=Ledger.from_meta(meta["tor_ledger"]) if "tor_ledger" in meta else Ledger(),
        # with the ensemble on (format 5); a pre-state without members is drawn around
        members={
            rail: arrays[ENSEMBLE_PREFIX + rail] for rail in RAILS
            if ENSEMBLE_PREFIX + rail in arrays
        },
        member_normals=arrays.get(PARAMETERS_MEMBER),
        tor_members=None if "tor_members" not in meta else {
            rail: arrays[ENSEMBLE_TOR_PREFIX + rail] for rail in meta["tor_members"]
        },
        tor_offsets={} if "tor_members" not in meta else {
            rail: _tor_offset(meta["tor_members"][rail], arrays[ENSEMBLE_TOR_PREFIX + rail], segments)
            for rail in meta["tor_members"]
        },
    )
    # a format-1 state has no ledgers: its pre-state's opens with its rails (twin.model)
    pre.ledger = (
        Ledger.from_meta(meta["ledger"]) if "ledger" in meta
        else Ledger(opening_mg=float(sum(a.sum() for a in pre.rail_mg.values())))
    )
    if packed is not None:  # read packed: the next snapshot need not pack it again
        _cached(pre, "packed", lambda: packed)
    return pre


def _tor_offset(first: object, block: npt.NDArray[Any], segments: int) -> int:
    """A pre-state's members' top-of-rail block's first segment, checked to fit its track."""
    if not isinstance(first, int) or isinstance(first, bool) or not (
        first >= 0 and first + block.shape[-1] <= segments
    ):
        raise ValueError(f"members' top of rail at segment {first!r} of width {block.shape[-1]} "
                         f"does not fit a track of {segments} segments")
    return first


def prepack(pre: TrackState) -> None:
    """Pack a pre-state now (``_packed_arrays``), so a snapshot finds it packed.

    The reading horizon calls it as it keeps a pre-state (once an hour of a track's traffic):
    a millisecond then, instead of packing every kept one on the snapshot thread at once.
    """
    _packed_arrays(pre)


def _pre_state_arrays(
    meta: dict[str, Any], npz: Any, segments: int
) -> tuple[dict[str, npt.NDArray[Any]], dict[str, npt.NDArray[Any]] | None]:
    """A pre-state's arrays by member name, and its packed arrays as read (None: plain).

    Packed (``packed`` in its meta), checked to be what ``pack_array`` gives; else plain.
    """
    key = meta["key"]
    packed = meta.get("packed")
    if packed is None:  # written before packing (format 5 and older): plain float64 arrays
        return {
            name: np.array(npz[f"{key}/{name}"], dtype=np.float64)
            for name in _PRE_NAMES if name in RAILS or f"{key}/{name}" in npz.files
        }, None
    out: dict[str, npt.NDArray[Any]] = {}
    packed_read: dict[str, npt.NDArray[Any]] = {}  # as read: what packing them gives again
    for name, dims in packed.items():
        shape = tuple(int(n) for n in dims)
        fits = (
            len(shape) == 2 and 1 <= shape[0] <= MAX_ENSEMBLE_MEMBERS
            if name.startswith(ENSEMBLE_PREFIX) else len(shape) == 1
        )
        # the members' parameter normals are members x 5 (twin.ensemble.PERTURBED), not segments;
        # their top of rail a block of at most the track's segments (TrackState.tor_offsets)
        along = len(PERTURBED) if name == PARAMETERS_MEMBER else segments
        if name.startswith(ENSEMBLE_TOR_PREFIX) and fits and 1 <= shape[-1] <= segments:
            along = shape[-1]
        if name not in _PRE_NAMES or not fits or shape[-1] != along:
            raise ValueError(f"pre-state {key}: {name} of shape {shape} does not fit its track "
                             f"({segments} segments)")
        bits, nonzero = npz[f"{key}/{name}{BITS_SUFFIX}"], npz[f"{key}/{name}{NONZERO_SUFFIX}"]
        out[name] = unpack_array(bits, nonzero, shape, f"pre-state {key}/{name}")
        packed_read[name + BITS_SUFFIX], packed_read[name + NONZERO_SUFFIX] = bits, nonzero
    if any(rail not in out for rail in RAILS):
        raise ValueError(f"pre-state {key}: its rails are missing")
    return out, packed_read


def _dispense(data: dict[str, Any]) -> Dispense:
    return Dispense(**{**data, "rails": tuple(data["rails"])})
