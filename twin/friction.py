"""The friction law of the flange contact (seed 000 eq. (1), corrected as SPEC §1 says)."""

import math

import numpy as np
import numpy.typing as npt

from schemas.parameters import TransportParameters


def friction_mu(lubricant_mg: npt.ArrayLike, params: TransportParameters) -> npt.NDArray[np.float64]:
    """Friction coefficient (-) of a contact holding ``lubricant_mg`` (mg) of lubricant.

    ``mu = mu_lub + (mu_dry - mu_lub) * exp(-c * V)`` — seed 000 eq. (1) with A = mu_lub,
    B = mu_dry, C = c (the seed's printed labels give a range of 0.5..0.45, contradicting its
    own results; SPEC §1). Operation order matches the kernel so results agree bit for bit.
    """
    v = np.asarray(lubricant_mg, dtype=np.float64)
    return params.mu_lub + (params.mu_dry - params.mu_lub) * np.exp(-params.c_per_mg * v)


def saturation_mg(params: TransportParameters) -> float:
    """Contact lubricant (mg) above which the friction law gives exactly ``mu_lub`` in float64.

    Above it ``(mu_dry - mu_lub) * exp(-c V)`` is below a quarter of the spacing of doubles at
    ``mu_lub``, so the sum rounds to ``mu_lub``: the kernel may skip ``exp`` there without
    changing a bit of its results (about 75.6 mg with the defaults; SPEC §1).
    """
    quarter_ulp = float(np.spacing(params.mu_lub)) / 4.0
    return math.log((params.mu_dry - params.mu_lub) / quarter_ulp) / params.c_per_mg
