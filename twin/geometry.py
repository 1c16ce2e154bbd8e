"""Track discretisation: geometry of every segment of a track (SPEC §1, §3).

Segments of ``dx`` (default 1 m) in the track's running direction; every quantity is taken
at the segment centre. A track that is ``reverse_of`` another is that alignment run the other
way: chainage mirrored, curves turning the other way, gradients with the opposite sign.
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.line import Curve, Gradient, LineConfig, SpeedLimit, Station, Track

FloatArray = npt.NDArray[np.float64]

RAILS = ("left", "right")


@dataclass(frozen=True)
class CurveSpan:
    """A curve of a track: its id, segment range and the rail on its outside."""

    id: str
    start_m: float
    end_m: float
    radius_m: float
    outer_rail: str
    first_segment: int
    end_segment: int  # exclusive


@dataclass(frozen=True)
class TrackGeometry:
    """Per-segment geometry of one track (arrays of length ``n_segments``)."""

    track_id: str
    length_m: float
    dx_m: float
    curvature_1_m: FloatArray  # signed: > 0 bends left in the running direction
    cant_m: FloatArray
    gradient: FloatArray  # rise per metre (-), positive climbing in the running direction
    speed_limit_m_s: FloatArray
    stations: tuple[Station, ...]
    curves: tuple[CurveSpan, ...]

    @property
    def n_segments(self) -> int:
        """Number of segments."""
        return int(self.curvature_1_m.shape[0])

    @property
    def centres_m(self) -> FloatArray:
        """Chainage of the segment centres (m)."""
        return np.asarray((np.arange(self.n_segments) + 0.5) * self.dx_m, dtype=np.float64)

    def segment_of(self, chainage_m: float) -> int:
        """Index of the segment holding ``chainage_m``."""
        return min(int(chainage_m / self.dx_m), self.n_segments - 1)


def _mirror_track(base: Track, length: float) -> Track:
    """The alignment of ``base`` run the other way, in its own chainage."""

    def span(start: float, end: float) -> tuple[float, float]:
        return length - end, length - start

    curves = []
    for curve in base.curves:
        start, end = span(curve.start_m, curve.end_m)
        turns = "right" if curve.turns == "left" else "left"
        curves.append(curve.model_copy(update={"start_m": start, "end_m": end, "turns": turns}))
    limits = [
        lim.model_copy(update=dict(zip(("start_m", "end_m"), span(lim.start_m, lim.end_m), strict=True)))
        for lim in base.speed_limits
    ]
    gradients = [
        g.model_copy(
            update={**dict(zip(("start_m", "end_m"), span(g.start_m, g.end_m), strict=True)),
                    "permille": -g.permille}
        )
        for g in base.gradients
    ]
    stations = [s.model_copy(update={"chainage_m": length - s.chainage_m}) for s in base.stations]
    return base.model_copy(
        update={
            "curves": tuple(sorted(curves, key=lambda c: c.start_m)),
            "speed_limits": tuple(limits),
            "gradients": tuple(gradients),
            "stations": tuple(sorted(stations, key=lambda s: s.chainage_m)),
        }
    )


def _curve_profile(curve: Curve, x: FloatArray) -> FloatArray:
    """Share (0..1) of the full curvature and cant at chainages ``x``: linear transitions."""
    if curve.transition_m > 0.0:
        up = (x - curve.start_m) / curve.transition_m
        down = (curve.end_m - x) / curve.transition_m
        share: FloatArray = np.clip(np.minimum(up, down), 0.0, 1.0)
    else:
        share = np.ones_like(x)
    share[(x < curve.start_m) | (x >= curve.end_m)] = 0.0
    return share


def build_track_geometry(line: LineConfig, track_id: str) -> TrackGeometry:
    """Discretise one track of ``line`` into segments of ``line.segment_length_m``."""
    track = line.track(track_id)
    length = line.track_length_m(track_id)
    if track.reverse_of is not None:
        track = _mirror_track(line.track(track.reverse_of), length)
    assert track.line_speed_kmh is not None
    dx = line.segment_length_m
    n = int(round(length / dx))
    x: FloatArray = np.asarray((np.arange(n) + 0.5) * dx, dtype=np.float64)
    curvature = np.zeros(n)
    cant = np.zeros(n)
    spans = []
    ordered = sorted(track.curves, key=lambda c: c.start_m)
    for number, curve in enumerate(ordered, start=1):
        share = _curve_profile(curve, x)
        curvature += share * curve.curvature_1_m
        cant += share * curve.cant_mm / 1000.0
        spans.append(
            CurveSpan(
                id=curve.id or f"C{number}",
                start_m=curve.start_m,
                end_m=curve.end_m,
                radius_m=curve.radius_m,
                outer_rail="right" if curve.turns == "left" else "left",
                first_segment=min(int(curve.start_m / dx), n),
                end_segment=min(int(np.ceil(curve.end_m / dx)), n),
            )
        )
    return TrackGeometry(
        track_id=track_id,
        length_m=length,
        dx_m=dx,
        curvature_1_m=curvature,
        cant_m=cant,
        gradient=_piecewise(track.gradients, x, 0.0, lambda g: g.permille / 1000.0),
        speed_limit_m_s=_speed_limits(track.line_speed_kmh, track.speed_limits, x),
        stations=tuple(sorted(track.stations, key=lambda s: s.chainage_m)),
        curves=tuple(spans),
    )


def _piecewise(
    items: tuple[Gradient, ...], x: FloatArray, default: float, value: Callable[[Gradient], float]
) -> FloatArray:
    out = np.full_like(x, default)
    for item in items:
        out[(x >= item.start_m) & (x < item.end_m)] = value(item)
    return out


def _speed_limits(line_kmh: float, limits: tuple[SpeedLimit, ...], x: FloatArray) -> FloatArray:
    out = np.full_like(x, line_kmh / 3.6)
    for lim in limits:
        inside = (x >= lim.start_m) & (x < lim.end_m)
        out[inside] = np.minimum(out[inside], lim.speed_kmh / 3.6)
    return out
