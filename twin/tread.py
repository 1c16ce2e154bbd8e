"""The tread's frictional energy at mu = 1, ``q_tor_j[w, i]`` (docs/model.md, Top of rail).

Every wheel of the consist rolls on the top of its rail on every segment, flange contact or
not. As for the flange (``twin.contact``: ``q_max = N_f s_f dx``), the frictional work over a
segment is the tangential force times the creepage times dx, the tangential force taken at
full slip (``mu W``), so ``E = mu q_tor`` with

    q_tor[w, i] = W_w gamma[w, i] dx                                   (J)

- ``W_w = m_axle g / 2`` (N): half the axle load. The estimator has no car-body centre-of-
  gravity height, so no curve load transfer (assumption: equal wheel loads).
- ``gamma = sqrt((xi_x)² + xi_y²)`` (-), the creepage magnitude, from
  - curving, longitudinal: ``xi_c = max(0, b |kappa| - dr / (2 r0))`` — the outer tread
    must roll ``b |kappa|`` further per metre than the track centre and the inner one as much
    less (``b`` half the contact spacing, ``ContactParameters.contact_spacing_m / 2``); the
    rolling-radius difference ``dr`` (``TopOfRailParameters.rolling_radius_difference_m``)
    takes up ``dr / (2 r0)`` of it; ``+xi_c`` on the outer rail, ``-xi_c`` on the inner;
  - traction and braking: ``xi_t = T / f11`` with ``T = m_axle a / 2`` the wheel's share of
    the force that accelerates its axle's mass (``a = v dv/ds`` from the speed profile, signed:
    braking < 0; every axle taken as braked and motored alike — a simplification: the
    consists do not say which axles are motored) and ``f11`` a linear Kalker creep
    coefficient (``longitudinal_creep_coefficient_n``; a linear law because creep forces this
    small, ``T << mu W``, sit in its linear range);
  - ``xi_x = ±xi_c + xi_t`` (signed sum: traction adds to one tread's curving creep and takes
    from the other's);
  - lateral: ``xi_y = psi = a_w |kappa|`` for the leading axle of each bogie (the estimator's
    angle of attack, ``twin.contact``), 0 for the other axles (assumption: a trailing axle
    runs close to radial in a rigid bogie).

The full-slip force over-counts where the tread contact is partly in adhesion (creep force
``f11 xi < mu W``): an upper bound, the flange model's convention, which keeps E linear in mu.
Each wheel's tread contact area on the rail crown (``area_mm2``, Hertz under its load,
``twin.hertz.tread_contact_area_mm2``) is the ``A`` of the tread's wear index ``E / (dx A)``.
Rows are every wheelset of the consist front to back in the direction of travel, columns
segments in travel order (column 0 met first).
"""

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.consist import Consist
from schemas.parameters import ContactParameters, TopOfRailParameters
from twin.geometry import RAILS, TrackGeometry
from twin.hertz import tread_contact_area_mm2
from twin.jit import jit
from twin.speed import SpeedProfile

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class TreadWheelset:
    """One wheelset of the consist, in the direction of travel."""

    car: int  # index of the car in the consist's own (front-to-back) order
    bogie: int  # index of the bogie within the car, in the consist's order
    offset_m: float  # distance behind the front of the train in the direction of travel
    axle_mass_kg: float
    semi_wheelbase_m: float
    wheel_radius_m: float
    leading: bool  # the leading axle of its bogie in the direction of travel


def tread_wheelsets(consist: Consist, *, reverse: bool = False) -> list[TreadWheelset]:
    """Every wheelset of the consist, front of the train first (``reverse``: run the other way).

    A bogie's axles are evenly spaced over its wheelbase about the bogie centre.
    """
    wheelsets: list[TreadWheelset] = []
    front = 0.0
    cars = list(enumerate(consist.cars))
    if reverse:
        cars.reverse()
    for car_index, car in cars:
        bogies = list(enumerate(car.bogie_centres_m))
        if reverse:
            bogies = [(b, car.length_m - pos) for b, pos in reversed(bogies)]
        n = car.axles_per_bogie
        a = car.semi_wheelbase_m
        for bogie_index, centre in bogies:
            for j in range(n):
                pos = centre if n == 1 else centre - a + 2.0 * a * j / (n - 1)
                wheelsets.append(
                    TreadWheelset(
                        car=car_index, bogie=bogie_index, offset_m=front + pos,
                        axle_mass_kg=car.mass_t * 1000.0 / car.axle_count,
                        semi_wheelbase_m=a, wheel_radius_m=car.wheel_radius_m,
                        leading=j == 0,
                    )
                )
        front += car.length_m
    return wheelsets


@dataclass(frozen=True)
class TreadContact:
    """The tread contact of one rail for one passage type, arrays wheels × segments."""

    q_tor_j: FloatArray
    """Frictional energy per wheel and segment at mu = 1 (J): ``W gamma dx``."""
    q_sum_j: FloatArray
    """``q_tor_j`` summed over wheels per segment (J): the kernel's dry energy is
    ``mu_dry q_sum_j`` without stepping."""
    wheel_load_n: FloatArray
    """Normal load of each wheel on this rail (N), per row."""
    area_mm2: FloatArray
    """Hertz contact area of each wheel's tread on the rail crown (mm²), per row; 0 where
    none is known (then the tread's wear is not computed)."""

    @classmethod
    def build(
        cls, q_tor_j: FloatArray, wheel_load_n: FloatArray, area_mm2: FloatArray | None = None
    ) -> "TreadContact":
        """Assemble from ``q_tor_j`` (checked: finite, >= 0), deriving ``q_sum_j``."""
        q = np.ascontiguousarray(q_tor_j, dtype=np.float64)
        if q.ndim != 2 or not np.all(np.isfinite(q)) or np.any(q < 0.0):
            raise ValueError("q_tor_j must be a finite non-negative wheels × segments array (J)")
        area = np.zeros(q.shape[0]) if area_mm2 is None else np.asarray(area_mm2, np.float64)
        if area.shape != (q.shape[0],) or not np.all(np.isfinite(area)) or np.any(area < 0.0):
            raise ValueError(
                f"area_mm2 must be {q.shape[0]} finite non-negative tread areas (mm²), one per "
                f"wheel, got shape {area.shape}"
            )
        return cls(
            q, np.ascontiguousarray(q.sum(axis=0)), np.asarray(wheel_load_n, np.float64), area
        )

    @property
    def area_sum_mm2(self) -> float:
        """The wheels' tread areas summed (mm²): a segment's ``sum_w dx A_w`` over ``dx``."""
        return float(self.area_mm2.sum())

    @property
    def n_wheels(self) -> int:
        """Wheels (rows) of the consist on this rail."""
        return int(self.q_tor_j.shape[0])

    def dry_energy_j(self, mu_dry: float) -> FloatArray:
        """Frictional energy per segment of a dry passage, summed over wheels (J)."""
        return np.asarray(mu_dry * self.q_sum_j, dtype=np.float64)


def tread_contact(
    geometry: TrackGeometry,
    consist: Consist,
    speed: SpeedProfile,
    contact: ContactParameters,
    params: TopOfRailParameters,
    *,
    reverse: bool = False,
) -> dict[str, TreadContact]:
    """The tread contact of both rails (module docstring), keyed by rail."""
    wheelsets = tread_wheelsets(consist, reverse=reverse)
    kappa = np.ascontiguousarray(geometry.curvature_1_m[::-1] if reverse else geometry.curvature_1_m)
    v = np.asarray(speed.speed_m_s, dtype=np.float64)
    dx = geometry.dx_m
    accel = v * np.gradient(v, dx) if v.shape[0] > 1 else np.zeros_like(v)  # a = v dv/ds
    b = 0.5 * contact.contact_spacing_m
    shape = (len(wheelsets), geometry.n_segments)
    q = {rail: np.zeros(shape) for rail in RAILS}
    load = np.zeros(len(wheelsets))
    area = np.zeros(len(wheelsets))
    done: dict[tuple[float, float, float, bool], int] = {}  # a wheelset's inputs -> its row
    for row, ws in enumerate(wheelsets):
        same = done.setdefault((ws.axle_mass_kg, ws.wheel_radius_m, ws.semi_wheelbase_m,
                                ws.leading), row)
        if same != row:  # the same inputs give the same bits: a copy (cars of one type)
            load[row], area[row] = load[same], area[same]
            for rail in RAILS:
                q[rail][row] = q[rail][same]
            continue
        load[row] = 0.5 * ws.axle_mass_kg * contact.gravity_m_s2
        area[row] = float(tread_contact_area_mm2(load[row], contact, ws.wheel_radius_m))
        _tread_rows(
            q["right"][row], q["left"][row], kappa, accel, b,
            params.rolling_radius_difference_m / (2.0 * ws.wheel_radius_m),
            0.5 * ws.axle_mass_kg, params.longitudinal_creep_coefficient_n,
            ws.semi_wheelbase_m if ws.leading else 0.0, float(load[row]), dx,
        )
    return {rail: TreadContact.build(q[rail], load, area) for rail in RAILS}


@jit
def _tread_rows(
    right: FloatArray, left: FloatArray, kappa: FloatArray, accel: FloatArray, b: float,
    rolling_share: float, half_axle_mass_kg: float, creep_coefficient_n: float,
    semi_wheelbase_m: float, load_n: float, dx_m: float,
) -> None:
    """One wheelset's ``q_tor`` on both rails (module docstring), one segment at a time.

    The operations of the whole-array NumPy form, in its order, on each segment (the same
    bits: ``tests/twin/test_contact_curved_only.py``): ``xi_c = max(0, b |kappa| - dr / 2r0)``,
    ``xi_t = (m_axle / 2) a / f11``, ``xi_y = a_w |kappa|`` (0 for a trailing axle: its
    ``semi_wheelbase_m`` is given as 0), ``q = W sqrt(xi_x² + xi_y²) dx`` with
    ``xi_x = ±xi_c + xi_t``, + on the outer rail (kappa > 0: the right one, SPEC §1).
    """
    for i in range(kappa.shape[0]):
        k = kappa[i]
        abs_k = abs(k)
        xi_c = b * abs_k - rolling_share
        if not xi_c > 0.0:  # np.maximum(0.0, x): 0.0 unless x is larger (no NaN here)
            xi_c = 0.0
        xi_t = half_axle_mass_kg * accel[i] / creep_coefficient_n
        xi_y = semi_wheelbase_m * abs_k
        yy = xi_y * xi_y
        x_right = (xi_c if k > 0.0 else -xi_c) + xi_t
        x_left = (xi_c if k < 0.0 else -xi_c) + xi_t
        right[i] = load_n * math.sqrt(x_right * x_right + yy) * dx_m
        left[i] = load_n * math.sqrt(x_left * x_left + yy) * dx_m
