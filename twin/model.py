"""The stateful twin: rail lubricant of every rail plus lubricator counters (SPEC §1, §5).

``TwinModel.apply_passage(passage, dispenses)`` applies one passage with the dispenses that
belong to it; ``deposit(dispense)`` puts a dispense with no train on the rail at once. In the
live twin grease enters only through dispenses; controllers only generate them
(``twin.controllers``). ``snapshot()``/``restore()`` round-trip the full state exactly.
"""

import bisect
import hashlib
import io
import json
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Self

import numpy as np
import numpy.typing as npt

from schemas.lubricator import Lubricator
from twin.climate import LOSS_CAUSES, TrackClimate, settle_segments, weather_segments
from twin.contact import PassageContact, RailContact
from twin.ensemble import Ensemble
from twin.events import Dispense, Passage, Weather
from twin.friction import count_below, friction_mu, tor_law, tor_mu_field
from twin.geometry import RAILS
from twin.id_cache import IdCache
from twin.kernel import KernelParameters, RailTransport, transport_rail
from twin.line_model import LineModel, RailRegions
from twin.tread import tread_wheelsets
from twin.tread_kernel import TreadKernelParameters, transport_tread
from twin.wheels import physical_wheel, tread_wheel

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
RailKey = tuple[str, str]
ItemKey = tuple[int, int]  # (event time ns, arrival order) of the passage that left a version

SNAPSHOT_FORMAT = 7
"""Version of ``TwinSnapshot.to_bytes``: 2 adds the fleet's wheels and the grease ledger
(issue 11), 3 the per-zone ledgers (``ZoneLedger``), 4 the top of rail (issue 12: every
rail's top-of-rail product, the wheels' top-of-rail loads, the top-of-rail ledgers), 5 the
assimilation ensemble (issue 13: the members' normals ``ens_normals`` and their rails
``ens_<i>``, absent when it is off), 6 each track's members' parameter normals
(``ens_track_normals``, tracks x members x 5, tracks in the header's ``ens_tracks``; a
reading updates them, ``twin.assimilation``): a format-5 snapshot migrates exactly with
every track at the line's draw (no parameter was updated before format 6), 7 the members'
top of rail (``twin.tor_members``: their normals ``ens_tor_normals`` and the rails that hold
product, ``ens_tor_<i>`` for the header's ``ens_tor_rails``; a rail not listed is clean): a
snapshot of format 6 or older opens with the members' top of rail drawn around the
deterministic one (``Ensemble.draw_tor_around``), as the gauge face's migration. A snapshot
without members opened by a model running
an ensemble gets its members drawn around its rails (``Ensemble.draw_around``). A
snapshot of format 1-3 opens with a clean top of rail (no product on any rail or wheel, its
ledgers empty): a migration, not a refusal, which ``TwinSnapshot.migrated_from`` records and
the model logs. A version-1 snapshot (no ``format`` in
its header) is migrated exactly: the old model ran every passage with clean wheels, so its
fleet holds nothing, and each track's ledger opens with what is on its rails. A version-2
snapshot is migrated with its zone ledgers opening at the snapshot: each with what lies on
its segments, its flows counted from then on (docs/model.md). Any other version is refused
with a message."""

NS = 1_000_000_000
LOST_CARRIED_OFF = "carried_off_line"
"""Lost cause: lubricant the wheels carry off a track with wheel memory off (it leaves the line)."""
LOST_EXPIRED = "expired_on_wheels"
"""Lost cause: wheel lubricant lost off the line between a train's passages (decay)."""
FORGET_AFTER_TAU = 20.0
"""A train off the line this many wheel time constants is forgotten (exp(-20) = 2e-9 left)."""


class TwinError(ValueError):
    """An event the twin cannot apply; the message says what was wrong and what was expected."""


@dataclass
class RailResult:
    """One rail's part of a passage; arrays in track chainage order.

    ``records_mu``/``records_wheel_mg`` have one row per entry of ``recorded_wheels`` (the
    first and the last flange-contact wheel): mu met (NaN out of flange contact) and the
    lubricant brought into each segment (mg); none when ``TwinModel.record_wheels`` is off.
    """

    track: str
    rail: str
    energy_j: FloatArray
    dry_energy_j: FloatArray
    consumed_mg: FloatArray
    wear_ug: FloatArray
    dry_wear_ug: FloatArray
    wheel_doses: list[tuple[int, int, float]]  # (wheel, track segment, mg)
    rail_deposit_mg: FloatArray
    wheel_exit_mg: float
    recorded_wheels: tuple[int, ...]
    records_mu: FloatArray
    records_wheel_mg: FloatArray
    dosed_by: dict[str, float] = field(default_factory=dict)  # lubricator -> mg on this rail
    wheel_in_mg: float = 0.0  # brought in by the train's wheels from its last passage (mg)
    wheel_exit: FloatArray | None = None  # per kernel row, carried off the track's end (mg)
    off_contact_lost_mg: float = 0.0  # lost by the wheels out of flange contact (mg)
    aged_mg: float = 0.0  # aged on this rail since the track's previous event (mg)
    washed_mg: float = 0.0  # washed off this rail since the track's previous event (mg)
    off_contact_lost_by_segment: FloatArray | None = None  # per segment (mg)
    edge_flux_mg: FloatArray | None = None  # per region edge (LineModel.regions): wheels across

    @property
    def lost_mg(self) -> float:
        """Lubricant this rail's part of the passage lost: out of contact, aged, washed (mg)."""
        return self.off_contact_lost_mg + self.aged_mg + self.washed_mg

    @property
    def dosed_mg(self) -> float:
        """Lubricant that entered the rail's contact in this passage (mg)."""
        return float(sum(mg for _, _, mg in self.wheel_doses) + self.rail_deposit_mg.sum())


@dataclass
class PassageResult:
    """What a passage did on each rail of its track."""

    passage: Passage
    rails: dict[str, RailResult]
    lost_mg: dict[str, float] = field(default_factory=dict)  # per cause (twin.climate), mg
    top_of_rail: "TorPassageResult | None" = None  # None: nothing on that track's top of rail


@dataclass
class TorRailResult:
    """One rail's top of rail in a passage; arrays per segment, track order."""

    energy_j: FloatArray  # frictional energy of every tread on it (J)
    dry_energy_j: FloatArray  # the same on a dry top of rail (J)
    consumed_mg: FloatArray
    deposit_mg: FloatArray  # the top-of-rail units' shots, before the first wheel
    wheel_in_mg: float = 0.0  # brought by the treads from the train's last passage (mg)
    wheel_exit_mg: float = 0.0  # on the treads as they leave the track (mg)


@dataclass
class TorPassageResult:
    """What a passage did on the top of rail of its track (issue 12)."""

    rails: dict[str, TorRailResult]
    wheels_out: dict[str, float]  # every tread's load as the train leaves (mg, by name)


@dataclass
class WheelVersion:
    """What a train's wheels carried when one of its passages left a track.

    ``key`` orders the versions of a train (the passage's event time and arrival order,
    ``services.core.history.AppliedItem.key``), ``exit_ns`` starts the off-line decay, ``mg``
    holds every physical wheel's lubricant by name (``twin.wheels.physical_wheel``).
    """

    key: ItemKey
    exit_ns: int
    mg: dict[str, float]
    tor_mg: dict[str, float] = field(default_factory=dict)
    """Top-of-rail product on every wheel's tread (mg), by ``twin.wheels.tread_wheel`` name."""

    def copy(self) -> "WheelVersion":
        """An independent copy."""
        return WheelVersion(self.key, self.exit_ns, dict(self.mg), dict(self.tor_mg))


class _Ledgered:
    """What both ledgers share: losses by cause, an independent copy and an exact JSON form.

    Every field is a float, a ``dict[str, float]`` (losses by cause) or a ``dict[str,
    ZoneLedger]``; ``to_meta`` writes them in field order, floats as ``float.hex`` (exact).
    ``OPTIONAL`` fields may be missing from older metas (their default then).
    """

    OPTIONAL: ClassVar[frozenset[str]] = frozenset()
    lost_mg: dict[str, float]

    def lose(self, cause: str, mass_mg: float) -> None:
        """Count ``mass_mg`` lost by ``cause``."""
        self.lost_mg[cause] = self.lost_mg.get(cause, 0.0) + mass_mg

    def copy(self) -> Self:
        """An independent copy."""
        return type(self)(*(_copy_value(getattr(self, f.name)) for f in fields(self)))  # type: ignore[arg-type]

    def to_meta(self) -> dict[str, Any]:
        """JSON form, floats exact (``float.hex``)."""
        return {f.name: _value_meta(getattr(self, f.name)) for f in fields(self)}  # type: ignore[arg-type]

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> Self:
        """Inverse of ``to_meta``."""
        values: dict[str, Any] = {}
        for f in fields(cls):  # type: ignore[arg-type]
            if f.name not in meta and f.name in cls.OPTIONAL:
                continue
            raw = meta[f.name]
            if f.name == "zones":
                values[f.name] = {k: ZoneLedger.from_meta(z) for k, z in raw.items()}
            elif isinstance(raw, dict):
                values[f.name] = {k: float.fromhex(v) for k, v in raw.items()}
            else:
                values[f.name] = float.fromhex(raw)
        return cls(**values)


def _copy_value(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: v.copy() if isinstance(v, _Ledgered) else v for k, v in value.items()}
    return value


def _value_meta(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: v.to_meta() if isinstance(v, _Ledgered) else v.hex() for k, v in value.items()}
    return float(value).hex()


@dataclass
class ZoneLedger(_Ledgered):
    """Where the grease of one zone of a rail went, cumulated since the state began (mg).

    A zone (``twin.line_model.Zone``: a lubricator's, or a rail's upstream stretch):
    ``opening + dispensed + carried_in = consumed + on its segments + lost + carried_out``.
    ``dispensed_mg``: wheel doses and rail deposits that landed on its segments;
    ``carried_in_mg``/``carried_out_mg``: what every wheel carried across its two boundaries
    into / out of it, in either direction of travel (``RailPassageOutput.boundary_flux_mg``);
    ``lost_mg`` by cause (off contact, aged, washed; on its segments).
    """

    opening_mg: float = 0.0
    dispensed_mg: float = 0.0
    consumed_mg: float = 0.0
    lost_mg: dict[str, float] = field(default_factory=dict)
    carried_in_mg: float = 0.0
    carried_out_mg: float = 0.0

    def copy(self) -> "ZoneLedger":
        """An independent copy: ``_Ledgered.copy`` spelt out, for speed.

        A track's pre-state (roll-back history) copies every zone of its rails per item.
        """
        return ZoneLedger(
            self.opening_mg, self.dispensed_mg, self.consumed_mg, dict(self.lost_mg),
            self.carried_in_mg, self.carried_out_mg,
        )


@dataclass
class Ledger(_Ledgered):
    """Where the grease of one track went, cumulated since the state began (mg).

    ``opening_mg``: on its rails when the ledger began (0 for clean rails; a migrated format-1
    state opens with its rails); ``dispensed_mg``: entered the track's rails or wheels from
    its lubricators; ``consumed_mg``: consumed by friction on it; ``lost_mg``: left the model
    on it, by cause (``LOST_CARRIED_OFF``, ``LOST_EXPIRED``; other loss terms add causes);
    ``from_wheels_mg``/``to_wheels_mg``: on the wheels of the trains entering the track as
    they left their last passages (before the off-line loss, booked on this track) / on
    their wheels as they leave it (wheel memory on; every wheel of the train, running or not).
    ``zones``: the ledger of every zone of its rails (``Zone.key``); ``wheels_in_mg`` /
    ``wheels_out_mg``: what the running wheels brought onto its rails at their starts / took
    off at their ends (the zones' carried terms at the track's ends).
    """

    OPTIONAL: ClassVar[frozenset[str]] = frozenset({"zones", "wheels_in_mg", "wheels_out_mg"})
    """A format-2 ledger has no zones and no wheel flows (``TwinModel.restore``)."""

    opening_mg: float = 0.0
    dispensed_mg: float = 0.0
    consumed_mg: float = 0.0
    lost_mg: dict[str, float] = field(default_factory=dict)
    from_wheels_mg: float = 0.0
    to_wheels_mg: float = 0.0
    zones: dict[str, ZoneLedger] = field(default_factory=dict)
    wheels_in_mg: float = 0.0
    wheels_out_mg: float = 0.0

    def copy(self) -> "Ledger":
        """An independent copy, its zones' too (``ZoneLedger.copy``)."""
        return Ledger(
            self.opening_mg, self.dispensed_mg, self.consumed_mg, dict(self.lost_mg),
            self.from_wheels_mg, self.to_wheels_mg,
            {key: zone.copy() for key, zone in self.zones.items()},
            self.wheels_in_mg, self.wheels_out_mg,
        )



_FIRST = np.zeros(1, dtype=np.int64)  # reduceat of a whole slice: the one index 0


def region_slices(regions: RailRegions) -> tuple[IntArray, IntArray]:
    """``[lo, hi)`` of the slice ``RailRegions.sums``' ``np.add.reduceat`` sums for each region.

    ``reduceat`` sums ``values[first[k]:first[k + 1]]``, or the one element ``values[first[k]]``
    where the next index is not larger, and ``values[first[-1]:]`` last; an empty region
    (set to 0 there) gets an empty slice.
    """
    first = regions.first
    n = regions.n_segments
    nxt = np.append(first[1:], n)
    hi = np.where(nxt > first, nxt, first + 1)
    hi = np.where(regions.empty, first, np.minimum(hi, n))
    return first.astype(np.int64), hi.astype(np.int64)


def region_sums(regions: RailRegions, values: FloatArray) -> list[float]:
    """``regions.sums(values)`` of one row, as Python floats, without stacking rows.

    ``np.add.reduceat`` of a row gives the bits of that row in a stacked array's
    (tests/twin/test_offline_speedups.py); the stack was a copy of every row per booking.
    """
    if regions.n_segments == 0:
        return [0.0] * len(regions.zones)
    summed = np.add.reduceat(values, regions.first)
    summed[regions.empty] = 0.0
    result: list[float] = summed.tolist()
    return result


def _read_only(array: FloatArray) -> FloatArray:
    """``array``, no longer writeable: shared by every result of its contact.

    The replay's sums key what they know of it by the array (``twin.results``).
    """
    array.flags.writeable = False
    return array


def _any_bit(array: FloatArray) -> bool:
    """``array.view(np.uint64).any()``: whether some element is not +0.0 (the bits).

    The unsigned maximum is a SIMD reduction, some 4x faster than ``any`` on a clean rail
    (all +0.0: most top-of-rail arrays, checked on every event).
    """
    return array.size > 0 and bool(array.view(np.uint64).max())


def _nonzero(array: FloatArray) -> bool:
    """``array.any()`` (some element != 0.0), answered at once where every bit is 0."""
    return _any_bit(array) and bool(array.any())


def wheels_to_meta(wheels: dict[str, list[WheelVersion]]) -> dict[str, Any]:
    """JSON form of the fleet's wheel versions, floats exact."""
    return {
        train: [
            {
                "key": list(v.key), "exit_ns": v.exit_ns,
                "mg": {k: m.hex() for k, m in v.mg.items()},
                "tor_mg": {k: m.hex() for k, m in v.tor_mg.items()},
            }
            for v in versions
        ]
        for train, versions in wheels.items()
    }


def wheels_from_meta(meta: dict[str, Any]) -> dict[str, list[WheelVersion]]:
    """Inverse of ``wheels_to_meta``."""
    return {
        train: [
            WheelVersion(
                (int(v["key"][0]), int(v["key"][1])), int(v["exit_ns"]),
                {k: float.fromhex(m) for k, m in v["mg"].items()},
                {k: float.fromhex(m) for k, m in v.get("tor_mg", {}).items()},
            )
            for v in versions
        ]
        for train, versions in meta.items()
    }


@dataclass
class TwinSnapshot:
    """The full state, exact: float64 rail arrays and the lubricator counters."""

    line_id: str
    geometry_hash: str
    rail_mg: dict[RailKey, FloatArray]
    trains_seen: dict[str, int]
    reservoir_g: dict[str, float]
    track_passages: dict[str, int]
    settings: dict[str, dict[str, object]] = field(default_factory=dict)  # controller, enabled
    wheels: dict[str, list[WheelVersion]] = field(default_factory=dict)  # train id -> versions
    ledgers: dict[str, Ledger] = field(default_factory=dict)  # per track
    passage_order: int = 0
    wheels_forgotten_mg: float = 0.0
    climate: dict[str, TrackClimate] = field(default_factory=dict)  # per track
    tor_mg: dict[RailKey, FloatArray] = field(default_factory=dict)  # top of rail, per rail
    tor_ledgers: dict[str, Ledger] = field(default_factory=dict)  # top of rail, per track
    tor_wheels_forgotten_mg: float = 0.0
    migrated_from: int | None = None  # the format of a migrated snapshot (SNAPSHOT_FORMAT)
    ensemble_normals: FloatArray | None = None  # the members' draws (twin.ensemble); None: off
    members: dict[RailKey, FloatArray] = field(default_factory=dict)  # members x segments, mg
    track_normals: dict[str, FloatArray] = field(default_factory=dict)  # members x 5 per track
    tor_normals: FloatArray | None = None  # the members' top-of-rail draws; None: none (off, < 7)
    tor_members: dict[RailKey, FloatArray] = field(default_factory=dict)  # the rails holding some

    @property
    def passages_applied(self) -> int:
        """Passages applied on every track."""
        return sum(self.track_passages.values())

    def to_bytes(self) -> bytes:
        """Serialise (``.npz`` with a JSON header); floats are stored exactly."""
        meta = {
            "format": SNAPSHOT_FORMAT,
            "line_id": self.line_id,
            "geometry_hash": self.geometry_hash,
            "rails": [list(k) for k in self.rail_mg],
            "trains_seen": self.trains_seen,
            "reservoir_g": {k: v.hex() for k, v in self.reservoir_g.items()},
            "track_passages": self.track_passages,
            "settings": self.settings,
            "wheels": wheels_to_meta(self.wheels),
            "ledgers": {t: ledger.to_meta() for t, ledger in self.ledgers.items()},
            "passage_order": self.passage_order,
            "wheels_forgotten_mg": self.wheels_forgotten_mg.hex(),
            "climate": {t: c.to_json() for t, c in self.climate.items()},
            "tor_ledgers": {t: ledger.to_meta() for t, ledger in self.tor_ledgers.items()},
            "tor_wheels_forgotten_mg": self.tor_wheels_forgotten_mg.hex(),
        }
        buffer = io.BytesIO()
        arrays: dict[str, Any] = {f"rail_{i}": a for i, a in enumerate(self.rail_mg.values())}
        for i, key in enumerate(self.rail_mg):  # in the order of the header's "rails"
            arrays[f"tor_{i}"] = self.tor_mg.get(key, np.zeros_like(self.rail_mg[key]))
        if self.ensemble_normals is not None:
            arrays["ens_normals"] = self.ensemble_normals
            for i, key in enumerate(self.rail_mg):
                arrays[f"ens_{i}"] = self.members[key]
            if self.track_normals:
                meta["ens_tracks"] = list(self.track_normals)
                arrays["ens_track_normals"] = np.stack(list(self.track_normals.values()))
        if self.tor_normals is not None:  # format 7: only the rails where a member holds product
            arrays["ens_tor_normals"] = self.tor_normals
            held = [i for i, key in enumerate(self.rail_mg) if key in self.tor_members]
            meta["ens_tor_rails"] = held
            rail_keys = list(self.rail_mg)
            for i in held:
                arrays[f"ens_tor_{i}"] = self.tor_members[rail_keys[i]]
        np.savez(buffer, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "TwinSnapshot":
        """Inverse of ``to_bytes``."""
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            meta = json.loads(npz["meta"].tobytes().decode())
            version = meta.get("format", 1)
            if version not in (1, 2, 3, 4, 5, 6, SNAPSHOT_FORMAT):
                raise TwinError(
                    f"twin snapshot of format {version!r}, expected format {SNAPSHOT_FORMAT} "
                    "(or 1 to 6, which are migrated): it was written by another version of "
                    "lubtwin"
                )
            rails = {
                (track, rail): np.array(npz[f"rail_{i}"], dtype=np.float64)
                for i, (track, rail) in enumerate(meta["rails"])
            }
            # before format 4 there was no top of rail: it opens clean (SNAPSHOT_FORMAT)
            tor = {
                (track, rail): (
                    np.array(npz[f"tor_{i}"], dtype=np.float64) if version >= 4
                    else np.zeros_like(rails[(track, rail)])
                )
                for i, (track, rail) in enumerate(meta["rails"])
            }
            normals = (
                np.array(npz["ens_normals"], dtype=np.float64) if "ens_normals" in npz.files
                else None
            )
            members = {} if normals is None else {
                (track, rail): np.array(npz[f"ens_{i}"], dtype=np.float64)
                for i, (track, rail) in enumerate(meta["rails"])
            }
            # format 6; before it every track's members ran at the line's draw (restore)
            track_normals = {} if "ens_track_normals" not in npz.files else {
                str(track): np.array(z, dtype=np.float64)
                for track, z in zip(meta["ens_tracks"], npz["ens_track_normals"], strict=True)
            }
            # format 7; before it no member had a top of rail of its own (restore draws it)
            tor_normals = (
                np.array(npz["ens_tor_normals"], dtype=np.float64)
                if "ens_tor_normals" in npz.files else None
            )
            rail_keys = [(str(t), str(r)) for t, r in meta["rails"]]
            tor_members = {} if tor_normals is None else {
                rail_keys[int(i)]: np.array(npz[f"ens_tor_{int(i)}"], dtype=np.float64)
                for i in meta.get("ens_tor_rails", [])
            }
        if version < 4:
            logger.info(
                "twin snapshot of format %s migrated to format %s: the top of rail opens clean "
                "(no product on rails or wheels)", version, SNAPSHOT_FORMAT,
            )
        if version == 1:  # before issue 11: clean wheels, no ledger (SNAPSHOT_FORMAT)
            opening: dict[str, float] = {}
            for (track, _), array in rails.items():
                opening[track] = opening.get(track, 0.0) + float(array.sum())
            meta = {
                **meta, "wheels": {}, "passage_order": 0, "wheels_forgotten_mg": (0.0).hex(),
                "ledgers": {t: Ledger(opening_mg=mg).to_meta() for t, mg in opening.items()},
            }
        return cls(
            line_id=meta["line_id"],
            geometry_hash=meta["geometry_hash"],
            rail_mg=rails,
            trains_seen={k: int(v) for k, v in meta["trains_seen"].items()},
            reservoir_g={k: float.fromhex(v) for k, v in meta["reservoir_g"].items()},
            track_passages={k: int(v) for k, v in meta["track_passages"].items()},
            settings=meta.get("settings", {}),
            wheels=wheels_from_meta(meta["wheels"]),
            ledgers={t: Ledger.from_meta(m) for t, m in meta["ledgers"].items()},
            passage_order=int(meta["passage_order"]),
            wheels_forgotten_mg=float.fromhex(meta["wheels_forgotten_mg"]),
            climate={t: TrackClimate.from_json(c) for t, c in meta.get("climate", {}).items()},
            tor_mg=tor,
            tor_ledgers={t: Ledger.from_meta(m) for t, m in meta.get("tor_ledgers", {}).items()},
            tor_wheels_forgotten_mg=float.fromhex(meta.get("tor_wheels_forgotten_mg", "0x0p+0")),
            migrated_from=None if version == SNAPSHOT_FORMAT else int(version),
            ensemble_normals=normals,
            members=members,
            track_normals=track_normals,
            tor_normals=tor_normals,
            tor_members=tor_members,
        )


@dataclass
class TrackState:
    """The part of the state one track's events change: its rails and its lubricators."""

    track: str
    rail_mg: dict[str, FloatArray]
    trains_seen: dict[str, int]
    reservoir_g: dict[str, float]
    passages: int
    ledger: Ledger = field(default_factory=Ledger)
    climate: TrackClimate = TrackClimate()
    tor_mg: dict[str, FloatArray] = field(default_factory=dict)  # empty: a clean top of rail
    tor_ledger: Ledger = field(default_factory=Ledger)
    members: dict[str, FloatArray] = field(default_factory=dict)
    """Per rail the ensemble members' lubricant (members x segments, mg); empty: no ensemble."""
    member_normals: FloatArray | None = None
    """The track's members' parameter normals (members x 5); None: no ensemble, or the
    line's draw (a pre-state of format 5)."""
    tor_members: dict[str, FloatArray] | None = None
    """Per rail holding product the members' top of rail from segment ``tor_offsets[rail]`` on
    (members x width, mg: the first to the last segment holding product; a rail not in it:
    clean); None: none kept (ensemble or its top of rail off, or before format 7)."""
    tor_offsets: dict[str, int] = field(default_factory=dict)
    """The first segment of each block of ``tor_members``."""


def _tor_blocks(held: dict[str, tuple[int, FloatArray]] | None) -> dict[str, Any]:
    """``TrackState``'s ``tor_members`` and ``tor_offsets`` of ``Ensemble.track_tor``'s blocks."""
    if held is None:
        return {"tor_members": None}
    return {
        "tor_members": {rail: block for rail, (_, block) in held.items()},
        "tor_offsets": {rail: first for rail, (first, _) in held.items()},
    }


def geometry_hash(line: LineModel) -> str:
    """Fingerprint of what a state's arrays mean: tracks, segments, lubricator positions."""
    digest = hashlib.sha256()
    for track, geometry in sorted(line.geometry.items()):
        digest.update(f"{track}:{geometry.n_segments}:{geometry.dx_m!r};".encode())
        digest.update(geometry.curvature_1_m.tobytes())
    for lub in sorted(line.lubricators.values(), key=lambda lub: lub.id):
        digest.update(f"{lub.id}:{lub.track}:{lub.chainage_m!r}:{lub.rails};".encode())
    return digest.hexdigest()[:16]


class TwinModel:
    """Rail lubricant of a line, advanced passage by passage."""

    def __init__(self, line: LineModel, *, transport: RailTransport = transport_rail) -> None:
        """A twin of ``line`` with clean rails; ``transport`` is its rail kernel.

        A benchmark passes a timed ``transport_rail``; everyone else keeps the default.
        """
        self.line = line
        self._transport = transport
        self.record_wheels = True
        """Whether each passage's result records the first and last flange wheels' mu and
        load along the rail (``RailResult.records_mu``, seed 000 Figures 4-7: the
        simulator's). Off, they are empty and the kernel writes no records: the state is
        the same to the bit (a recorded wheel takes the same steps; it only writes them
        down), and the handler, which publishes none of them, turns them off."""
        self._rail_mg: dict[RailKey, FloatArray] = {
            key: np.zeros(line.geometry[key[0]].n_segments) for key in line.rails
        }
        self.trains_seen: dict[str, int] = {lub: 0 for lub in line.lubricators}
        self.reservoir_g: dict[str, float] = {
            lub.id: 1000.0 * (
                lub.reservoir.capacity_kg if lub.reservoir.initial_kg is None
                else lub.reservoir.initial_kg
            )
            for lub in line.lubricators.values()
        }
        self.settings: dict[str, Lubricator] = dict(line.lubricators)
        self.track_passages: dict[str, int] = {track: 0 for track in line.geometry}
        self._hash = geometry_hash(line)
        # dry fields per cached RailContact, dropped when the contact dies (evicted from
        # the line's contact cache): a strong reference here would defeat its cap
        self._dry: IdCache[RailContact, tuple[FloatArray, FloatArray]] = IdCache()
        self._kernel_params = KernelParameters.from_params(
            line.params.transport, line.dx_m, line.params.weather.wet_mu_dry
        )
        self.climate: dict[str, TrackClimate] = {track: TrackClimate() for track in line.geometry}
        self.wheels: dict[str, list[WheelVersion]] = {}  # train id -> versions, by key
        self.ledgers: dict[str, Ledger] = {
            track: Ledger(zones={
                zone.key: ZoneLedger()
                for (t, _), regions in line.regions.items() if t == track
                for zone in regions.zones
            })
            for track in line.geometry
        }
        # the top of rail (issue 12): product per segment on every rail, its ledgers per track
        self._tor_mg: dict[RailKey, FloatArray] = {
            key: np.zeros(line.geometry[key[0]].n_segments) for key in line.rails
        }
        self.tor_ledgers: dict[str, Ledger] = {
            track: Ledger(zones={
                zone.key: ZoneLedger()
                for (t, _), regions in line.tor_regions.items() if t == track
                for zone in regions.zones
            })
            for track in line.geometry
        }
        self._tor_law = tor_law(line.params.top_of_rail)
        self._tread_params = TreadKernelParameters.from_params(line.params.top_of_rail, line.dx_m)
        self._tread_names: dict[tuple[str, str, str], dict[str, list[str]]] = {}
        self.passage_order = 0  # arrival order of passages applied without a key
        self.wheels_forgotten_mg = 0.0  # on the wheels of trains forgotten (booked as expired)
        self.tor_wheels_forgotten_mg = 0.0  # the same on their treads (top of rail)
        self._forget_checked_ns = -(2**63)  # no train's newest exit is before this (ns)
        self._names: dict[tuple[str, str, str], dict[str, list[str]]] = {}
        self._spreads: dict[tuple[str, float], tuple[int, int, FloatArray, float]] = {}
        # per rail: each region's np.add.reduceat slice (``region_slices``), found once
        self._region_slices: dict[tuple[str, str], tuple[IntArray, IntArray]] = {}
        # per RailRegions (by id, the object kept to check): its zone keys and edges as lists
        self._zone_index: dict[int, tuple[RailRegions, list[str], list[int], list[int]]] = {}
        self._track_lubricators: dict[str, list[str]] = {}  # lubricator ids per track
        self._clean: dict[int, FloatArray] = {}  # read-only zeros per length (_copy_or_clean)
        # the assimilation ensemble (twin.ensemble): members of the gauge face, or None
        self.ensemble: Ensemble | None = None
        if line.params.ensemble.members > 0:
            # seeded by the line's geometry, not its id: a day replayed under another name
            # (--as-line) draws the same members (twin.ensemble)
            self.ensemble = Ensemble(
                self._hash, {key: a.shape[0] for key, a in self._rail_mg.items()}, line.params,
                line.dx_m,
            )

    # ----- reading -----------------------------------------------------------------------
    @property
    def passages_applied(self) -> int:
        """Passages applied on every track."""
        return sum(self.track_passages.values())

    def rail_mg(self, track: str, rail: str) -> FloatArray:
        """Lubricant on a rail per segment (mg), read-only view."""
        view = self._rail_mg[(track, rail)].view()
        view.flags.writeable = False
        return view

    @property
    def tor_mg(self) -> dict[RailKey, FloatArray]:
        """Top-of-rail product per segment of every rail (mg, track order), read-only views."""
        views = {}
        for key, array in self._tor_mg.items():
            views[key] = view = array.view()
            view.flags.writeable = False
        return views

    def adhesion_field(self, track: str, rail: str) -> FloatArray:
        """Published adhesion field: top-of-rail mu per segment (-, track order).

        The top-of-rail law (``twin.friction.tor_mu``) on the rail's own product per metre
        (mg/m: ``tor_mg / dx``), what a clean tread meets; the dry top-of-rail mu where there is
        none (``TopOfRailParameters``).
        """
        return tor_mu_field(self._tor_mg[(track, rail)] * self._kernel_params.per_m, self._tor_law)

    def kernel_params(self, track: str) -> KernelParameters:
        """The gauge face's kernel parameters on ``track``.

        The line's; with the ensemble's parameter update, their correction on that track
        (``Ensemble.deterministic_kernel``).
        """
        if self.ensemble is None:
            return self._kernel_params
        return self.ensemble.deterministic_kernel(track, self._kernel_params)

    def mu_field(self, track: str, rail: str) -> FloatArray:
        """Published friction field: mu of the rail's own lubricant, what a clean flange meets.

        The law takes lubricant per metre (mg/m; docs/transport.md): a segment's ``rail_mg``
        times ``1 m / dx``, the kernel's own product (``rail_mg`` itself at dx = 1 m).
        """
        kernel = self.kernel_params(track)
        per_m = self._rail_mg[(track, rail)] * kernel.per_m
        mu = friction_mu(per_m, kernel.friction)
        wet = self.wet(track)
        if wet is not None:  # where it rains, the wet law (docs/model.md)
            mu[wet] = friction_mu(per_m[wet], kernel.friction_wet)
        return mu

    def mu_at(self, track: str, rail: str, segments: npt.NDArray[np.intp] | slice) -> FloatArray:
        """``mu_field(track, rail)[segments]``, bit for bit, computing only those segments.

        The law is applied segment by segment, so the field of some segments is those
        segments of the field (``tests/twin/test_offline_shortcuts.py``).
        """
        per_m = self._rail_mg[(track, rail)][segments] * self._kernel_params.per_m
        mu = friction_mu(per_m, self._kernel_params.friction)
        wet = self.wet(track)
        if wet is not None:
            here = wet[segments]
            mu[here] = friction_mu(per_m[here], self._kernel_params.friction_wet)
        return mu

    def count_below(
        self, track: str, rail: str, first: npt.NDArray[np.int64], end: npt.NDArray[np.int64],
        mu_threshold: float,
    ) -> npt.NDArray[np.int64]:
        """Per span ``[first[k], end[k])``: the segments with ``mu_field`` below a threshold.

        Counted segment by segment on the rail's lubricant (``twin.friction.count_below``),
        the field's own products and law, without making the field.
        """
        kernel = self._kernel_params
        return count_below(self._rail_mg[(track, rail)], kernel.per_m, kernel.friction,
                           self.wet(track), kernel.friction_wet, first, end, mu_threshold)

    def wet(self, track: str) -> npt.NDArray[np.bool_] | None:
        """Where rain is in force on ``track`` (segments, track order).

        None: nowhere, or rain moves no friction value (``wet_mu_dry`` unset).
        """
        climate = self.climate[track]
        if not climate.spans or self.line.params.weather.wet_mu_dry is None:
            return None
        wet = climate.rain_mm_h(self.line.geometry[track].n_segments) > 0.0
        return wet if wet.any() else None

    def total_on_rails_mg(self) -> float:
        """Lubricant on every rail of the line (mg): the gauge faces (flange grease)."""
        return float(sum(a.sum() for a in self._rail_mg.values()))

    def total_tor_mg(self) -> float:
        """Top-of-rail product on every rail of the line (mg)."""
        return float(sum(a.sum() for a in self._tor_mg.values()))

    def wheel_decay(self, off_line_ns: int) -> float:
        """Share of wheel lubricant left after ``off_line_ns`` off the line (-).

        ``exp(-t / tau)``, tau ``WheelParameters.off_line_time_constant_h``; 1 for t <= 0.
        """
        tau_ns = self.line.params.wheels.off_line_time_constant_h * 3600.0 * NS
        return math.exp(-max(0, off_line_ns) / tau_ns)

    def wheels_before(self, train_id: str, key: ItemKey) -> WheelVersion | None:
        """The train's newest wheel version ordered before ``key`` (None: clean wheels)."""
        versions = self.wheels.get(train_id, [])
        position = bisect.bisect_left([v.key for v in versions], key)
        return versions[position - 1] if position else None

    def on_wheels_mg(
        self, at_ns: int | None = None, *, top_of_rail: bool = False
    ) -> tuple[float, float]:
        """(on the fleet's wheels, lost from them off the line so far) at ``at_ns`` (mg).

        Every train's newest version decayed to ``at_ns`` (default: as it left the line);
        the second figure is what the decay took since and is not yet in the ledgers. The
        flanges' grease, or with ``top_of_rail`` the treads' product.
        """
        on = pending = 0.0
        for versions in self.wheels.values():
            newest = versions[-1]
            share = 1.0 if at_ns is None else self.wheel_decay(at_ns - newest.exit_ns)
            for mass in (newest.tor_mg if top_of_rail else newest.mg).values():
                kept = mass * share
                on += kept
                pending += mass - kept
        return on, pending

    def wheel_forget_after_ns(self) -> int:
        """How long off the line a train's wheels are remembered: ``FORGET_AFTER_TAU`` tau (ns)."""
        return int(FORGET_AFTER_TAU * self.line.params.wheels.off_line_time_constant_h * 3600 * NS)

    def forget_trains_before(self, exit_before_ns: int) -> None:
        """Forget trains whose newest passage left before ``exit_before_ns``.

        Their wheel lubricant (decay leaves ``exp(-FORGET_AFTER_TAU)`` of it) is booked as
        expired.
        """
        if exit_before_ns <= self._forget_checked_ns:
            return
        gone = [t for t, versions in self.wheels.items() if versions[-1].exit_ns < exit_before_ns]
        self._forget_checked_ns = min(
            (versions[-1].exit_ns for t, versions in self.wheels.items() if t not in gone),
            default=exit_before_ns,
        )
        for train in gone:
            newest = self.wheels.pop(train)[-1]
            self.wheels_forgotten_mg += sum(newest.mg.values())
            self.tor_wheels_forgotten_mg += sum(newest.tor_mg.values())

    def lost_mg(self) -> dict[str, float]:
        """Lubricant that left the model, by cause, over every track (mg)."""
        lost: dict[str, float] = {}
        for ledger in self.ledgers.values():
            for cause, mass in ledger.lost_mg.items():
                lost[cause] = lost.get(cause, 0.0) + mass
        if self.wheels_forgotten_mg:
            lost[LOST_EXPIRED] = lost.get(LOST_EXPIRED, 0.0) + self.wheels_forgotten_mg
        return lost

    def losses_mg(self, tracks: Iterable[str] | None = None) -> dict[str, float]:
        """Lubricant lost so far per cause (mg), over ``tracks`` (default every track).

        ``twin.climate.LOSS_CAUSES`` always, then every other cause of the ledgers (over every
        track: with the wheels of forgotten trains).
        """
        if tracks is None:
            lost = self.lost_mg()
        else:
            lost = {}
            for track in tracks:
                for cause, mass in self.ledgers[track].lost_mg.items():
                    lost[cause] = lost.get(cause, 0.0) + mass
        return {**dict.fromkeys(LOSS_CAUSES, 0.0), **lost}

    def forget_wheels_before(self, key: ItemKey) -> None:
        """Drop wheel versions ordered before ``key`` that a newer one of their train replaces."""
        for versions in self.wheels.values():
            if len(versions) < 3 or versions[1].key >= key:
                continue  # nothing a newer version before ``key`` replaces
            cut = bisect.bisect_left([v.key for v in versions], key)
            del versions[: cut - 1]

    # ----- snapshots ---------------------------------------------------------------------
    def snapshot(self) -> TwinSnapshot:
        """A deep copy of the full state."""
        return TwinSnapshot(
            line_id=self.line.id,
            geometry_hash=self._hash,
            rail_mg={k: a.copy() for k, a in self._rail_mg.items()},
            trains_seen=dict(self.trains_seen),
            reservoir_g=dict(self.reservoir_g),
            track_passages=dict(self.track_passages),
            settings={
                lub_id: lub.model_dump(mode="json", include={"controller", "enabled"})
                for lub_id, lub in self.settings.items()
            },
            wheels={
                train: [v.copy() for v in versions] for train, versions in self.wheels.items()
            },
            ledgers={t: ledger.copy() for t, ledger in self.ledgers.items()},
            passage_order=self.passage_order,
            wheels_forgotten_mg=self.wheels_forgotten_mg,
            climate=dict(self.climate),
            tor_mg={k: a.copy() for k, a in self._tor_mg.items()},
            tor_ledgers={t: ledger.copy() for t, ledger in self.tor_ledgers.items()},
            tor_wheels_forgotten_mg=self.tor_wheels_forgotten_mg,
            ensemble_normals=None if self.ensemble is None else self.ensemble.normals.copy(),
            members={} if self.ensemble is None else {
                k: a.copy() for k, a in self.ensemble.rail_mg.items()
            },
            track_normals={} if self.ensemble is None else {
                t: z.copy() for t, z in self.ensemble.track_normals.items()
            },
            tor_normals=(
                None if self.ensemble is None or self.ensemble.tor is None
                else self.ensemble.tor.normals.copy()
            ),
            tor_members={} if self.ensemble is None else {
                key: a.copy() for key, a in self.ensemble.tor_mg.items() if a.any()
            },
        )

    @classmethod
    def restore(cls, line: LineModel, snapshot: TwinSnapshot) -> "TwinModel":
        """A model holding exactly ``snapshot``; refuses a snapshot of another geometry."""
        model = cls(line)
        # the line id may differ (a day replayed under --as-line); the geometry may not
        if snapshot.geometry_hash != model._hash:
            raise TwinError(
                f"snapshot of line {snapshot.line_id!r} (geometry {snapshot.geometry_hash}) does "
                f"not fit line {line.id!r} (geometry {model._hash}): tracks, segments or "
                "lubricators differ"
            )
        for key, array in snapshot.rail_mg.items():
            model._rail_mg[key] = array.copy()
        model.trains_seen = dict(snapshot.trains_seen)
        model.reservoir_g = dict(snapshot.reservoir_g)
        model.track_passages = dict(snapshot.track_passages)
        model.wheels = {
            train: [v.copy() for v in versions] for train, versions in snapshot.wheels.items()
        }
        for key, array in snapshot.tor_mg.items():
            model._tor_mg[key] = array.copy()
        model.tor_ledgers.update({t: ledger.copy() for t, ledger in snapshot.tor_ledgers.items()})
        for track, ledger in model.tor_ledgers.items():
            model._open_zones(track, ledger, {r: model._tor_mg[(track, r)] for r in RAILS}, tor=True)
        model.tor_wheels_forgotten_mg = snapshot.tor_wheels_forgotten_mg
        model.ledgers.update({t: ledger.copy() for t, ledger in snapshot.ledgers.items()})
        for track, ledger in model.ledgers.items():
            model._open_zones(track, ledger, {r: model._rail_mg[(track, r)] for r in RAILS})
        model.passage_order = snapshot.passage_order
        model.wheels_forgotten_mg = snapshot.wheels_forgotten_mg
        model.climate.update(snapshot.climate)
        for lub_id, changes in snapshot.settings.items():
            model.settings[lub_id] = model.settings[lub_id].model_validate(
                {**model.settings[lub_id].model_dump(), **changes}
            )
        model._restore_members(snapshot)
        return model

    def _restore_members(self, snapshot: TwinSnapshot) -> None:
        """The snapshot's ensemble where it is the one this line runs, else drawn around.

        The line's ``EnsembleParameters`` decide whether there is one and its size: members
        of the same draws (same normals) are taken exactly; otherwise (no members in the
        snapshot, or other draws) they are drawn around its rails (``SNAPSHOT_FORMAT``).
        """
        if self.ensemble is None:
            return
        normals = snapshot.ensemble_normals
        if normals is not None and normals.shape == self.ensemble.normals.shape and np.array_equal(
            normals, self.ensemble.normals
        ):
            for key, array in snapshot.members.items():
                self.ensemble.rail_mg[key][:] = array
            for track in self.ensemble.track_normals:  # format 5: the line's draw
                self.ensemble.restore_normals(track, snapshot.track_normals.get(track))
            self._restore_tor_members(snapshot)
            return
        logger.info(
            "twin snapshot without this line's ensemble (%s members): members drawn around "
            "its rails", self.ensemble.size,
        )
        self.ensemble.draw_around({k: a for k, a in self._rail_mg.items()})
        self.ensemble.draw_tor_around(dict(self._tor_mg))

    def _restore_tor_members(self, snapshot: TwinSnapshot) -> None:
        """The members' top of rail of ``snapshot`` where it holds this draw, else drawn around."""
        assert self.ensemble is not None
        tor = self.ensemble.tor
        if tor is None:
            return
        normals = snapshot.tor_normals
        if normals is not None and normals.shape == tor.normals.shape and np.array_equal(
            normals, tor.normals
        ):
            for track in self.line.geometry:
                self.ensemble.restore_tor(track, RAILS, {
                    rail: (0, snapshot.tor_members[(track, rail)]) for rail in RAILS
                    if (track, rail) in snapshot.tor_members
                }, {})
            return
        logger.info("twin snapshot without its members' top of rail: drawn around the twin's")
        self.ensemble.draw_tor_around(dict(self._tor_mg))

    def track_state(self, track: str) -> "TrackState":
        """A copy of everything a passage on ``track`` can change (for roll-back).

        A clean top of rail is one shared read-only array of zeros (``_copy_or_clean``): replace
        a rail's array in the returned state rather than write into it.
        """
        lubs = self._track_lubricators.get(track)
        if lubs is None:
            lubs = self._track_lubricators[track] = [
                lub for lub, s in self.settings.items() if s.track == track
            ]
        return TrackState(
            track=track,
            rail_mg={rail: self._rail_mg[(track, rail)].copy() for rail in RAILS},
            trains_seen={lub: self.trains_seen[lub] for lub in lubs},
            reservoir_g={lub: self.reservoir_g[lub] for lub in lubs},
            passages=self.track_passages[track],
            ledger=self.ledgers[track].copy(),
            climate=self.climate[track],
            tor_mg={rail: self._copy_or_clean(self._tor_mg[(track, rail)]) for rail in RAILS},
            tor_ledger=self.tor_ledgers[track].copy(),
            members={} if self.ensemble is None else self.ensemble.track_members(track, RAILS),
            member_normals=(
                None if self.ensemble is None else self.ensemble.track_normals[track].copy()
            ),
            **_tor_blocks(None if self.ensemble is None else self.ensemble.track_tor(track, RAILS)),
        )

    def _copy_or_clean(self, array: FloatArray) -> FloatArray:
        """A copy of ``array``, or a shared read-only one of zeros where every bit is 0.

        A clean top of rail (most lines have no top-of-rail unit) is all +0.0: its pre-states
        share one array of the same bytes instead of copying the track each item.
        """
        if _any_bit(array):
            return array.copy()
        zeros = self._clean.get(array.shape[0])
        if zeros is None:
            zeros = self._clean[array.shape[0]] = np.zeros(array.shape[0])
            zeros.flags.writeable = False
        return zeros

    def restore_track_state(self, state: "TrackState") -> None:
        """Put a track back to ``state`` (other tracks untouched)."""
        for rail, array in state.rail_mg.items():
            self._rail_mg[(state.track, rail)][:] = array
        self.trains_seen.update(state.trains_seen)
        self.reservoir_g.update(state.reservoir_g)
        self.track_passages[state.track] = state.passages
        self.ledgers[state.track] = state.ledger.copy()
        self._open_zones(state.track, self.ledgers[state.track], state.rail_mg)
        self.climate[state.track] = state.climate
        for rail in RAILS:  # a pre-state of an older format: a clean top of rail
            tor = state.tor_mg.get(rail)
            self._tor_mg[(state.track, rail)][:] = 0.0 if tor is None else tor
        self.tor_ledgers[state.track] = state.tor_ledger.copy()
        self._open_zones(
            state.track, self.tor_ledgers[state.track],
            {r: self._tor_mg[(state.track, r)] for r in RAILS}, tor=True,
        )
        if self.ensemble is not None:
            if all(
                a.shape == self.ensemble.rail_mg[(state.track, r)].shape
                for r, a in state.members.items()
            ) and len(state.members) == len(RAILS):
                self.ensemble.restore_track(state.track, state.members, state.member_normals)
            else:  # a pre-state without (these) members: drawn around its rails
                self.ensemble.draw_around({(state.track, r): state.rail_mg[r] for r in RAILS})
                self.ensemble.restore_normals(state.track, state.member_normals)
            self.ensemble.restore_tor(
                state.track, RAILS, None if state.tor_members is None else {
                    rail: (state.tor_offsets.get(rail, 0), block)
                    for rail, block in state.tor_members.items()
                },
                {r: self._tor_mg[(state.track, r)] for r in RAILS},
            )

    def _open_zones(
        self, track: str, ledger: Ledger, rail_mg: dict[str, FloatArray], *, tor: bool = False
    ) -> None:
        """Give a ledger of an older state (no zones: format 1 or 2) its zone ledgers.

        Each opens with what lies on its segments of ``rail_mg`` (``SNAPSHOT_FORMAT``);
        ``tor``: a top-of-rail ledger (``LineModel.tor_regions``; before format 4: clean).
        """
        if ledger.zones:
            return
        for rail in RAILS:
            regions = (self.line.tor_regions if tor else self.line.regions)[(track, rail)]
            on_rail = regions.sums(rail_mg[rail]).tolist()
            for zone, mg in zip(regions.zones, on_rail, strict=True):
                ledger.zones[zone.key] = ZoneLedger(opening_mg=mg)

    # ----- applying events ---------------------------------------------------------------
    def prime_train_counts(self) -> None:
        """Set every lubricator's train count so that the next train is one it fires for.

        A counting controller fires every N-th train; primed, it fires for the first one
        (seed 000's scenarios lubricate passage 1).
        """
        for lub_id, lub in self.settings.items():
            self.trains_seen[lub_id] = lub.controller.every_n_trains - 1

    def passage_contact(self, passage: Passage) -> PassageContact:
        """Contact conditions of a passage (validated), with its measured speed applied."""
        if passage.track not in self.line.geometry:
            raise TwinError(
                f"passage {passage.event_id}: unknown track {passage.track!r}, expected one of "
                f"{sorted(self.line.geometry)}"
            )
        try:
            self.line.config.consist(passage.consist)
        except KeyError:
            known = sorted(c.id for c in self.line.config.consists)
            raise TwinError(
                f"passage {passage.event_id}: unknown consist {passage.consist!r}, expected one "
                f"of {known}"
            ) from None
        if passage.direction not in ("forward", "reverse"):
            raise TwinError(
                f"passage {passage.event_id}: direction {passage.direction!r} must be "
                "'forward' or 'reverse'"
            )
        nominal = self.line.contact(passage.track, passage.direction, passage.consist)
        if passage.mean_speed_m_s is None:
            return nominal
        scale = passage.mean_speed_m_s / nominal.speed.mean_speed_m_s
        if not (np.isfinite(scale) and 0.05 <= scale <= 3.0):
            raise TwinError(
                f"passage {passage.event_id}: measured mean speed {passage.mean_speed_m_s} m/s is "
                f"not within 0.05..3 times the profile's {nominal.speed.mean_speed_m_s:.2f} m/s"
            )
        return self.line.contact(passage.track, passage.direction, passage.consist, scale)

    def deposit(self, dispense: Dispense) -> dict[str, FloatArray]:
        """Put a dispense on the rail at its applicator now (a shot with no train, or late)."""
        lubricator, per_rail = self._split(dispense)
        self.settle(lubricator.track, dispense.time_ns)
        added = {}
        if lubricator.kind == "top_of_rail":
            for rail, mass_mg in per_rail.items():
                added[rail] = self._tor_profile(lubricator, mass_mg)
                self._tor_mg[(lubricator.track, rail)] += added[rail]
                if self.ensemble is not None:
                    self.ensemble.tor_deposit(lubricator.track, rail, added[rail])
                self.tor_ledgers[lubricator.track].dispensed_mg += mass_mg
                self._book_zones(lubricator.track, rail, dispensed=added[rail], tor=True)
            self._draw_reservoir(dispense)
            return added
        for rail, mass_mg in per_rail.items():
            added[rail] = self._deposit_profile(lubricator.id, mass_mg)
            self._rail_mg[(lubricator.track, rail)] += added[rail]
            if self.ensemble is not None:
                self.ensemble.deposit(lubricator.track, rail, added[rail])
            self.ledgers[lubricator.track].dispensed_mg += mass_mg
            first, end = self._spread_shape(lubricator, lubricator.applicator_length_m)[:2]
            self._book_dispensed(lubricator.track, rail, added[rail], first, end)
        self._draw_reservoir(dispense)
        return added

    def apply_passage(
        self, passage: Passage, dispenses: list[Dispense], key: ItemKey | None = None
    ) -> PassageResult:
        """Apply a passage with the dispenses fired during it (SPEC §1 steps 0-4, §5).

        With wheel memory on (``WheelParameters.memory``) the train's wheels start with what
        its newest passage ordered before ``key`` left them, decayed over the time off the
        line, and the passage leaves its own version at ``key`` (replacing one a roll-back
        re-applies). ``key`` (event time ns, order) defaults to the passage's exit time and
        the model's own arrival count: in-order application.
        """
        contact = self.passage_contact(passage)
        for dispense in dispenses:
            lub = self._lubricator(dispense)
            if lub.track != passage.track:
                raise TwinError(
                    f"dispense {dispense.event_id}: lubricator {lub.id} is on track {lub.track}, "
                    f"not on the passage's track {passage.track}"
                )
            self._split(dispense)  # refuse a bad shot before anything changes
        if key is None:
            self.passage_order += 1
            key = (passage.exit_time_ns, self.passage_order)
        n_seg = self.line.geometry[passage.track].n_segments
        per_rail = self._settle_rails(passage.track, passage.exit_time_ns)
        lost = {cause: sum(per_rail[rail][cause] for rail in RAILS) for cause in ("aged", "washed")}
        ledger = self.ledgers[passage.track]
        memory = self.line.params.wheels.memory
        carried, tor_carried = self._wheels_in(passage, key) if memory else ({}, {})
        names = self._wheel_names(passage, contact) if memory else {}
        results = {}
        for rail in RAILS:
            rail_contact = contact.rails[rail]
            deposit, doses, dosed_by = self._doses_on_rail(passage, dispenses, rail, rail_contact)
            wheel_in = (
                np.array([carried.get(name, 0.0) for name in names[rail]]) if memory else None
            )
            results[rail] = self._advance(
                passage, contact, rail, rail_contact, deposit, doses, n_seg, wheel_in
            )
            result = results[rail]
            result.dosed_by = dosed_by
            result.aged_mg = per_rail[rail]["aged"]
            result.washed_mg = per_rail[rail]["washed"]
            if result.off_contact_lost_mg:
                ledger.lose("off_contact", result.off_contact_lost_mg)
            ledger.dispensed_mg += sum(dosed_by.values())
            ledger.consumed_mg += float(result.consumed_mg.sum())
            ledger.wheels_in_mg += result.wheel_in_mg
            ledger.wheels_out_mg += result.wheel_exit_mg
            dispensed = deposit.copy()
            for segment, per_wheel in doses.items():
                dispensed[segment] += float(per_wheel.sum())
            self._book_zones(
                passage.track, rail, dispensed=dispensed, consumed=result.consumed_mg,
                lost={"off_contact": result.off_contact_lost_by_segment},
                flux=result.edge_flux_mg, reverse=contact.reverse,
            )
            if memory:
                assert result.wheel_exit is not None
                for name, mass in zip(names[rail], result.wheel_exit, strict=True):
                    carried[name] = float(mass)
            else:
                ledger.lose(LOST_CARRIED_OFF, result.wheel_exit_mg)
        tor_results = self._advance_tor(passage, contact, dispenses, tor_carried, memory)
        if memory:
            tor_out = tor_carried if tor_results is None else tor_results.wheels_out
            self._store_wheels(passage, key, carried, tor_out)
            ledger.to_wheels_mg += sum(carried.values())
            self.tor_ledgers[passage.track].to_wheels_mg += sum(tor_out.values())
        for dispense in dispenses:
            self._draw_reservoir(dispense)
        for lub in self.line.lubricators.values():
            if lub.track == passage.track:
                self.trains_seen[lub.id] += 1
        self.track_passages[passage.track] += 1
        lost["off_contact"] = sum(r.off_contact_lost_mg for r in results.values())
        return PassageResult(passage, results, lost, tor_results)

    def shift_rail(
        self, track: str, rail: str, first: int, increment_mg: FloatArray, cause: str
    ) -> float:
        """Add ``increment_mg`` to a rail's segments from ``first`` on, clipped at 0 mg.

        An analysis's correction (``twin.assimilation``): what it removes is booked as lost
        by ``cause`` in the track's ledger and its zones' (what it adds, negative), so the
        mass balance holds. Returns the mg added (negative: removed).
        """
        return self._shift(track, rail, first, increment_mg, cause, tor=False)

    def shift_tor(
        self, track: str, rail: str, first: int, increment_mg: FloatArray, cause: str
    ) -> float:
        """``shift_rail`` on the top of rail: its ledger and zones book what it removes."""
        return self._shift(track, rail, first, increment_mg, cause, tor=True)

    def _shift(
        self, track: str, rail: str, first: int, increment_mg: FloatArray, cause: str, *,
        tor: bool,
    ) -> float:
        """``shift_rail`` / ``shift_tor``: the interface's state, ledger and zones."""
        state = (self._tor_mg if tor else self._rail_mg)[(track, rail)]
        end = first + increment_mg.shape[0]
        before = state[first:end].copy()
        state[first:end] = np.maximum(before + increment_mg, 0.0)
        removed = np.zeros_like(state)
        removed[first:end] = before - state[first:end]
        total = float(removed.sum())
        if total:
            (self.tor_ledgers if tor else self.ledgers)[track].lose(cause, total)
        self._book_zones(track, rail, lost={cause: removed}, tor=tor)
        return -total

    def apply_weather(self, track: str, weather: Weather) -> dict[str, float]:
        """Put ``weather`` in force on ``track`` at its time (its range there, or all of it).

        The rails are settled to that time first, under the weather before it; returns the
        mg lost meanwhile per cause.
        """
        if weather.track is not None and weather.track != track:
            raise TwinError(f"weather {weather.event_id} is for track {weather.track}, not {track}")
        lost = self.settle(track, weather.time_ns)
        geometry = self.line.geometry[track]
        first, end = weather_segments(weather, geometry.n_segments, geometry.dx_m)
        self.climate[track] = self.climate[track].with_weather(weather, first, end)
        return lost

    def settle(self, track: str, time_ns: int) -> dict[str, float]:
        """Age and wash ``track``'s rails up to ``time_ns`` (``twin.climate.settle``).

        Returns the mg lost per cause (also booked in the track's ledger).
        """
        per_rail = self._settle_rails(track, time_ns)
        return {cause: sum(lost[cause] for lost in per_rail.values()) for cause in ("aged", "washed")}

    def _settle_rails(self, track: str, time_ns: int) -> dict[str, dict[str, float]]:
        rails = [self._rail_mg[(track, rail)] for rail in RAILS]
        tor = [self._tor_mg[(track, rail)] for rail in RAILS]
        if self.ensemble is not None:  # the members age and wash as the twin, same climate
            self.ensemble.settle(track, RAILS, self.climate[track], time_ns)
        # the top of rail ages and washes off as the gauge face does (an assumption: no
        # friction modifier's own figure), and only where there is some (a dry line: nothing)
        with_tor = any(_nonzero(a) for a in tor)
        self.climate[track], aged_seg, washed_seg = settle_segments(
            rails + tor if with_tor else rails, self.climate[track], time_ns, self.line.params
        )
        if with_tor:
            for rail, a, w in zip(RAILS, aged_seg[2:], washed_seg[2:], strict=True):
                if a is not None or w is not None:
                    self._book_zones(track, rail, lost={"aged": a, "washed": w}, tor=True)
                if a is not None and a.any():
                    self.tor_ledgers[track].lose("aged", float(a.sum()))
                if w is not None and w.any():
                    self.tor_ledgers[track].lose("washed", float(w.sum()))
            aged_seg, washed_seg = aged_seg[:2], washed_seg[:2]
        aged = [0.0 if a is None else float(a.sum()) for a in aged_seg]
        washed = [0.0 if w is None else float(w.sum()) for w in washed_seg]
        for rail, a, w in zip(RAILS, aged_seg, washed_seg, strict=True):
            if a is not None or w is not None:
                self._book_zones(track, rail, lost={"aged": a, "washed": w})
        if sum(aged):
            self.ledgers[track].lose("aged", sum(aged))
        if sum(washed):
            self.ledgers[track].lose("washed", sum(washed))
        return {rail: {"aged": a, "washed": w} for rail, a, w in zip(RAILS, aged, washed, strict=True)}

    # ----- internals ---------------------------------------------------------------------
    def _wheel_names(self, passage: Passage, contact: PassageContact) -> dict[str, list[str]]:
        """Per rail, the physical wheel of every kernel row (``twin.wheels.physical_wheel``)."""
        cache_key = (passage.track, passage.direction, passage.consist)
        names = self._names.get(cache_key)
        if names is None:
            names = self._names[cache_key] = self._name_wheels(passage, contact)
        return names

    def _name_wheels(self, passage: Passage, contact: PassageContact) -> dict[str, list[str]]:
        consist = self.line.config.consist(passage.consist)
        track_reversed = self.line.config.track(passage.track).reverse_of is not None
        return {
            rail: [
                physical_wheel(
                    consist, ws, rail, track_reversed=track_reversed,
                    travel_reverse=contact.reverse,
                )
                for ws in contact.wheelsets
            ]
            for rail in RAILS
        }

    def _wheels_in(
        self, passage: Passage, key: ItemKey
    ) -> tuple[dict[str, float], dict[str, float]]:
        """Every wheel of the train as it enters, flanges and treads: its last version decayed.

        The same expiry for both loads (``wheel_decay``), each booked in its interface's ledger.
        """
        before = self.wheels_before(passage.train_id, key)
        if before is None:
            return {}, {}
        share = self.wheel_decay(passage.entry_time_ns - before.exit_ns)
        loads: list[dict[str, float]] = []
        for ledger, mg in ((self.ledgers[passage.track], before.mg),
                           (self.tor_ledgers[passage.track], before.tor_mg)):
            if not mg and ledger is self.tor_ledgers[passage.track]:
                loads.append({})
                continue
            ledger.from_wheels_mg += sum(mg.values())
            carried = {name: mass * share for name, mass in mg.items()}
            lost = sum(mg.values()) - sum(carried.values())
            if lost:
                ledger.lose(LOST_EXPIRED, lost)
            loads.append(carried)
        return loads[0], loads[1]

    def _store_wheels(
        self, passage: Passage, key: ItemKey, carried: dict[str, float],
        tor_carried: dict[str, float] | None = None,
    ) -> None:
        versions = self.wheels.setdefault(passage.train_id, [])
        keys = [v.key for v in versions]
        position = bisect.bisect_left(keys, key)
        version = WheelVersion(key, passage.exit_time_ns, carried, dict(tor_carried or {}))
        # keep the hint a lower bound of every train's newest exit (forget_trains_before)
        self._forget_checked_ns = min(self._forget_checked_ns, passage.exit_time_ns)
        if position < len(versions) and versions[position].key == key:
            versions[position] = version  # a roll-back re-applies the passage
        else:
            versions.insert(position, version)

    def _lubricator(self, dispense: Dispense):  # type: ignore[no-untyped-def]
        lub = self.line.lubricators.get(dispense.lubricator)
        if lub is None:
            raise TwinError(
                f"dispense {dispense.event_id}: unknown lubricator {dispense.lubricator!r}"
            )
        return lub

    def _split(self, dispense: Dispense):  # type: ignore[no-untyped-def]
        lub = self._lubricator(dispense)
        rails = dispense.rails or lub.rails
        bad = [r for r in rails if r not in RAILS]
        if bad or len(set(rails)) != len(rails):
            raise TwinError(
                f"dispense {dispense.event_id}: rails {list(rails)} must be distinct values of "
                f"{list(RAILS)}"
            )
        if dispense.target not in ("wheels", "rail"):
            raise TwinError(
                f"dispense {dispense.event_id}: target {dispense.target!r} must be 'wheels' or "
                "'rail'"
            )
        if lub.kind == "top_of_rail" and dispense.target != "rail":
            raise TwinError(
                f"dispense {dispense.event_id}: lubricator {lub.id} is a top_of_rail unit, which "
                f"pumps onto the rail: target must be 'rail', got {dispense.target!r}"
            )
        if not (np.isfinite(dispense.mass_g) and dispense.mass_g >= 0.0):
            raise TwinError(
                f"dispense {dispense.event_id}: mass_g {dispense.mass_g} must be finite and >= 0"
            )
        per_rail_mg = 1000.0 * dispense.mass_g / len(rails)
        return lub, {rail: per_rail_mg for rail in rails}

    def _deposit_profile(self, lubricator_id: str, mass_mg: float) -> FloatArray:
        """``mass_mg`` spread evenly over the applicator's metres, downstream of the lubricator.

        The applicator covers ``[chainage, chainage + applicator_length_m]`` (m); each segment
        gets the share of that length it overlaps (a segment longer than the applicator takes
        it all), so the grease per metre does not depend on dx (docs/transport.md). Where the
        applicator runs past the track's end, the mass stays on the track's part of it.
        """
        lub = self.line.lubricators[lubricator_id]
        return self._spread(lub, mass_mg, lub.applicator_length_m)

    def _tor_profile(self, lub: Lubricator, mass_mg: float) -> FloatArray:
        """``mass_mg`` of a top-of-rail unit on one rail: equal flow to each hole, or a bar.

        Holes (thesis seed 001 §5: equal flow to each hole): ``mass_mg / count`` into the
        segment holding each hole, at ``chainage + k spacing`` (k = 0..count-1, downstream); a
        hole past the track's end feeds its last segment. A bar: spread evenly over its
        metres downstream of the chainage, as a flange applicator (``_deposit_profile``).
        """
        if lub.holes is None:
            assert lub.bar_length_m is not None  # Lubricator._kind_fields
            return self._spread(lub, mass_mg, lub.bar_length_m)
        geometry = self.line.geometry[lub.track]
        positions = lub.chainage_m + np.arange(lub.holes.count) * lub.holes.spacing_m
        segments = np.minimum((positions / geometry.dx_m).astype(np.int64), geometry.n_segments - 1)
        profile = np.zeros(geometry.n_segments)
        np.add.at(profile, segments, mass_mg / lub.holes.count)
        return profile

    def _spread(self, lub: Lubricator, mass_mg: float, length_m: float) -> FloatArray:
        first, end, overlap, total = self._spread_shape(lub, length_m)
        profile = np.zeros(self.line.geometry[lub.track].n_segments)
        profile[first:end] = mass_mg * overlap / total
        return profile

    def _spread_shape(self, lub: Lubricator, length_m: float) -> tuple[int, int, FloatArray, float]:
        """(first, end, overlap per segment, its sum) of an applicator: geometry, kept once.

        A line's geometry does not change, so every shot of a unit spreads over the same
        overlaps; the shot's profile is then ``mass * overlap / sum`` as before.
        """
        key = (lub.id, length_m)
        found = self._spreads.get(key)
        if found is not None:
            return found
        geometry = self.line.geometry[lub.track]
        dx = geometry.dx_m
        first = self.line.lubricator_segment(lub)
        start = min(lub.chainage_m, first * dx + dx)  # inside the lubricator's segment
        stop = start + length_m
        end = min(max(first + 1, int(np.ceil(stop / dx))), geometry.n_segments)
        edges = np.arange(first, end + 1) * dx
        overlap = np.minimum(edges[1:], stop) - np.maximum(edges[:-1], start)
        overlap[overlap < 1e-9 * dx] = 0.0  # slivers of rounded segment edges
        if not overlap.sum() > 0.0:  # the applicator sits at the track's very end
            overlap[-1] = 1.0
        overlap.flags.writeable = False
        found = self._spreads[key] = (first, end, overlap, overlap.sum())
        return found

    def _doses_on_rail(
        self, passage: Passage, dispenses: list[Dispense], rail: str, contact: RailContact
    ) -> tuple[FloatArray, dict[int, FloatArray], dict[str, float]]:
        n_seg = self.line.geometry[passage.track].n_segments
        n_wheels = contact.q_max_j.shape[0]
        deposit = np.zeros(n_seg)
        doses: dict[int, FloatArray] = {}
        dosed_by: dict[str, float] = {}
        for dispense in dispenses:
            lub, per_rail = self._split(dispense)
            if rail not in per_rail or lub.kind == "top_of_rail":
                continue  # a top-of-rail unit's shot is the top of rail's (_tor_doses)
            mass_mg = per_rail[rail]
            dosed_by[lub.id] = dosed_by.get(lub.id, 0.0) + mass_mg
            wheels = contact.flange_wheels
            if dispense.target == "rail" or not wheels:
                # No wheel of this train touches this rail's flange anywhere: the shot stays
                # on the rail at the applicator (counted, not lost).
                deposit += self._deposit_profile(lub.id, mass_mg)
                continue
            # the wheels take the dose over the applicator's metres, as a rail deposit lies
            # (the spread's own segments: ``_spread``'s values there, not a track-long profile)
            first, _, overlap, total = self._spread_shape(lub, lub.applicator_length_m)
            spread = mass_mg * overlap / total
            for k in np.flatnonzero(spread).tolist():
                per_wheel = doses.setdefault(first + k, np.zeros(n_wheels))
                per_wheel[list(wheels)] += spread[k] / len(wheels)
        return deposit, doses, dosed_by

    def _advance(
        self,
        passage: Passage,
        contact: PassageContact,
        rail: str,
        rail_contact: RailContact,
        deposit: FloatArray,
        doses: dict[int, FloatArray],
        n_seg: int,
        wheel_in: FloatArray | None = None,
    ) -> RailResult:
        state = self._rail_mg[(passage.track, rail)]
        state += deposit  # SPEC §1 step 0: rail deposits before the first wheel
        if self.ensemble is not None:
            self.ensemble.deposit(passage.track, rail, deposit)
        reverse = contact.reverse
        travel_state = np.ascontiguousarray(state[::-1]) if reverse else state
        order = sorted(doses, key=lambda s: contact.travel_index(s, n_seg))
        dose_seg = [contact.travel_index(s, n_seg) for s in order]
        dose_mg = (
            np.stack([doses[s] for s in order], axis=1) if order
            else np.zeros((rail_contact.q_max_j.shape[0], 0))
        )
        wheels = rail_contact.flange_wheels
        recorded = (wheels[0], wheels[-1]) if wheels and self.record_wheels else ()
        unique = tuple(dict.fromkeys(recorded))  # one kernel row per wheel
        regions = self.line.regions[(passage.track, rail)]
        out = self._transport(
            travel_state,
            rail_contact.q_max_j,
            self.kernel_params(passage.track),
            area_mm2=rail_contact.area_mm2,
            runs=rail_contact.runs,
            dose_seg=dose_seg,
            dose_mg=dose_mg,
            wheel_mg_in=wheel_in,
            record_wheels=unique,
            wet=None if (wet := self.wet(passage.track)) is None
            else (wet[::-1] if reverse else wet),
            boundaries=regions.travel_boundaries(reverse),
        )
        rows = [unique.index(w) for w in recorded]
        if reverse:
            state[:] = travel_state[::-1]
        if self.ensemble is not None:  # the same kernel and inputs at each member's parameters
            self.ensemble.advance(
                passage.track, rail, rail_contact, reverse=reverse, dose_seg=dose_seg,
                dose_mg=dose_mg, wheel_mg_in=wheel_in,
                wet=None if (wet_now := self.wet(passage.track)) is None
                else (wet_now[::-1] if reverse else wet_now),
            )

        def track_order(a: FloatArray) -> FloatArray:
            return np.ascontiguousarray(a[..., ::-1]) if reverse else a

        params = self.line.params.transport
        dry = self._dry.get(rail_contact, lambda c: (
            _read_only(c.dry_energy_j(params)), _read_only(c.dry_wear_ug(params, self.line.dx_m)),
        ))
        return RailResult(
            track=passage.track,
            rail=rail,
            energy_j=track_order(out.energy_j),
            dry_energy_j=track_order(dry[0]),
            consumed_mg=track_order(out.consumed_mg),
            wear_ug=track_order(out.wear_ug),
            dry_wear_ug=track_order(dry[1]),
            wheel_doses=[
                (int(w), s, float(mg)) for s in order for w, mg in enumerate(doses[s]) if mg > 0.0
            ],
            rail_deposit_mg=deposit,
            wheel_exit_mg=float(out.wheel_exit_mg.sum()),
            recorded_wheels=recorded,
            records_mu=track_order(out.mu_rec[rows]),
            records_wheel_mg=track_order(out.wheel_rec[rows]),
            wheel_in_mg=0.0 if wheel_in is None else float(wheel_in.sum()),
            wheel_exit=out.wheel_exit_mg,
            off_contact_lost_mg=float(out.off_contact_lost_mg.sum()),
            off_contact_lost_by_segment=track_order(out.off_contact_lost_mg),
            edge_flux_mg=out.boundary_flux_mg[::-1] if reverse else out.boundary_flux_mg,
        )

    def _book_zones(
        self,
        track: str,
        rail: str,
        *,
        dispensed: FloatArray | None = None,
        consumed: FloatArray | None = None,
        lost: dict[str, FloatArray | None] | None = None,
        flux: FloatArray | None = None,
        reverse: bool = False,
        tor: bool = False,
    ) -> None:
        """Book per-segment flows (mg, track order) on the zone ledgers of one rail.

        ``flux``: per region edge (``RailRegions.edges``), what the wheels carried across it;
        running forward a zone's wheels come in at its first edge and leave at its last,
        running in reverse the other way round.
        """
        regions: RailRegions = (self.line.tor_regions if tor else self.line.regions)[(track, rail)]
        ledgers = (self.tor_ledgers if tor else self.ledgers)[track].zones
        index = self._zone_index.get(id(regions))
        if index is None or index[0] is not regions:
            index = self._zone_index[id(regions)] = (
                regions, [z.key for z in regions.zones],
                regions.lo_edge.tolist(), regions.hi_edge.tolist(),
            )
        zones = [ledgers[key] for key in index[1]]
        # one flow at a time over the zones (each zone's ledger gets its flows in the order
        # given, as zone by zone): Python floats, no numpy scalars, in the loops
        for name, values in (("dispensed", dispensed), ("consumed", consumed),
                             *(lost or {}).items()):
            if values is None:
                continue
            sums = region_sums(regions, values)
            if name == "dispensed":
                for ledger, mg in zip(zones, sums, strict=True):
                    ledger.dispensed_mg += mg
            elif name == "consumed":
                for ledger, mg in zip(zones, sums, strict=True):
                    ledger.consumed_mg += mg
            else:
                for ledger, mg in zip(zones, sums, strict=True):
                    if mg:
                        ledger.lose(name, mg)
        if flux is not None:
            carried = flux.tolist()
            for ledger, lo, hi in zip(zones, index[2], index[3], strict=True):
                ledger.carried_in_mg += carried[hi] if reverse else carried[lo]
                ledger.carried_out_mg += carried[lo] if reverse else carried[hi]

    def _book_dispensed(
        self, track: str, rail: str, dispensed: FloatArray, first: int, end: int
    ) -> None:
        """``_book_zones(track, rail, dispensed=...)`` of a profile that is +0.0 off ``[first, end)``.

        Only the regions whose ``np.add.reduceat`` slice meets ``[first, end)`` are summed, each
        by ``reduceat`` on its own slice (the same bits as the whole rail's: checked in
        tests/twin/test_offline_speedups.py); every other region's sum is +0.0, and adding
        +0.0 to a zone's ``dispensed_mg`` (never -0.0: sums of shots >= 0) changes no bit.
        A shot spans a few metres of a rail of thousands of segments and some ten zones.
        """
        regions: RailRegions = self.line.regions[(track, rail)]
        found = self._region_slices.get((track, rail))
        if found is None:
            found = self._region_slices[(track, rail)] = region_slices(regions)
        lo, hi = found
        ledgers = self.ledgers[track].zones
        zones = regions.zones
        for k in np.flatnonzero((lo < end) & (hi > first) & (hi > lo)).tolist():
            ledgers[zones[k].key].dispensed_mg += float(
                np.add.reduceat(dispensed[lo[k]:hi[k]], _FIRST)[0]
            )

    def _advance_tor(
        self, passage: Passage, contact: PassageContact, dispenses: list[Dispense],
        tor_carried: dict[str, float], memory: bool,
    ) -> "TorPassageResult | None":
        """The top of rail of a passage: the units' shots, then every tread over both rails.

        None, at no cost, where nothing can change: no shot, no product on the track's top
        of rail and none on the train's treads (a dry line).
        """
        track = passage.track
        shots = [d for d in dispenses if self._lubricator(d).kind == "top_of_rail"]
        if not shots and not any(tor_carried.values()) and not any(
            _nonzero(self._tor_mg[(track, rail)]) for rail in RAILS
        ):
            self._advance_tor_members_only(track, contact)
            return None
        if not contact.tread:
            raise TwinError(
                f"passage {passage.event_id}: its contact conditions (a contact file) have no "
                "tread contact, which a top of rail holding product needs"
            )
        ledger = self.tor_ledgers[track]
        rails: dict[str, TorRailResult] = {}
        n_seg = self.line.geometry[track].n_segments
        names = self._tread_wheel_names(passage, contact)
        reverse = contact.reverse
        # the train's wheels not in this passage (another consist) keep what they carry
        wheels_out: dict[str, float] = dict(tor_carried) if memory else {}
        mu_dry = self.line.params.top_of_rail.mu_dry
        for rail in RAILS:
            deposit = np.zeros(n_seg)
            for dispense in shots:
                lub, per_rail = self._split(dispense)
                if rail in per_rail:
                    deposit += self._tor_profile(lub, per_rail[rail])
                    ledger.dispensed_mg += per_rail[rail]
            state = self._tor_mg[(track, rail)]
            state += deposit  # SPEC §1 step 0: before the first wheel
            tread = contact.tread[rail]
            wheel_in = np.array([tor_carried.get(name, 0.0) for name in names[rail]])
            if self.ensemble is not None:  # the same shots, contact and loads, member by member
                self.ensemble.tor_deposit(track, rail, deposit)
                self.ensemble.tor_advance(track, rail, tread.q_tor_j, tread.q_sum_j,
                                          reverse=reverse, wheel_mg_in=wheel_in)
            travel = np.ascontiguousarray(state[::-1]) if reverse else state
            regions = self.line.tor_regions[(track, rail)]
            out = transport_tread(
                travel, tread.q_tor_j, self._tread_params, wheel_mg_in=wheel_in,
                q_sum_j=tread.q_sum_j, boundaries=regions.travel_boundaries(reverse),
            )
            if reverse:
                state[:] = travel[::-1]

            def track_order(a: FloatArray) -> FloatArray:
                return np.ascontiguousarray(a[::-1]) if reverse else a

            consumed = track_order(out.consumed_mg)
            ledger.consumed_mg += float(consumed.sum())
            self._book_zones(
                track, rail, dispensed=deposit, consumed=consumed,
                flux=out.boundary_flux_mg[::-1] if reverse else out.boundary_flux_mg,
                reverse=reverse, tor=True,
            )
            ledger.wheels_in_mg += float(wheel_in.sum())
            exit_mg = float(out.wheel_exit_mg.sum())
            ledger.wheels_out_mg += exit_mg
            if memory:
                for name, mass in zip(names[rail], out.wheel_exit_mg, strict=True):
                    wheels_out[name] = float(mass)
            elif exit_mg:
                ledger.lose(LOST_CARRIED_OFF, exit_mg)
            rails[rail] = TorRailResult(
                track_order(out.energy_j), track_order(tread.dry_energy_j(mu_dry)), consumed,
                deposit, float(wheel_in.sum()), exit_mg,
            )
        return TorPassageResult(rails, wheels_out)

    def _advance_tor_members_only(self, track: str, contact: PassageContact) -> None:
        """A passage over the members' top of rail where the twin's is clean and stays so.

        A member may still hold product the twin's consumed (another consumption factor):
        its treads come in clean (the twin's) and it is advanced as usual.
        """
        ensemble = self.ensemble
        if ensemble is None or ensemble.tor is None or not contact.tread:
            return
        for rail in RAILS:  # a rail clean in every member is skipped when the work is done
            tread = contact.tread[rail]
            ensemble.tor_advance(track, rail, tread.q_tor_j, tread.q_sum_j,
                                 reverse=contact.reverse, wheel_mg_in=np.zeros(tread.n_wheels))

    def _tread_wheel_names(
        self, passage: Passage, contact: PassageContact
    ) -> dict[str, list[str]]:
        """Per rail, the physical wheel of every tread row (``twin.wheels.tread_wheel``)."""
        cache_key = (passage.track, passage.direction, passage.consist)
        names = self._tread_names.get(cache_key)
        if names is None:
            consist = self.line.config.consist(passage.consist)
            track_reversed = self.line.config.track(passage.track).reverse_of is not None
            rows = tread_wheelsets(consist, reverse=contact.reverse)
            axles: list[tuple[int, int, int]] = []
            for ws in rows:  # a bogie's axles are consecutive rows, in the travel direction
                n = consist.cars[ws.car].axles_per_bogie
                j = 0 if ws.leading else axles[-1][2] + (-1 if contact.reverse else 1)
                if ws.leading:
                    j = n - 1 if contact.reverse else 0
                axles.append((ws.car, ws.bogie, j))
            names = self._tread_names[cache_key] = {
                rail: [
                    tread_wheel(consist, car, bogie, axle, rail, track_reversed=track_reversed)
                    for car, bogie, axle in axles
                ]
                for rail in RAILS
            }
        return names

    def _draw_reservoir(self, dispense: Dispense) -> None:
        if dispense.reservoir_kg is not None:
            self.reservoir_g[dispense.lubricator] = 1000.0 * dispense.reservoir_kg
        else:
            level = self.reservoir_g[dispense.lubricator] - dispense.mass_g
            self.reservoir_g[dispense.lubricator] = max(0.0, level)
