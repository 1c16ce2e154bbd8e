"""Energy decomposition of on-board measurements (thesis seed 001, eq. 13-17; SPEC §4).

``P_rest = P_tot - P_kin - P_pot - P_drag`` (W): what the catenary delivers that neither
accelerates, lifts nor pushes air — wheel/rail friction among it. The thesis finds
``P_rest`` falls as friction falls, so it can monitor the lubrication condition.

- ``P_tot = I V_cat`` (eq. 13; A, V);
- ``P_kin = m v a`` (eq. 14; kg, m/s, m/s²);
- ``P_pot = m g v dh/dx`` (eq. 15; dh/dx the gradient, -);
- ``P_drag = 0.5 rho C_D A_f v³`` (W), the standard aerodynamic drag power. The thesis'
  eq. 16 prints ``rho A_f C_D v³`` without the 1/2; ``DragParameters.thesis_form`` gives that
  form to reproduce its numbers (rho = 1.09 kg/m³, C_D = 0.81).
"""

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.parameters import DragParameters

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PowerDecomposition:
    """Power terms of eq. 13-17 (W), arrays over the measurement samples."""

    total_w: FloatArray
    kinetic_w: FloatArray
    potential_w: FloatArray
    drag_w: FloatArray

    @property
    def rest_w(self) -> FloatArray:
        """``P_rest = P_tot - P_kin - P_pot - P_drag`` (W), thesis eq. 17."""
        return self.total_w - self.kinetic_w - self.potential_w - self.drag_w


def drag_power_w(
    speed_m_s: npt.ArrayLike, frontal_area_m2: float, params: DragParameters
) -> FloatArray:
    """Aerodynamic drag power (W): ``0.5 rho C_D A_f v³``, or the thesis' eq. 16 without 1/2."""
    v = np.asarray(speed_m_s, dtype=np.float64)
    factor = 1.0 if params.thesis_form else 0.5
    return factor * params.air_density_kg_m3 * params.drag_coefficient * frontal_area_m2 * v**3


def decompose_power(
    current_a: npt.ArrayLike,
    catenary_voltage_v: npt.ArrayLike,
    speed_m_s: npt.ArrayLike,
    acceleration_m_s2: npt.ArrayLike,
    gradient: npt.ArrayLike,
    mass_kg: float,
    frontal_area_m2: float,
    params: DragParameters,
    gravity_m_s2: float = 9.81,
) -> PowerDecomposition:
    """Split measured catenary power into kinetic, potential, drag and rest (thesis eq. 13-17)."""
    v = np.asarray(speed_m_s, dtype=np.float64)
    return PowerDecomposition(
        total_w=np.asarray(current_a, dtype=np.float64) * np.asarray(catenary_voltage_v, np.float64),
        kinetic_w=mass_kg * v * np.asarray(acceleration_m_s2, dtype=np.float64),
        potential_w=mass_kg * gravity_m_s2 * v * np.asarray(gradient, dtype=np.float64),
        drag_w=drag_power_w(v, frontal_area_m2, params),
    )
