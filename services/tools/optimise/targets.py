"""The targets of a line, resolved onto its segments, with the lubricator that owns each.

A gauge-face target measures a curve's outer rail where flanges touch it
(``LineModel.contact_spans``: elsewhere no flange meets the rail); a top-of-rail target the
stretch from a friction-modifier unit to ``reach_m`` downstream on each rail it treats
(``schemas.optimise``). The **owners** of a gauge-face target are the flange lubricators on
its rail standing inside the curve (before its last contact segment), or, with none inside,
the nearest one upstream of it (forward running direction): the ones the search sizes for it;
``owner`` is the first of them (the one a reason names). A top-of-rail unit owns its own
stretch. Ownership only steers the search and words the reasons; whether a target is met is
always measured on a whole-line run.
"""

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.optimise import InfeasibleCode, OptimiseTargets, TargetKind
from twin.line_model import LineModel

IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Target:
    """One target: where it is measured, the band that counts, who owns it.

    ``segments``: per rail, the segment indices measured (track order). A sample is met where
    ``mu_min <= mu <= mu_max`` (``mu_min`` None: no floor) on the published field (gauge face:
    ``mu``; top of rail: ``adhesion_mu``). ``blocked``: why no setting can meet it, known
    before any run (no lubricator upstream, no flange contact).
    """

    key: str
    kind: TargetKind
    track: str
    curve: str | None
    radius_m: float | None
    start_m: float
    end_m: float
    segments: tuple[tuple[str, IntArray], ...]
    mu_min: float | None
    mu_max: float
    min_fraction: float
    owner: str | None
    distance_m: float | None  # owner to the start of the stretch (m); 0 if inside it
    blocked: InfeasibleCode | None = None
    owners: tuple[str, ...] = ()

    @property
    def rails(self) -> list[str]:
        """The rails measured."""
        return [rail for rail, _ in self.segments]

    @property
    def size(self) -> int:
        """Segments measured per passage, all rails."""
        return int(sum(len(idx) for _, idx in self.segments))


def contact_segments(line: LineModel, track: str, rail: str, lo: int, hi: int) -> IntArray:
    """Segments of ``[lo, hi)`` where a flange touches ``rail``."""
    inside = [
        np.arange(max(lo, first), min(hi, end))
        for first, end in line.contact_spans(track, rail)
        if first < hi and end > lo
    ]
    return np.concatenate(inside).astype(np.int64) if inside else np.zeros(0, np.int64)


def resolve_targets(line: LineModel, targets: OptimiseTargets) -> list[Target]:
    """Every target of the line, gauge faces by track and chainage, then top-of-rail units."""
    found: list[Target] = []
    dx = line.dx_m
    for track in line.geometry:
        for curve in line.curves(track):
            flange = targets.flange_target(track, curve.id, curve.radius_m)
            if flange is None:
                continue
            rail = curve.outer_rail
            idx = contact_segments(line, track, rail, curve.first_segment, curve.end_segment)
            owner: str | None = None
            distance: float | None = None
            owners: tuple[str, ...] = ()
            blocked: InfeasibleCode | None = None
            if len(idx) == 0:
                blocked = "no_contact"
            else:
                upstream = [
                    lub for lub in line.lubricators.values()
                    if lub.track == track and lub.kind == "flange" and rail in lub.rails
                    and line.lubricator_segment(lub) <= int(idx[-1])
                ]
                standing = sorted(
                    (lub for lub in upstream
                     if line.lubricator_segment(lub) >= curve.first_segment),
                    key=lambda lub: (line.lubricator_segment(lub), lub.id),
                )
                if standing:
                    owners = tuple(lub.id for lub in standing)
                    owner, distance = owners[0], 0.0
                elif upstream:
                    nearest = max(upstream, key=lambda lub: (line.lubricator_segment(lub), lub.id))
                    owner, owners = nearest.id, (nearest.id,)
                    distance = max(0.0, curve.start_m - nearest.chainage_m)
                else:
                    blocked = "no_lubricator"
            found.append(Target(
                key=f"{track}/{curve.id}", kind="gauge_face", track=track, curve=curve.id,
                radius_m=curve.radius_m, start_m=curve.start_m, end_m=curve.end_m,
                segments=((rail, idx),), mu_min=None, mu_max=flange.mu_max,
                min_fraction=flange.min_fraction, owner=owner, distance_m=distance,
                blocked=blocked, owners=owners,
            ))
    band = targets.top_of_rail
    for lub in sorted(line.lubricators.values(), key=lambda u: (u.track, u.chainage_m, u.id)):
        if lub.kind != "top_of_rail":
            continue
        n = line.geometry[lub.track].n_segments
        lo = line.lubricator_segment(lub)
        hi = min(n, lo + max(1, int(round(band.reach_m / dx))))
        inside = [c for c in line.curves(lub.track) if c.first_segment <= lo < c.end_segment]
        found.append(Target(
            key=f"{lub.track}/{lub.id}/top_of_rail", kind="top_of_rail", track=lub.track,
            curve=inside[0].id if inside else None,
            radius_m=inside[0].radius_m if inside else None,
            start_m=lo * dx, end_m=hi * dx,
            segments=tuple((rail, np.arange(lo, hi, dtype=np.int64)) for rail in lub.rails),
            mu_min=band.mu_min, mu_max=band.mu_max, min_fraction=band.min_fraction,
            owner=lub.id, distance_m=0.0, owners=(lub.id,),
        ))
    return found
