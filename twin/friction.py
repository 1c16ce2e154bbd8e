"""The friction law of the flange contact (seed 000 eq. (1), corrected as SPEC §1 says)."""

import math

import numpy as np
import numpy.typing as npt

from schemas.parameters import TransportParameters
from twin.jit import jit


def friction_mu(lubricant_mg: npt.ArrayLike, params: TransportParameters) -> npt.NDArray[np.float64]:
    """Friction coefficient (-) of a contact holding ``lubricant_mg`` (mg) of lubricant.

    ``mu = mu_lub + (mu_dry - mu_lub) * exp(-c * V)`` — seed 000 eq. (1) with A = mu_lub,
    B = mu_dry, C = c (the seed's printed labels give a range of 0.5..0.45, contradicting its
    own results; SPEC §1), capped at mu_dry against rounding. The same libm ``exp`` and the
    same operation order as the kernel, so the published field and the mu a wheel meets
    agree bit for bit (numpy's vectorised exp can differ by an ulp).
    """
    v = np.ascontiguousarray(lubricant_mg, dtype=np.float64)
    out = np.empty_like(v)
    _friction_field(v.reshape(-1), out.reshape(-1), params.mu_lub, params.mu_dry, params.c_per_mg)
    return out


@jit
def _friction_field(
    v: npt.NDArray[np.float64], out: npt.NDArray[np.float64], mu_lub: float, mu_dry: float,
    c_per_mg: float,
) -> None:
    for i in range(v.shape[0]):
        if v[i] > 0.0:
            out[i] = min(mu_dry, mu_lub + (mu_dry - mu_lub) * math.exp(-c_per_mg * v[i]))
        else:
            out[i] = mu_dry


def saturation_mg(params: TransportParameters) -> float:
    """Contact lubricant (mg) above which the friction law gives exactly ``mu_lub`` in float64.

    Above it ``(mu_dry - mu_lub) * exp(-c V)`` is below a quarter of the spacing of doubles at
    ``mu_lub``, so the sum rounds to ``mu_lub``: the kernel may skip ``exp`` there without
    changing a bit of its results (76.8 mg with the defaults, SPEC §1's "about 75 mg"
    plus a quarter-ulp margin).
    """
    quarter_ulp = float(np.spacing(params.mu_lub)) / 4.0
    return math.log((params.mu_dry - params.mu_lub) / quarter_ulp) / params.c_per_mg
