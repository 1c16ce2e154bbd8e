"""A line: tracks with their geometry and speeds, consists, lubricators, traffic (SPEC §3)."""

from typing import Literal, Self

from pydantic import Field, model_validator

from schemas.alarms import AlarmThresholds
from schemas.common import ConfigModel
from schemas.consist import Consist
from schemas.lubricator import Lubricator, LubricatorPlacement
from schemas.optimise import OptimiseTargets
from schemas.parameters import ModelParameters
from schemas.traffic import TrafficPattern

Identifier = str


class Curve(ConfigModel):
    """A curve with linear transitions (clothoids) at both ends, in the track's chainage.

    Curvature and cant ramp linearly from zero at ``start_m`` to their full values after
    ``transition_m`` and back to zero at ``end_m``.
    """

    id: str | None = Field(None, max_length=64, description="Curve id; default C1..Cn by chainage.")
    start_m: float = Field(ge=0.0, description="Start of the entry transition (m).")
    end_m: float = Field(gt=0.0, description="End of the exit transition (m).")
    radius_m: float = Field(ge=50.0, le=100_000.0, description="Radius of the circular part (m).")
    turns: Literal["left", "right"] = Field(
        description="Direction of the bend in the track's running direction; "
        "a left-hand curve has the right rail outside.",
    )
    cant_mm: float = Field(0.0, ge=0.0, le=200.0, description="Cant of the circular part (mm).")
    transition_m: float = Field(
        0.0, ge=0.0, le=1000.0, description="Length of each transition (m).",
    )

    @model_validator(mode="after")
    def _fits(self) -> Self:
        if not self.end_m > self.start_m + 2.0 * self.transition_m:
            raise ValueError(
                f"curve {self.id + ' ' if self.id else ''}from {self.start_m} to {self.end_m} m is "
                f"too short for two transitions of {self.transition_m} m"
            )
        return self

    @property
    def curvature_1_m(self) -> float:
        """Signed curvature of the circular part (1/m): positive bends left (SPEC §1)."""
        sign = 1.0 if self.turns == "left" else -1.0
        return sign / self.radius_m


class SpeedLimit(ConfigModel):
    """A permanent speed restriction over a chainage range."""

    start_m: float = Field(ge=0.0, description="Start of the restriction (m).")
    end_m: float = Field(gt=0.0, description="End of the restriction (m).")
    speed_kmh: float = Field(gt=0.0, le=400.0, description="Speed limit (km/h).")


class Gradient(ConfigModel):
    """A constant gradient over a chainage range (positive climbs in the running direction)."""

    start_m: float = Field(ge=0.0, description="Start (m).")
    end_m: float = Field(gt=0.0, description="End (m).")
    permille: float = Field(ge=-80.0, le=80.0, description="Gradient (‰).")


class Station(ConfigModel):
    """A station where every train stops."""

    name: str = Field(min_length=1, max_length=64)
    chainage_m: float = Field(ge=0.0, description="Stopping point (m).")
    dwell_s: float = Field(30.0, ge=0.0, le=3600.0, description="Dwell time (s).")


class Track(ConfigModel):
    """One track of a line; chainage increases in its running direction.

    ``reverse_of`` makes this track the same alignment as another track run the other way
    (the second track of a double-track line): its geometry is derived, mirrored.
    """

    id: Identifier = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    reverse_of: Identifier | None = None
    length_m: float | None = Field(None, gt=10.0, le=1_000_000.0, description="Length (m).")
    line_speed_kmh: float | None = Field(None, gt=0.0, le=400.0, description="Line speed (km/h).")
    curves: tuple[Curve, ...] = ()
    speed_limits: tuple[SpeedLimit, ...] = ()
    gradients: tuple[Gradient, ...] = ()
    stations: tuple[Station, ...] = ()

    @model_validator(mode="after")
    def _own_or_derived_geometry(self) -> Self:
        if self.reverse_of is not None:
            own = [self.length_m, self.line_speed_kmh]
            if any(v is not None for v in own) or self.curves or self.speed_limits or (
                self.gradients or self.stations
            ):
                raise ValueError(
                    f"track {self.id} is reverse_of {self.reverse_of}: its geometry is derived, "
                    "give no length_m, line_speed_kmh, curves, speed_limits, gradients or stations"
                )
            return self
        if self.length_m is None or self.line_speed_kmh is None:
            raise ValueError(f"track {self.id} needs length_m and line_speed_kmh")
        length = self.length_m
        for kind, items in (
            ("curve", self.curves), ("speed limit", self.speed_limits),
            ("gradient", self.gradients),
        ):
            for item in items:
                if item.end_m > length:
                    raise ValueError(
                        f"track {self.id}: {kind} ending at {item.end_m} m lies beyond the "
                        f"track's length of {length} m"
                    )
        curves = sorted(self.curves, key=lambda c: c.start_m)
        for a, b in zip(curves, curves[1:], strict=False):
            if b.start_m < a.end_m:
                raise ValueError(
                    f"track {self.id}: curves {a.start_m}-{a.end_m} m and "
                    f"{b.start_m}-{b.end_m} m overlap"
                )
        for station in self.stations:
            if station.chainage_m > length:
                raise ValueError(
                    f"track {self.id}: station {station.name} at {station.chainage_m} m lies "
                    f"beyond the track's length of {length} m"
                )
        return self


class LineConfig(ConfigModel):
    """A line: everything the twin needs to know about it."""

    id: Identifier = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    name: str = ""
    description: str = ""
    synthetic: str = Field("", description="Which parts of this config are synthetic, and why.")
    segment_length_m: float = Field(1.0, gt=0.05, le=50.0, description="Segment length dx (m).")
    parameters: ModelParameters = ModelParameters()
    consists: tuple[Consist, ...] = Field(min_length=1, max_length=64)
    tracks: tuple[Track, ...] = Field(min_length=1, max_length=64)
    lubricators: tuple[Lubricator, ...] = ()
    lubricator_placement: LubricatorPlacement | None = Field(
        None, description="Generate lubricators by seed 000's rule, added to ``lubricators``.",
    )
    traffic: TrafficPattern
    alarms: AlarmThresholds = Field(
        AlarmThresholds(), description="When the twin raises alarms on this line (schemas.alarms)."
    )
    optimise: OptimiseTargets = Field(
        OptimiseTargets(),
        description="What the dosing optimiser must achieve on this line: targets by radius "
        "class, the top-of-rail band, refill intervals, allowed settings (schemas.optimise).",
    )

    @model_validator(mode="after")
    def _references_resolve(self) -> Self:
        track_ids = [t.id for t in self.tracks]
        _unique("track", track_ids)
        _unique("consist", [c.id for c in self.consists])
        _unique("lubricator", [lub.id for lub in self.lubricators])
        tracks = {t.id: t for t in self.tracks}
        for track in self.tracks:
            if track.reverse_of is not None:
                base = tracks.get(track.reverse_of)
                if base is None or base.reverse_of is not None:
                    raise ValueError(
                        f"tracks.{track.id}.reverse_of: track {track.id}: "
                        f"reverse_of {track.reverse_of!r} must name a track "
                        "with its own geometry, one of "
                        f"{sorted(t.id for t in self.tracks if t.reverse_of is None)}"
                    )
        consist_ids = {c.id for c in self.consists}
        for lub in self.lubricators:
            if lub.track not in tracks:
                raise ValueError(
                    f"lubricators.{lub.id}.track: lubricator {lub.id} names unknown track "
                    f"{lub.track!r}, expected one of {track_ids}"
                )
            length = self.track_length_m(lub.track)
            if lub.chainage_m > length:
                raise ValueError(
                    f"lubricators.{lub.id}.chainage_m: lubricator {lub.id} at {lub.chainage_m} m lies "
                    f"beyond track {lub.track}'s length of {length} m"
                )
        for k, run in enumerate(self.traffic.runs):
            if run.track not in tracks:
                raise ValueError(
                    f"traffic.runs.{k}.track: unknown track {run.track!r}, expected one of "
                    f"{track_ids}"
                )
            for consist in run.consists:
                if consist not in consist_ids:
                    raise ValueError(
                        f"traffic.runs.{k}.consists: unknown consist {consist!r}, "
                        f"expected one of {sorted(consist_ids)}"
                    )
        return self

    def track(self, track_id: str) -> Track:
        """The track of that id (KeyError if unknown)."""
        for track in self.tracks:
            if track.id == track_id:
                return track
        raise KeyError(track_id)

    def consist(self, consist_id: str) -> Consist:
        """The consist of that id (KeyError if unknown)."""
        for consist in self.consists:
            if consist.id == consist_id:
                return consist
        raise KeyError(consist_id)

    def track_length_m(self, track_id: str) -> float:
        """Length of a track, following ``reverse_of`` (m)."""
        track = self.track(track_id)
        if track.reverse_of is not None:
            track = self.track(track.reverse_of)
        assert track.length_m is not None
        return track.length_m


def _unique(kind: str, ids: list[str]) -> None:
    seen: set[str] = set()
    for item in ids:
        if item in seen:
            raise ValueError(f"{kind} id {item!r} appears twice; ids must be unique")
        seen.add(item)
