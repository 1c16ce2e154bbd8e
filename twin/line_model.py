"""A line prepared for simulation: geometry, lubricators, zones and cached contact conditions."""

import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.line import LineConfig
from schemas.lubricator import Lubricator
from twin.contact import PassageContact, estimate_contact
from twin.contact_cache import ContactCache
from twin.events import Direction
from twin.geometry import RAILS, CurveSpan, TrackGeometry, build_track_geometry
from twin.placement import line_lubricators

SPEED_BIN = 0.02
"""Width of the speed-scale bins in which contact conditions are cached (-)."""

NOMINAL_BIN = int(round(1.0 / SPEED_BIN))
"""The speed bin of the nominal speed profile (speed scale 1): always cached."""
MAX_PINNED_BIN = int(3.0 / SPEED_BIN)
"""A contact from a multibody file stands for every bin up to 3 times the nominal speed (the
largest scale ``TwinModel.passage_contact`` admits)."""

ContactSpans = tuple[tuple[int, int], ...]
"""Segment ranges ``[first, end)`` (end exclusive), sorted, disjoint and not touching."""


def mask_spans(mask: npt.NDArray[np.bool_]) -> ContactSpans:
    """The runs of True in ``mask`` as ``[first, end)`` segment ranges."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    return tuple((int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True))


def clip_spans(spans: ContactSpans, first: int, end: int) -> ContactSpans:
    """``spans`` within segments ``[first, end)``, renumbered from ``first`` (0 = ``first``)."""
    clipped = ((max(a, first) - first, min(b, end) - first) for a, b in spans)
    return tuple((a, b) for a, b in clipped if a < b)


UPSTREAM = ""
"""``Zone.lubricator`` of a rail's upstream stretch: the segments before its first lubricator
(the whole rail where it has none)."""


@dataclass(frozen=True)
class Zone:
    """A lubricator's zone on one rail: from it to the next lubricator downstream (segments).

    With ``lubricator == UPSTREAM``: the rail's stretch before its first lubricator.
    """

    lubricator: str
    track: str
    rail: str
    first_segment: int
    end_segment: int  # exclusive

    @property
    def key(self) -> str:
        """``rail/lubricator`` (``rail/`` for the upstream stretch): unique on its track."""
        return f"{self.rail}/{self.lubricator}"

    @property
    def upstream(self) -> bool:
        """The stretch before the rail's first lubricator, not a lubricator's zone."""
        return self.lubricator == UPSTREAM


@dataclass(frozen=True)
class RailRegions:
    """A rail cut at its lubricators: the upstream stretch, then every zone (``Zone``).

    ``edges``: the distinct region edges in track order (0 and the rail's segment count
    included); region ``k`` runs from edge ``lo_edge[k]`` to ``hi_edge[k]``. ``first``: each
    region's first segment, clipped to a valid index (``np.add.reduceat``); ``empty``: regions
    without a segment (their sums are 0).
    """

    zones: tuple[Zone, ...]
    edges: npt.NDArray[np.int64]
    lo_edge: npt.NDArray[np.int64]
    hi_edge: npt.NDArray[np.int64]
    first: npt.NDArray[np.int64]
    empty: npt.NDArray[np.bool_]
    n_segments: int

    @classmethod
    def of(cls, upstream: Zone, zones: list[Zone], n_segments: int) -> "RailRegions":
        """The regions of a rail from its upstream stretch and its zones."""
        regions = (upstream, *zones)
        lo = np.array([z.first_segment for z in regions], dtype=np.int64)
        hi = np.array([z.end_segment for z in regions], dtype=np.int64)
        edges = np.unique(np.concatenate(([0, n_segments], lo, hi))).astype(np.int64)
        return cls(
            regions, edges,
            np.searchsorted(edges, lo).astype(np.int64),
            np.searchsorted(edges, hi).astype(np.int64),
            np.minimum(lo, max(n_segments - 1, 0)),
            lo >= hi,
            n_segments,
        )

    def travel_boundaries(self, reverse: bool) -> npt.NDArray[np.int64]:
        """The edges as kernel boundaries in travel order (``transport_rail(boundaries=)``)."""
        return np.ascontiguousarray(self.n_segments - self.edges[::-1]) if reverse else self.edges

    def sums(self, values: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Per region, the sum of per-segment ``values`` (track order; rows summed separately)."""
        if self.n_segments == 0:
            return np.zeros((*values.shape[:-1], len(self.zones)))
        summed = np.add.reduceat(values, self.first, axis=-1)
        summed[..., self.empty] = 0.0
        return summed


class LineModel:
    """Everything about a line that does not change with lubricant."""

    def __init__(self, config: LineConfig, *, contact_cache_bytes: int | None = None) -> None:
        """Prepare ``config``; ``contact_cache_bytes`` caps the cached off-nominal contacts.

        None: ``twin.contact_cache.CONTACT_CACHE_BYTES``; ``twin.contact_cache.UNBOUNDED``:
        no cap. The cap changes memory and time only, never a result.
        """
        self.config = config
        self.params = config.parameters
        self.dx_m = config.segment_length_m
        self.geometry: dict[str, TrackGeometry] = {
            t.id: build_track_geometry(config, t.id) for t in config.tracks
        }
        self.lubricators: dict[str, Lubricator] = {lub.id: lub for lub in line_lubricators(config)}
        self.zones: dict[tuple[str, str], list[Zone]] = {
            (track, rail): self._zones(track, rail) for track in self.geometry for rail in RAILS
        }
        self.regions: dict[tuple[str, str], RailRegions] = {}
        for (track, rail), zones in self.zones.items():
            self.regions[(track, rail)] = self._regions(track, rail, zones)
        # the top of rail's zones: cut at the top-of-rail units of each rail (issue 12)
        self.tor_zones: dict[tuple[str, str], list[Zone]] = {
            (track, rail): self._zones(track, rail, "top_of_rail")
            for track in self.geometry for rail in RAILS
        }
        self.tor_regions: dict[tuple[str, str], RailRegions] = {
            key: self._regions(*key, zones) for key, zones in self.tor_zones.items()
        }
        self._contacts = ContactCache(contact_cache_bytes)
        self._spans: dict[tuple[str, str], ContactSpans] = {}
        self._spans_lock = threading.Lock()

    @property
    def id(self) -> str:
        """Line id."""
        return self.config.id

    @property
    def rails(self) -> list[tuple[str, str]]:
        """Every (track, rail) of the line."""
        return [(track, rail) for track in self.geometry for rail in RAILS]

    def curves(self, track: str) -> tuple[CurveSpan, ...]:
        """The curves of a track, in chainage order."""
        return self.geometry[track].curves

    def lubricator_segment(self, lubricator: Lubricator) -> int:
        """Track segment holding the lubricator."""
        return self.geometry[lubricator.track].segment_of(lubricator.chainage_m)

    def contact(
        self, track: str, direction: Direction, consist: str, speed_scale: float = 1.0
    ) -> PassageContact:
        """Contact conditions of a passage type, cached per speed-scale bin.

        The nominal bin and contacts given by ``set_contact`` stay cached; other bins may
        be evicted (``twin.contact_cache``) and are then estimated again, identically.
        Safe to call from several threads.
        """
        speed_bin = int(round(speed_scale / SPEED_BIN))
        key = (track, direction, consist, speed_bin)
        found = self._contacts.get(key)
        if found is None:
            # estimated outside the cache's lock: deterministic, so a race only costs time
            found = estimate_contact(
                self.geometry[track],
                self.config.consist(consist),
                self.params.contact,
                reverse=direction == "reverse",
                speed_scale=speed_bin * SPEED_BIN,
                top_of_rail=self.params.top_of_rail,
            )
            found = self._contacts.put(key, found, keep=speed_bin == NOMINAL_BIN)
        return found

    @property
    def contact_cache(self) -> ContactCache:
        """The cache of contact conditions (sizes, for benchmarks and tests)."""
        return self._contacts

    def contact_spans(self, track: str, rail: str) -> ContactSpans:
        """Segments of a rail where a flange touches, as ``[first, end)`` ranges (track order).

        A segment is in contact where some wheel of some consist of the line, running
        forward or reverse at its nominal speed profile, has flange contact there
        (``q_max > 0``): the union over the line's consists and both directions. The
        estimator gives it on the outer rail of each curve, short of the curve's ends where
        the transitions' curvature is too small for the guiding force to reach
        ``flange_force_threshold_n``; contact from a multibody file (``set_contact``) counts
        as given. A measured speed far from the nominal one can move those ends by a few
        segments; the published spans do not follow single passages.
        """
        key = (track, rail)
        with self._spans_lock:
            found = self._spans.get(key)
        if found is None:
            n = self.geometry[track].n_segments
            mask = np.zeros(n, dtype=np.bool_)
            directions: tuple[Direction, ...] = ("forward", "reverse")
            for consist in self.config.consists:
                for direction in directions:
                    contact = self.contact(track, direction, consist.id)
                    touched = np.any(contact.rails[rail].q_max_j > 0.0, axis=0)
                    mask |= touched[::-1] if contact.reverse else touched
            found = mask_spans(mask)
            with self._spans_lock:
                self._spans[key] = found
        return found

    def set_contact(
        self, track: str, direction: Direction, consist: str, contact: PassageContact
    ) -> None:
        """Use given contact conditions (from a multibody file) instead of the estimator.

        Pinned in every speed bin up to 3 times the nominal speed: not recomputable, so
        never evicted.
        """
        self._contacts.pin((track, direction, consist), contact, range(1, MAX_PINNED_BIN + 1))
        with self._spans_lock:
            self._spans.clear()

    def _regions(self, track: str, rail: str, zones: list[Zone]) -> RailRegions:
        n = self.geometry[track].n_segments
        upstream = Zone(UPSTREAM, track, rail, 0, zones[0].first_segment if zones else n)
        return RailRegions.of(upstream, zones, n)

    def _zones(self, track: str, rail: str, kind: str = "flange") -> list[Zone]:
        """The zones of a rail's interface: cut at its lubricators of ``kind``."""
        n = self.geometry[track].n_segments
        on_rail = sorted(
            (self.lubricator_segment(lub), lub.id)
            for lub in self.lubricators.values()
            if lub.track == track and rail in lub.rails and lub.kind == kind
        )
        zones = []
        for k, (segment, lub_id) in enumerate(on_rail):
            end = on_rail[k + 1][0] if k + 1 < len(on_rail) else n
            zones.append(Zone(lub_id, track, rail, segment, end))
        return zones
