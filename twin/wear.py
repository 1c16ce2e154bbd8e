"""Wear index and wear rate of the flange contact (thesis seed 001, eq. 22; SPEC §4).

The T-gamma/A wear index ``Iw = T * gamma / A`` (N/mm²) with ``T = mu * N`` the tangential
force (N), ``gamma`` the creepage (-) and ``A`` the contact area (mm²). Over a segment of
length ``dx`` the frictional energy is ``E = T * gamma * dx``, so ``Iw = E / (dx * A)``.
(The thesis' aside "normal load divided by friction coefficient" is a slip; SPEC §4.)

Wear rate in µg per metre rolled per mm² of contact (thesis eq. 22, R8T wheel steel against
UIC60 900A rail, after Lewis and Dwyer-Joyce): ``5.3 Iw`` below 10.4 (mild), ``55.0`` from
10.4 to 77.2 (severe), ``61.9 Iw`` above 77.2 (catastrophic).
"""

from enum import IntEnum

import numpy as np
import numpy.typing as npt

from twin.jit import jit

MILD_UPPER_N_MM2 = 10.4
SEVERE_UPPER_N_MM2 = 77.2


class WearRegime(IntEnum):
    """Wear regimes of thesis eq. 22."""

    NONE = 0
    MILD = 1
    SEVERE = 2
    CATASTROPHIC = 3


@jit
def wear_rate_ug_per_m_mm2(wear_index_n_mm2: float) -> float:
    """Wear rate (µg/(m·mm²)) at a wear index (N/mm²), thesis eq. 22."""
    if wear_index_n_mm2 < MILD_UPPER_N_MM2:
        return 5.3 * wear_index_n_mm2
    if wear_index_n_mm2 <= SEVERE_UPPER_N_MM2:
        return 55.0
    return 61.9 * wear_index_n_mm2


def wear_regime(wear_index_n_mm2: npt.ArrayLike) -> npt.NDArray[np.int8]:
    """Wear regime (a ``WearRegime`` value) of each wear index (N/mm²); 0 where it is 0."""
    iw = np.asarray(wear_index_n_mm2, dtype=np.float64)
    regime = np.full(iw.shape, WearRegime.MILD, dtype=np.int8)
    regime[iw >= MILD_UPPER_N_MM2] = WearRegime.SEVERE
    regime[iw > SEVERE_UPPER_N_MM2] = WearRegime.CATASTROPHIC
    regime[iw <= 0.0] = WearRegime.NONE
    return regime


def wear_rate_array(wear_index_n_mm2: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Vectorised ``wear_rate_ug_per_m_mm2`` (µg/(m·mm²)), thesis eq. 22."""
    iw = np.asarray(wear_index_n_mm2, dtype=np.float64)
    return np.where(
        iw < MILD_UPPER_N_MM2, 5.3 * iw, np.where(iw <= SEVERE_UPPER_N_MM2, 55.0, 61.9 * iw)
    )
