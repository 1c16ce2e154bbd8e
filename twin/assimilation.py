"""A reading corrects the twin: the ensemble update (``twin.enkf``) applied to a model.

``assimilate(model, reading)`` at a measurement item (the handler's single place,
``services.core.handler``): the track is settled to the reading's time (twin and members),
each member predicts the reading with its own friction law on its own rail (the observation
operator of ``twin.observation``, same segments and overlap weights), the members of that
rail are updated by the localised square-root filter inside ``2c`` of the reading, clipped
at 0 mg, and the deterministic rail is shifted by the analysis mean increment (clipped at
0 mg). What that adds or removes is booked in the track's ledger (and its zones') as the
loss cause ``assimilated`` (negative: grease the reading added), so the mass balance holds.

Assimilated: friction readings (mu, sigma) and inspections that give a film (g/m, or a film
class: the band's centre and width), of the gauge face and of the top of rail. Not
assimilated: seen / not seen findings (a 0/1 value the filter's Gaussian update fits badly),
energy readings, and top-of-rail readings where the members carry no top of rail
(``EnsembleParameters.tor_members`` off).

A top-of-rail reading (``assimilate_tor``) is the same update on the members' own top of rail
(``twin.tor_members``): each member predicts the adhesion mu with its own top-of-rail law on
its own product (as ``twin.observation`` does for the twin), the members of that rail's top
of rail are updated in ``u = exp(-c v)`` at the twin's top-of-rail c, the deterministic top of
rail is shifted by the analysis mean increment and the shift booked in its top-of-rail ledger
(``TwinModel.shift_tor``). The gauge face, its members and the parameters do not move.

The same reading updates the parameters of the track's members, slowly (state-parameter
augmentation, ``twin.enkf.update_parameters``: damped gain, spread relaxed and floored,
bounded), from the same prior predictions: the members' next passages run at them, and so does
the deterministic twin of that track (``TwinModel.kernel_params``, the config's values moved by
the members' mean shift, ``Ensemble.corrected_transport``). The estimate is published
(``Ensemble.parameter_estimate``) for an operator to paste, as calibrate's.
"""

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.measurements import FrictionReading, Inspection
from twin.enkf import distance_to_reading, gaspari_cohn, update_members, update_parameters
from twin.ensemble import PERTURBED
from twin.friction import friction_mu, tor_law
from twin.model import TwinModel
from twin.observation import MG_PER_G, Reading, observe, reading_segments

FloatArray = npt.NDArray[np.float64]
ASSIMILATED = "assimilated"
"""Ledger cause of what the analysis removed from a rail (negative: what it added), mg."""


@dataclass(frozen=True)
class Analysis:
    """What one reading's update did on its rail."""

    track: str
    rail: str
    first_segment: int  # the updated window [first, end) of the rail's segments
    end_segment: int
    prior_mean: float  # the members' mean prediction of the reading before the update
    posterior_mean: float  # after it
    prior_std: float  # the members' spread of that prediction (sd) before and after
    posterior_std: float
    added_mg: float  # to the deterministic rail (negative: removed)
    parameters_moved: bool = False  # whether the members' parameters changed


@dataclass(frozen=True)
class VisibleLubricant:
    """The state the filter updates: ``u = exp(-c v)``, v a segment's lubricant per metre.

    The friction law is linear in ``u`` (``mu = mu_lub + (mu_dry - mu_lub) u``, seed 000
    eq. (1); exactly so at the line's c, nearly at a member's), so the update of a linear
    Gaussian filter fits it, where in mg it does not: shrinking the members' deviations in mg
    greases the dry members far more than it dries the saturated ones (the mean mu moves away
    from the reading). A Gaussian anamorphosis of the state (Simon & Bertino 2009, Ocean Sci.
    5:495). ``u`` in (0, 1] maps back to v >= 0; ``backward`` keeps ``u`` at or above the
    value of ``max(v, saturation)`` of the state it came from, so an update never puts more
    grease on a segment than it had or than saturates its contact (which no reading can see).
    """

    c_per_mg: float  # the line's (m/mg)
    per_m: float  # 1 m / dx
    saturation_mg_per_m: float  # the line's law: above it mu is exactly mu_lub

    @classmethod
    def of(cls, model: TwinModel, track: str) -> "VisibleLubricant":
        """The transform at the track's friction law (the deterministic twin's) and dx."""
        kernel = model.kernel_params(track)
        return cls(kernel.friction.c_per_mg, kernel.per_m, kernel.friction.saturation_mg)

    def forward(self, mg: FloatArray) -> FloatArray:
        """``exp(-c v)`` of rail lubricant ``mg`` per segment."""
        return np.asarray(np.exp(-self.c_per_mg * mg * self.per_m), dtype=np.float64)

    def backward(self, u: FloatArray, mg_before: FloatArray) -> FloatArray:
        """Lubricant per segment (mg) of ``u``, clipped to ``[u(max(v, saturation)), 1]``."""
        ceiling = np.maximum(mg_before * self.per_m, self.saturation_mg_per_m)
        clipped = np.clip(u, np.exp(-self.c_per_mg * ceiling), 1.0)
        return np.asarray(-np.log(clipped) / self.c_per_mg / self.per_m, dtype=np.float64)


def assimilable(reading: Reading) -> bool:
    """Whether the ensemble update uses this reading (the module's docstring says which).

    A top-of-rail reading needs the members' top of rail too (``assimilate`` checks it).
    """
    return isinstance(reading, FrictionReading) or (
        isinstance(reading, Inspection) and reading.lubricant_seen is None
    )


def member_predictions(model: TwinModel, reading: Reading, states: FloatArray) -> FloatArray:
    """Each member's value of the reading's quantity from ``states`` (members x segments)."""
    ensemble = model.ensemble
    assert ensemble is not None
    first, weights = reading_segments(model, reading)
    end = first + len(weights)
    per_m = states[:, first:end] * model._kernel_params.per_m  # mg/m
    if isinstance(reading, Inspection):
        values = per_m / MG_PER_G
    else:
        wet = model.wet(reading.track)
        here = None if wet is None else wet[first:end]
        values = np.empty_like(per_m)
        for m, member in enumerate(ensemble.members_of(reading.track)):
            values[m] = friction_mu(per_m[m], member.kernel.friction)
            if here is not None and here.any():  # where it rains, the wet law (mu_field)
                values[m, here] = friction_mu(per_m[m, here], member.kernel.friction_wet)
    return np.asarray(values @ weights / weights.sum(), dtype=np.float64)


def reading_slice(model: TwinModel, reading: Reading) -> slice:
    """The segments a reading covers (``twin.observation.reading_segments``)."""
    first, weights = reading_segments(model, reading)
    return slice(first, first + len(weights))


def assimilate(model: TwinModel, reading: Reading) -> Analysis | None:
    """Update ``model``'s members and rail by one reading; None where nothing is updated.

    Nothing without an ensemble, for a reading ``assimilable`` refuses, or where the
    members do not differ in their prediction or in their state on the reading's segments
    (a rail dry in every member: the prediction's spread is then the parameters' alone, and
    the state cannot be told apart; the parameters are not updated here). So a reading of
    grease where no member has any cannot put it there: a limit of an ensemble of rail
    states (docs/model.md).
    """
    ensemble = model.ensemble
    if ensemble is None or ensemble.size < 2 or not assimilable(reading):
        return None
    if reading.interface == "top_of_rail":
        return assimilate_tor(model, reading)
    track, rail = reading.track, reading.rail
    states = ensemble.rail_mg[(track, rail)]
    # ageing scales every member alike, so whether they differ is known before settling
    if not np.ptp(states[:, reading_slice(model, reading)], axis=0).max() > 0.0:
        return None  # every member holds the same there (a dry rail): nothing to tell apart
    model.settle(track, reading.time_ns)  # the state the reading met, twin and members
    ensemble.flush()  # the members' settling is queued: their prediction is of the aged state
    observation = observe(reading)
    predicted = member_predictions(model, reading, states)
    if not np.ptp(predicted) > 0.0:
        return None
    geometry = model.line.geometry[track]
    low = reading.chainage_m if reading.chainage_m is not None else reading.from_m
    high = reading.chainage_m if reading.chainage_m is not None else reading.to_m
    assert low is not None and high is not None  # the schema's rule: a point or a span
    half_width = model.line.params.ensemble.localisation_radius_m
    # the window where the localisation is not 0: within 2c of the reading
    first = max(0, int(np.floor((low - 2.0 * half_width) / geometry.dx_m)))
    end = min(geometry.n_segments, int(np.ceil((high + 2.0 * half_width) / geometry.dx_m)))
    rho = gaspari_cohn(distance_to_reading(geometry.centres_m[first:end], low, high), half_width)
    moved = rho > 0.0
    to_visible = VisibleLubricant.of(model, track)
    window = states[:, first:end]
    visible = to_visible.forward(window)
    analysis = update_members(visible, predicted, observation.measured, observation.sigma, rho)
    increment = analysis.mean(axis=0) - visible.mean(axis=0)
    updated = to_visible.backward(analysis, window)
    window[:, moved] = updated[:, moved]  # beyond 2c: the members stay, bit for bit
    det = model.rail_mg(track, rail)[first:end]
    det_new = to_visible.backward(to_visible.forward(det) + increment, det)
    shift = np.where(moved, det_new - det, 0.0)
    added = model.shift_rail(track, rail, first, shift, ASSIMILATED)
    moved_parameters = update_track_parameters(model, track, predicted, observation.measured,
                                               observation.sigma)
    after = member_predictions(model, reading, states)
    return Analysis(
        track, rail, first, end, float(predicted.mean()), float(after.mean()),
        float(predicted.std(ddof=1)), float(after.std(ddof=1)), added, moved_parameters,
    )


def parameter_floor(model: TwinModel) -> FloatArray:
    """The least spread (sd of the normals) of each parameter: the floor share of the prior's."""
    ensemble = model.ensemble
    assert ensemble is not None
    prior = ensemble.normals.std(axis=0, ddof=1) if ensemble.size > 1 else np.zeros(5)
    return np.asarray(ensemble.params.parameter_spread_floor * prior, dtype=np.float64)


def update_track_parameters(
    model: TwinModel, track: str, predicted: FloatArray, measured: float, sigma: float
) -> bool:
    """The reading's update of ``track``'s members' parameters; whether they moved."""
    ensemble = model.ensemble
    assert ensemble is not None
    params = ensemble.params
    if not params.parameter_gain > 0.0:
        return False
    before = ensemble.track_normals[track]
    low, high = ensemble.bounds
    kept = [name not in params.parameters_updated for name in PERTURBED]
    low, high = np.where(kept, 0.0, low), np.where(kept, 0.0, high)  # low == high: kept
    after = update_parameters(
        before, predicted, measured, sigma, gain=params.parameter_gain,
        relaxation=params.parameter_relaxation, floor=parameter_floor(model), low=low, high=high,
    )
    if np.array_equal(after, before):
        return False
    ensemble.set_track_normals(track, after)
    return True


def tor_visible(model: TwinModel) -> VisibleLubricant:
    """The transform of the top of rail: at the twin's top-of-rail law (c, saturation) and dx."""
    law = tor_law(model.line.params.top_of_rail)
    return VisibleLubricant(law.c_per_mg, model._kernel_params.per_m, law.saturation_mg)


def member_tor_predictions(model: TwinModel, reading: Reading, states: FloatArray) -> FloatArray:
    """Each member's value of a top-of-rail reading from its top of rail ``states``.

    Adhesion mu with the member's own top-of-rail law (``twin.tor_members``), or a film in
    g/m, weighted over the reading's segments as ``twin.observation`` weights the twin's.
    """
    ensemble = model.ensemble
    assert ensemble is not None and ensemble.tor is not None
    first, weights = reading_segments(model, reading)
    per_m = states[:, first:first + len(weights)] * model._kernel_params.per_m  # mg/m
    if isinstance(reading, Inspection):
        values = per_m / MG_PER_G
    else:
        values = np.empty_like(per_m)
        for m, member in enumerate(ensemble.tor.members):
            values[m] = friction_mu(per_m[m], member.law)
    return np.asarray(values @ weights / weights.sum(), dtype=np.float64)


def assimilate_tor(model: TwinModel, reading: Reading) -> Analysis | None:
    """Update the members' top of rail and the twin's by one top-of-rail reading (``assimilate``).

    None without members' top of rail, or where the members do not differ there (a top of rail
    clean in every member: no product to tell apart, none can be put there).
    """
    ensemble = model.ensemble
    assert ensemble is not None
    if ensemble.tor is None:
        return None
    track, rail = reading.track, reading.rail
    window_of_reading = reading_slice(model, reading)
    if not np.ptp(ensemble.tor_mg[(track, rail)][:, window_of_reading], axis=0).max() > 0.0:
        return None
    model.settle(track, reading.time_ns)  # the state the reading met, twin and members
    states = ensemble.tor_mg[(track, rail)]  # brought up to the reading's time (flush)
    observation = observe(reading)
    predicted = member_tor_predictions(model, reading, states)
    if not np.ptp(predicted) > 0.0:
        return None
    first, end, rho = localisation(model, reading)
    moved = rho > 0.0
    to_visible = tor_visible(model)
    window = states[:, first:end]
    visible = to_visible.forward(window)
    analysis = update_members(visible, predicted, observation.measured, observation.sigma, rho)
    increment = analysis.mean(axis=0) - visible.mean(axis=0)
    updated = to_visible.backward(analysis, window)
    window[:, moved] = updated[:, moved]
    if window.any():
        ensemble.tor.wet.add((track, rail))
    det = model.tor_mg[(track, rail)][first:end]
    det_new = to_visible.backward(to_visible.forward(det) + increment, det)
    shift = np.where(moved, det_new - det, 0.0)
    added = model.shift_tor(track, rail, first, shift, ASSIMILATED)
    after = member_tor_predictions(model, reading, states)
    return Analysis(
        track, rail, first, end, float(predicted.mean()), float(after.mean()),
        float(predicted.std(ddof=1)), float(after.std(ddof=1)), added, False,
    )


def localisation(model: TwinModel, reading: Reading) -> tuple[int, int, FloatArray]:
    """(first, end, rho): the window within 2c of the reading and its Gaspari-Cohn weights."""
    geometry = model.line.geometry[reading.track]
    low = reading.chainage_m if reading.chainage_m is not None else reading.from_m
    high = reading.chainage_m if reading.chainage_m is not None else reading.to_m
    assert low is not None and high is not None  # the schema's rule: a point or a span
    half_width = model.line.params.ensemble.localisation_radius_m
    first = max(0, int(np.floor((low - 2.0 * half_width) / geometry.dx_m)))
    end = min(geometry.n_segments, int(np.ceil((high + 2.0 * half_width) / geometry.dx_m)))
    rho = gaspari_cohn(distance_to_reading(geometry.centres_m[first:end], low, high), half_width)
    return first, end, rho
