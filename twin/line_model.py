"""A line prepared for simulation: geometry, lubricators, zones and cached contact conditions."""

from dataclasses import dataclass

from schemas.line import LineConfig
from schemas.lubricator import Lubricator
from twin.contact import PassageContact, estimate_contact
from twin.events import Direction
from twin.geometry import RAILS, CurveSpan, TrackGeometry, build_track_geometry
from twin.placement import line_lubricators

SPEED_BIN = 0.02
"""Width of the speed-scale bins in which contact conditions are cached (-)."""


@dataclass(frozen=True)
class Zone:
    """A lubricator's zone on one rail: from it to the next lubricator downstream (segments)."""

    lubricator: str
    track: str
    rail: str
    first_segment: int
    end_segment: int  # exclusive


class LineModel:
    """Everything about a line that does not change with lubricant."""

    def __init__(self, config: LineConfig) -> None:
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
        self._contact: dict[tuple[str, Direction, str, int], PassageContact] = {}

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
        """Contact conditions of a passage type, cached per speed-scale bin."""
        speed_bin = int(round(speed_scale / SPEED_BIN))
        key = (track, direction, consist, speed_bin)
        found = self._contact.get(key)
        if found is None:
            found = estimate_contact(
                self.geometry[track],
                self.config.consist(consist),
                self.params.contact,
                reverse=direction == "reverse",
                speed_scale=speed_bin * SPEED_BIN,
            )
            self._contact[key] = found
        return found

    def set_contact(
        self, track: str, direction: Direction, consist: str, contact: PassageContact
    ) -> None:
        """Use given contact conditions (from a multibody file) instead of the estimator."""
        for speed_bin in range(1, int(3.0 / SPEED_BIN) + 1):
            self._contact[(track, direction, consist, speed_bin)] = contact

    def _zones(self, track: str, rail: str) -> list[Zone]:
        n = self.geometry[track].n_segments
        on_rail = sorted(
            (self.lubricator_segment(lub), lub.id)
            for lub in self.lubricators.values()
            if lub.track == track and rail in lub.rails
        )
        zones = []
        for k, (segment, lub_id) in enumerate(on_rail):
            end = on_rail[k + 1][0] if k + 1 < len(on_rail) else n
            zones.append(Zone(lub_id, track, rail, segment, end))
        return zones
