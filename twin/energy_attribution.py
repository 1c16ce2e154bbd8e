"""An on-board energy reading over a section, its ``P_rest`` and where the twin says it goes.

The thesis (seed 001 §5.3, eq. 13-17; ``twin.energy``) turns what a train measures on board
over a stretch of track into ``P_rest = P_tot - P_kin - P_pot - P_drag`` (W), "dissipated in
the wheel/rail contact, the bearings, the gears, the dampers, and the engines", and assumes
"the largest part should be dissipated in the wheel rail contact" and that only the contact
part changes with lubrication. This module

- computes ``P_rest`` of a reading and its standard deviation (``rest_power``);
- computes the twin's frictional energy of that train's contact on the section at the twin's
  current friction fields: every wheel's flange on the published gauge-face field
  (``TwinModel.mu_field``) and every wheel's tread on the published top-of-rail field
  (``TwinModel.adhesion_field``), ``E_i = sum_w mu_i q[w, i]`` with ``q`` the contact
  estimate at mu = 1 (``twin.contact``, ``twin.tread``), as ``tests/twin/test_tread_thesis.py``
  computes curve 4's; over the section's segments weighted by their overlap with it, so the
  result does not depend on dx;
- attributes ``P_rest`` to the section's curves in proportion to that energy
  (``attribute_energy``): the thesis' assumption that ``P_rest`` is contact dissipation,
  spread where the twin says the contact dissipates. A lubrication engineer sees which curve
  the energy goes to.

The twin's PREDICTION of ``P_rest``: ``baseline_w + contact_w``. ``contact_w`` is the twin's
contact power (its energy over the section divided by the reading's time on it,
``(to_m - from_m) / mean_speed_m_s``). The twin cannot predict rolling resistance beyond its
contact estimate, bearings, gears, dampers, traction-chain losses: a train-specific
``baseline_w`` (W) it has to be given, e.g. ``baseline_from_dry_run`` of a reading taken on
dry rail (assumption: the baseline is the same in every run of that train over that section,
the thesis' "all these powers depend only on the vehicle"). Without one, ``predicted_w`` is
None and only the predicted change against the train's dry run (``predicted_change_w``) can
be compared with a measured change. The twin's contact power change is about 0.44 of the
thesis' ``P_rest`` change on curve 4 (docs/model.md, energy section): residuals of this
prediction are expected to be biased that way.
"""

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np
import numpy.typing as npt

from schemas.parameters import DragParameters
from twin.contact import PassageContact
from twin.energy import PowerDecomposition, decompose_power
from twin.geometry import RAILS, TrackGeometry
from twin.line_model import LineModel

FloatArray = npt.NDArray[np.float64]
Direction = Literal["forward", "reverse"]

TANGENT = "tangent"
"""Key of ``per_curve_w`` / ``shares`` for the section's segments outside every curve."""

REST_SIGMA_SHARE_OF_TOTAL = 0.02
"""Standard deviation of ``P_rest`` as a share of ``|P_tot|`` when a reading gives none (-).

Assumption, no measured figure: the thesis reports one run per condition (of two made) and no
spread. 2 % of ``P_tot`` (16 kW of the thesis' 813 kW) is larger than the post-HLK drop of
11 kW: one on-board reading alone is a weak measurement of the contact."""


class EnergyReadingLike(Protocol):
    """The fields of an on-board energy reading (H40's ``schemas.measurements.EnergyReading``).

    Any object with these attributes will do; ``SectionEnergy`` is a plain one.
    """

    @property
    def track(self) -> str:
        """Track id."""

    @property
    def from_m(self) -> float:
        """Start of the section (m, track chainage)."""

    @property
    def to_m(self) -> float:
        """End of the section (m, track chainage), > ``from_m``."""

    @property
    def mass_kg(self) -> float:
        """Train mass (kg), thesis eq. 14-15."""

    @property
    def mean_speed_m_s(self) -> float:
        """Mean speed over the section (m/s)."""

    @property
    def acceleration_m_s2(self) -> float:
        """Mean acceleration (m/s², signed), thesis eq. 14."""

    @property
    def gradient(self) -> float:
        """Rise per metre in the direction of travel (-), thesis eq. 15."""

    @property
    def frontal_area_m2(self) -> float:
        """Frontal area (m²), thesis eq. 16."""

    @property
    def catenary_voltage_v(self) -> float:
        """Catenary voltage (V), thesis eq. 13."""

    @property
    def current_a(self) -> float | None:
        """Current drawn (A), thesis eq. 13; None when ``power_w`` is given."""

    @property
    def power_w(self) -> float | None:
        """Electric power drawn (W); None when ``current_a`` is given."""

    @property
    def p_rest_sigma_w(self) -> float | None:
        """Standard deviation of ``P_rest`` (W), if the reading states one."""

    @property
    def train_id(self) -> str:
        """The train (and so its passage) the reading belongs to."""


if TYPE_CHECKING:
    from schemas.measurements import EnergyReading

    def _bus_reading_fits(reading: EnergyReading) -> "EnergyReadingLike":
        """The measurement topic's reading has every field used here (checked by mypy)."""
        return reading


@dataclass(frozen=True)
class SectionEnergy:
    """An on-board energy reading as plain fields (what ``EnergyReadingLike`` asks for)."""

    track: str
    from_m: float
    to_m: float
    mass_kg: float
    mean_speed_m_s: float
    frontal_area_m2: float
    catenary_voltage_v: float
    train_id: str
    current_a: float | None = None
    power_w: float | None = None
    acceleration_m_s2: float = 0.0
    gradient: float = 0.0
    p_rest_sigma_w: float | None = None


class FrictionFields(Protocol):
    """Published friction fields per rail (``TwinModel`` is one; ``GivenFields`` another)."""

    def mu_field(self, track: str, rail: str) -> FloatArray:
        """Gauge-face mu per segment (-, track order)."""

    def adhesion_field(self, track: str, rail: str) -> FloatArray:
        """Top-of-rail mu per segment (-, track order)."""


@dataclass(frozen=True)
class GivenFields:
    """Friction fields given per (track, rail), or one uniform value (e.g. a dry run)."""

    gauge_face: Mapping[tuple[str, str], FloatArray] | float
    top_of_rail: Mapping[tuple[str, str], FloatArray] | float
    n_segments: Mapping[str, int]

    def mu_field(self, track: str, rail: str) -> FloatArray:
        """Gauge-face mu per segment (-, track order)."""
        return self._field(self.gauge_face, track, rail)

    def adhesion_field(self, track: str, rail: str) -> FloatArray:
        """Top-of-rail mu per segment (-, track order)."""
        return self._field(self.top_of_rail, track, rail)

    def _field(
        self, values: Mapping[tuple[str, str], FloatArray] | float, track: str, rail: str
    ) -> FloatArray:
        if isinstance(values, float | int):
            return np.full(self.n_segments[track], float(values))
        return np.asarray(values[(track, rail)], dtype=np.float64)


def dry_fields(line: LineModel) -> GivenFields:
    """The line's dry friction fields: ``mu_dry`` of the flange and of the top of rail."""
    return GivenFields(
        line.params.transport.mu_dry, line.params.top_of_rail.mu_dry,
        {track: g.n_segments for track, g in line.geometry.items()},
    )


@dataclass(frozen=True)
class EnergyAttribution:
    """``P_rest`` of one reading and where the twin says it goes (W unless stated).

    ``per_curve_w``: the attributed power (``p_rest_w - baseline_w``, all of ``p_rest_w``
    without a baseline) split over the section's curves in proportion to the twin's contact
    energy there, the section's segments outside every curve under ``TANGENT``; sums to the
    attributed power. ``shares``: the same proportions (-), summing to 1 (all 0 when the twin
    sees no contact energy). ``contact_w``: the twin's contact power at the given fields,
    ``dry_contact_w`` at the dry fields; ``predicted_change_w = contact_w - dry_contact_w``.
    ``predicted_w = baseline_w + contact_w`` and ``residual_w = p_rest_w - predicted_w``, None
    without a baseline.
    """

    passage_train_id: str
    track: str
    from_m: float
    to_m: float
    duration_s: float
    decomposition: PowerDecomposition
    p_rest_w: float
    sigma_w: float
    contact_w: float
    dry_contact_w: float
    baseline_w: float | None
    per_curve_w: dict[str, float]
    shares: dict[str, float]

    @property
    def predicted_change_w(self) -> float:
        """The twin's contact power against the same train's dry run (W, <= 0 when greased)."""
        return self.contact_w - self.dry_contact_w

    @property
    def predicted_w(self) -> float | None:
        """The twin's prediction of ``P_rest`` (W): baseline plus contact power."""
        return None if self.baseline_w is None else self.baseline_w + self.contact_w

    @property
    def residual_w(self) -> float | None:
        """Measured minus predicted ``P_rest`` (W)."""
        predicted = self.predicted_w
        return None if predicted is None else self.p_rest_w - predicted

    @property
    def normalised_residual(self) -> float | None:
        """``residual_w / sigma_w`` (-)."""
        residual = self.residual_w
        return None if residual is None else residual / self.sigma_w


def rest_power(
    reading: EnergyReadingLike,
    drag: DragParameters | None = None,
    *,
    sigma_share_of_total: float = REST_SIGMA_SHARE_OF_TOTAL,
    gravity_m_s2: float = 9.81,
) -> tuple[PowerDecomposition, float]:
    """Thesis eq. 13-17 on one reading: its decomposition (one sample) and ``sigma`` of P_rest (W).

    ``P_tot`` is ``power_w`` when given, else ``current_a * catenary_voltage_v``. ``sigma`` is
    the reading's ``p_rest_sigma_w``, else ``sigma_share_of_total * |P_tot|`` (assumption,
    ``REST_SIGMA_SHARE_OF_TOTAL``).
    """
    _check_reading(reading)
    if reading.power_w is not None:
        current, voltage = reading.power_w, 1.0
    else:
        assert reading.current_a is not None  # _check_reading: exactly one is given
        current, voltage = reading.current_a, reading.catenary_voltage_v
    decomposition = decompose_power(
        [current], [voltage], [reading.mean_speed_m_s], [reading.acceleration_m_s2],
        [reading.gradient], reading.mass_kg, reading.frontal_area_m2,
        drag or DragParameters(), gravity_m_s2,
    )
    if reading.p_rest_sigma_w is not None:
        sigma = float(reading.p_rest_sigma_w)
    else:
        sigma = sigma_share_of_total * abs(float(decomposition.total_w[0]))
    return decomposition, sigma


def section_weights(geometry: TrackGeometry, from_m: float, to_m: float) -> FloatArray:
    """Share of every segment inside ``[from_m, to_m]`` (-, track order; 1 inside, 0 outside).

    A section edge inside a segment counts the segment by its overlap, so sums over the
    section do not depend on where the segment edges fall.
    """
    if not (0.0 <= from_m < to_m <= geometry.length_m + 1e-9):
        raise ValueError(
            f"section {from_m}..{to_m} m of track {geometry.track_id} must satisfy "
            f"0 <= from_m < to_m <= {geometry.length_m} m (the track's length)"
        )
    lo = np.arange(geometry.n_segments) * geometry.dx_m
    overlap = np.minimum(lo + geometry.dx_m, to_m) - np.maximum(lo, from_m)
    return np.asarray(np.clip(overlap / geometry.dx_m, 0.0, 1.0), dtype=np.float64)


def contact_energy_j(contact: PassageContact, fields: FrictionFields) -> FloatArray:
    """The passage's frictional energy per segment at the given fields (J, track order).

    Flange: ``sum_w mu_field[i] q_max[w, i]`` on both rails; tread: ``sum_w adhesion_field[i]
    q_tor[w, i]`` on both rails. The published fields are what a clean flange or tread meets:
    the lubricant a wheel carries from upstream is not counted (the kernel counts it), so this
    is an estimate of the passage's energy, exact on dry or uniformly greased rail.
    """
    track = contact.track_id
    total: FloatArray | None = None
    for rail in RAILS:
        flange = np.sum(contact.rails[rail].q_max_j, axis=0)
        tread = contact.tread[rail].q_sum_j if rail in contact.tread else np.zeros_like(flange)
        if contact.reverse:  # columns are in travel order
            flange, tread = flange[::-1], tread[::-1]
        part = fields.mu_field(track, rail) * flange + fields.adhesion_field(track, rail) * tread
        total = part if total is None else total + part
    assert total is not None
    return np.asarray(total, dtype=np.float64)


def section_speed_scale(
    line: LineModel, track: str, direction: Direction, consist: str,
    from_m: float, to_m: float, mean_speed_m_s: float,
) -> float:
    """Factor on the consist's speed profile that gives ``mean_speed_m_s`` over the section (-).

    The profile's mean speed over the section is its length over the time the profile spends
    in it (dwell not counted).
    """
    geometry = line.geometry[track]
    nominal = line.contact(track, direction, consist)
    speed = nominal.speed.speed_m_s[::-1] if nominal.reverse else nominal.speed.speed_m_s
    weights = section_weights(geometry, from_m, to_m)
    time_s = float(np.sum(weights * geometry.dx_m / speed))
    return mean_speed_m_s * time_s / (to_m - from_m)


def attribute_energy(
    line: LineModel,
    fields: FrictionFields,
    reading: EnergyReadingLike,
    *,
    consist: str,
    direction: Direction = "forward",
    baseline_w: float | None = None,
    drag: DragParameters | None = None,
    sigma_share_of_total: float = REST_SIGMA_SHARE_OF_TOTAL,
) -> EnergyAttribution:
    """``P_rest`` of ``reading`` with its sigma, the twin's prediction and the per-curve split.

    ``fields``: the twin's friction fields (a ``TwinModel`` as of the reading's time, or
    ``GivenFields``); ``consist`` and ``direction``: the passage the reading belongs to (its
    ``train_id``). The contact is the consist's at its speed profile scaled to the reading's
    mean speed over the section (``section_speed_scale``, cached in bins of
    ``twin.line_model.SPEED_BIN``). Raises ValueError with what was wrong on a reading that
    does not fit the line.
    """
    if reading.track not in line.geometry:
        raise ValueError(
            f"energy reading: unknown track {reading.track!r}, expected one of "
            f"{sorted(line.geometry)}"
        )
    known = sorted(c.id for c in line.config.consists)
    if consist not in known:
        raise ValueError(f"energy reading: unknown consist {consist!r}, expected one of {known}")
    if direction not in ("forward", "reverse"):
        raise ValueError(f"energy reading: direction {direction!r} must be 'forward' or 'reverse'")
    geometry = line.geometry[reading.track]
    decomposition, sigma = rest_power(reading, drag, sigma_share_of_total=sigma_share_of_total)
    weights = section_weights(geometry, reading.from_m, reading.to_m)
    scale = section_speed_scale(
        line, reading.track, direction, consist, reading.from_m, reading.to_m,
        reading.mean_speed_m_s,
    )
    if not (math.isfinite(scale) and 0.05 <= scale <= 3.0):
        raise ValueError(
            f"energy reading: mean speed {reading.mean_speed_m_s} m/s is not within 0.05..3 "
            f"times the speed profile's over the section"
        )
    contact = line.contact(reading.track, direction, consist, scale)
    duration_s = (reading.to_m - reading.from_m) / reading.mean_speed_m_s
    energy = weights * contact_energy_j(contact, fields)
    dry_energy = weights * contact_energy_j(contact, dry_fields(line))
    per_curve_j = _per_curve(geometry, energy)
    total_j = float(np.sum(energy))
    p_rest = float(decomposition.rest_w[0])
    attributed = p_rest - (0.0 if baseline_w is None else baseline_w)
    shares = {key: (e / total_j if total_j > 0.0 else 0.0) for key, e in per_curve_j.items()}
    return EnergyAttribution(
        passage_train_id=reading.train_id,
        track=reading.track,
        from_m=reading.from_m,
        to_m=reading.to_m,
        duration_s=duration_s,
        decomposition=decomposition,
        p_rest_w=p_rest,
        sigma_w=sigma,
        contact_w=total_j / duration_s,
        dry_contact_w=float(np.sum(dry_energy)) / duration_s,
        baseline_w=baseline_w,
        per_curve_w={key: share * attributed for key, share in shares.items()},
        shares=shares,
    )


def baseline_from_dry_run(dry: EnergyAttribution) -> float:
    """The train's baseline (W): ``P_rest`` of a dry-rail reading less the twin's dry contact.

    Pass the attribution of a reading taken on dry rail (``fields = dry_fields(line)``): what
    the twin cannot model of that train on that section, assumed the same in its other runs.
    """
    return dry.p_rest_w - dry.dry_contact_w


def _per_curve(geometry: TrackGeometry, energy: FloatArray) -> dict[str, float]:
    """``energy`` summed per curve of the section (curves it touches), the rest as TANGENT."""
    out: dict[str, float] = {}
    in_curve = np.zeros(energy.shape[0], dtype=bool)
    for curve in geometry.curves:
        span = slice(curve.first_segment, curve.end_segment)
        in_curve[span] = True
        if np.any(energy[span] > 0.0):
            out[curve.id] = float(np.sum(energy[span]))
    outside = float(np.sum(energy[~in_curve]))
    if outside > 0.0:
        out[TANGENT] = outside
    return out


def _check_reading(reading: EnergyReadingLike) -> None:
    """Raise ValueError saying what is wrong with the reading's numbers."""
    given = [name for name in ("current_a", "power_w") if getattr(reading, name) is not None]
    if len(given) != 1:
        raise ValueError(
            f"energy reading: give exactly one of current_a or power_w, got {given or 'neither'}"
        )
    checks = {
        "mass_kg": reading.mass_kg > 0.0,
        "mean_speed_m_s": reading.mean_speed_m_s > 0.0,
        "frontal_area_m2": reading.frontal_area_m2 > 0.0,
        "catenary_voltage_v": reading.catenary_voltage_v > 0.0,
    }
    for name, ok in checks.items():
        value = getattr(reading, name)
        if not (math.isfinite(value) and ok):
            raise ValueError(f"energy reading: {name} must be finite and > 0, got {value}")
    for name in ("acceleration_m_s2", "gradient", *given):
        value = getattr(reading, name)
        if not math.isfinite(value):
            raise ValueError(f"energy reading: {name} must be finite, got {value}")
    if reading.p_rest_sigma_w is not None and not (
        math.isfinite(reading.p_rest_sigma_w) and reading.p_rest_sigma_w > 0.0
    ):
        raise ValueError(
            f"energy reading: p_rest_sigma_w must be finite and > 0, got {reading.p_rest_sigma_w}"
        )
