"""The observation operator: what the twin predicts a field reading will show (issue 13).

``predict(model, reading)`` is the twin's value of the quantity a reading measures, at its
place, from the model's state as it is (the caller holds the state as of the reading's event
time: ``services.core`` places readings in event time). ``observe(reading)`` is the reading's
own side: the same quantity as measured, with its standard deviation. Together they make a
residual (``services.core.residuals``).

- Gauge face: mu of the published friction field (``TwinModel.mu_field``: seed 000 eq. (1) on
  the rail's lubricant per metre, the wet law where it rains); film from ``rail_mg``.
- Top of rail: mu of the adhesion field (``TwinModel.adhesion_field``: the top-of-rail law on
  the rail's product per metre); film from ``tor_mg``. A line with no top-of-rail unit has a
  clean top of rail: the prediction is the dry top-of-rail mu, a valid prediction.
- Film in g/m: a segment's mg divided by its length (m) and by 1000.

A point reading takes the segment holding its chainage (``TrackGeometry.segment_of``); a span
the mean over the segments it covers, each weighted by the metres of the span inside it, so a
uniform field gives the same prediction at every segment length.

Ageing: the state a reading meets is the track's rails *at its time*. The model brings a
track's rails to an event time lazily (``twin.climate``: ageing and wash-off, applied when the
next event on the track happens), so the state after the last item before a reading is still
at that item's time. ``predict`` ages **copies** of the rails from there to the reading's time
(``twin.climate.settle_segments``, the model's own arithmetic) and never changes the model. With
the default parameters (no ageing time constant, no rain) nothing moves and the prediction is
the published field's value, bit for bit.
"""

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.measurements import (
    FILM_CLASSES,
    VISIBLE_G_PER_M,
    FrictionReading,
    Inspection,
    Quantity,
)
from twin.climate import settle_segments
from twin.friction import friction_mu, tor_law, tor_mu_field
from twin.geometry import RAILS
from twin.model import TwinError, TwinModel

FloatArray = npt.NDArray[np.float64]
Reading = FrictionReading | Inspection
"""A reading that has a prediction (an energy reading has none here: ``twin.energy``)."""

MG_PER_G = 1000.0
SEEN_SIGMA = 0.5
"""Standard deviation of a seen / not seen finding (on a 0/1 scale, -). Assumption: half the
scale, so a wrong finding is a normalised residual of 2, not a certainty."""
FILM_RELATIVE_SIGMA = 0.25
"""Relative standard deviation of a film in g/m given without one (-). Assumption: a wipe or
weighing of a rail film is good to about a quarter (no standard gives a figure)."""
FILM_MIN_SIGMA_G_PER_M = 0.0005
"""Floor of that default (g/m; assumption: a quarter of the "trace" band's top), so a reading of
0 g/m still has an uncertainty."""


@dataclass(frozen=True)
class Observation:
    """A reading's measured value of ``quantity`` and its standard deviation (same unit)."""

    quantity: Quantity
    measured: float
    sigma: float


def observe(reading: Reading) -> Observation:
    """The quantity a reading measures, its value and standard deviation.

    Friction: mu (-) and its sigma. Inspection: a film in g/m with its sigma (given, or
    ``FILM_RELATIVE_SIGMA`` of it, at least ``FILM_MIN_SIGMA_G_PER_M``); a film class as the
    centre of its band (``FILM_CLASSES``) with the standard deviation of a uniform
    distribution over the band (width / sqrt(12)); seen as 1, not seen as 0, sigma
    ``SEEN_SIGMA``.
    """
    if isinstance(reading, FrictionReading):
        return Observation("mu", reading.mu, reading.sigma)
    if reading.film_g_per_m is not None:
        sigma = reading.sigma_g_per_m
        if sigma is None:
            sigma = max(FILM_RELATIVE_SIGMA * reading.film_g_per_m, FILM_MIN_SIGMA_G_PER_M)
        return Observation("film_g_per_m", reading.film_g_per_m, sigma)
    if reading.film_class is not None:
        low, high = FILM_CLASSES[reading.film_class]
        return Observation("film_g_per_m", 0.5 * (low + high), (high - low) / math.sqrt(12.0))
    return Observation("lubricant_seen", 1.0 if reading.lubricant_seen else 0.0, SEEN_SIGMA)


def predict(model: TwinModel, reading: Reading) -> float:
    """The twin's value of the quantity ``observe(reading)`` names, at the reading's place.

    From the model's state aged (on copies) to the reading's time; ``TwinError`` if the
    track is unknown or the place is off it. The model is not changed.
    """
    first, weights = reading_segments(model, reading)
    values = _segment_values(model, reading, first, first + len(weights))
    mean = float(np.dot(weights, values) / weights.sum())
    if observe(reading).quantity == "lubricant_seen":
        return 1.0 if mean >= VISIBLE_G_PER_M else 0.0
    return mean


def reading_segments(model: TwinModel, reading: Reading) -> tuple[int, FloatArray]:
    """(first segment, weights): the segments a reading covers and the metres of it in each.

    A point: its segment, weight 1. ``TwinError`` if the track is unknown or the place lies
    beyond the track's end (its segments times their length).
    """
    geometry = model.line.geometry.get(reading.track)
    if geometry is None:
        raise TwinError(
            f"{reading.kind} {reading.event_id}: unknown track {reading.track!r}, expected one "
            f"of {sorted(model.line.geometry)[:20]}"
        )
    dx = geometry.dx_m
    end_m = geometry.n_segments * dx
    for name in ("chainage_m", "from_m", "to_m"):
        value = getattr(reading, name)
        if value is not None and value > end_m:
            raise TwinError(
                f"{reading.kind} {reading.event_id}: {name} {value} m is beyond the end of "
                f"track {reading.track} ({end_m:g} m); expected 0..{end_m:g} m"
            )
    if reading.chainage_m is not None:
        return geometry.segment_of(reading.chainage_m), np.ones(1)
    assert reading.from_m is not None and reading.to_m is not None  # the schema's rule
    first = geometry.segment_of(reading.from_m)
    end = min(geometry.n_segments, max(first + 1, math.ceil(reading.to_m / dx)))
    starts = np.arange(first, end, dtype=np.float64) * dx
    overlap = np.minimum(starts + dx, reading.to_m) - np.maximum(starts, reading.from_m)
    weights = np.clip(overlap, 0.0, None)
    if not weights.sum() > 0.0:  # a span thinner than rounding: its segment alone
        return first, np.ones(1)
    return first, weights


def reading_curve(model: TwinModel, reading: Reading) -> str:
    """Id of the track's curve holding the reading (a span: its middle), else ``tangent``."""
    if reading.chainage_m is not None:
        at = reading.chainage_m
    else:
        assert reading.from_m is not None and reading.to_m is not None
        at = 0.5 * (reading.from_m + reading.to_m)
    for curve in model.line.geometry[reading.track].curves:
        if curve.start_m <= at < curve.end_m:
            return curve.id
    return "tangent"


def _segment_values(model: TwinModel, reading: Reading, first: int, end: int) -> FloatArray:
    """Per covered segment: mu (-) for a friction reading, film (g/m) for an inspection."""
    track, rail = reading.track, reading.rail
    line = model.line
    tor = reading.interface == "top_of_rail"
    aged = _aged_rail(model, track, rail, reading.time_ns, tor=tor)
    kernel = model.kernel_params(track)  # the track's (corrected by the parameter update)
    per_m = aged[first:end] * kernel.per_m  # mg/m
    if isinstance(reading, Inspection):
        return per_m / MG_PER_G
    if tor:
        return tor_mu_field(per_m, tor_law(line.params.top_of_rail))
    mu = friction_mu(per_m, kernel.friction)
    wet = model.wet(track)
    if wet is not None:  # where it rains, the wet law (as TwinModel.mu_field)
        here = wet[first:end]
        mu[here] = friction_mu(per_m[here], kernel.friction_wet)
    return mu


def _aged_rail(model: TwinModel, track: str, rail: str, time_ns: int, *, tor: bool) -> FloatArray:
    """A copy of one rail's gauge-face (or top-of-rail) mg per segment, aged to ``time_ns``."""
    rails = [np.array(model.rail_mg(track, r)) for r in RAILS]
    tors = [np.array(model.tor_mg[(track, r)]) for r in RAILS]
    settle_segments([*rails, *tors], model.climate[track], time_ns, model.line.params)
    index = RAILS.index(rail)
    return tors[index] if tor else rails[index]
