"""The friction law of the flange contact (seed 000 eq. (1), corrected as SPEC §1 says).

``contact_mu`` is the law, once: the kernel calls it for every contact step and
``friction_mu`` for every segment of a published field, so both agree bit for bit. Its
argument is the contact's lubricant per metre (mg/m; docs/transport.md): the kernel passes
``wheel_mg / 1 m + rail_mg / dx``, the field ``rail_mg / dx`` (the seed's mg at dx = 1 m).
"""

import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from schemas.parameters import TopOfRailParameters, TransportParameters
from twin.jit import jit


class FrictionLaw(NamedTuple):
    """The parameters of the law, as the jit functions take them (a tuple of floats)."""

    mu_lub: float
    """Friction coefficient of a saturated contact (-)."""
    mu_dry: float
    """Friction coefficient of a dry contact (-)."""
    c_per_mg: float
    """Decay rate of mu with the contact's lubricant per metre (m/mg; the seed's 1/mg)."""
    saturation_mg: float
    """Lubricant (mg/m) above which the law is exactly ``mu_lub`` (``saturation_mg``)."""

    @classmethod
    def from_params(cls, params: TransportParameters) -> "FrictionLaw":
        """The law of a parameter set."""
        return cls(params.mu_lub, params.mu_dry, params.c_per_mg, saturation_mg(params))


@jit
def contact_mu(lubricant_mg: float, law: FrictionLaw) -> float:
    """Friction coefficient (-) of a contact holding ``lubricant_mg`` (mg) of lubricant.

    ``mu = mu_lub + (mu_dry - mu_lub) * exp(-c * V)`` — seed 000 eq. (1) with A = mu_lub,
    B = mu_dry, C = c (the seed's printed labels give a range of 0.5..0.45, contradicting its
    own results; SPEC §1), capped at mu_dry against rounding; ``mu_dry`` without lubricant
    (and for NaN). Above ``law.saturation_mg`` the result is ``mu_lub`` without evaluating
    ``exp`` (the same bits, by construction of ``saturation_mg``).
    """
    if not lubricant_mg > 0.0:
        return law.mu_dry
    if lubricant_mg >= law.saturation_mg:
        return law.mu_lub
    # math.exp is libm's exp both compiled and under NUMBA_DISABLE_JIT (numpy's vectorised
    # exp can differ by an ulp); the min() keeps mu <= mu_dry where rounding near V = 0
    # would exceed it by an ulp
    return min(law.mu_dry, law.mu_lub + (law.mu_dry - law.mu_lub) * math.exp(
        -law.c_per_mg * lubricant_mg
    ))


def friction_mu(
    lubricant_mg: npt.ArrayLike, params: TransportParameters | FrictionLaw
) -> npt.NDArray[np.float64]:
    """Friction coefficient (-) of contacts holding ``lubricant_mg`` (mg): ``contact_mu`` each.

    ``params``: a parameter set, or its ``FrictionLaw`` built once (the model keeps one, so a
    published field does not derive the saturation again).
    """
    law = params if isinstance(params, FrictionLaw) else FrictionLaw.from_params(params)
    v = np.ascontiguousarray(lubricant_mg, dtype=np.float64)
    out = np.empty_like(v)
    _friction_field(v.reshape(-1), out.reshape(-1), law)
    return out


@jit
def _friction_field(
    v: npt.NDArray[np.float64], out: npt.NDArray[np.float64], law: FrictionLaw
) -> None:
    for i in range(v.shape[0]):
        out[i] = contact_mu(v[i], law)


def count_below(
    lubricant_mg: npt.NDArray[np.float64], per_m: float, law: FrictionLaw,
    wet: npt.NDArray[np.bool_] | None, wet_law: FrictionLaw, first: npt.NDArray[np.int64],
    end: npt.NDArray[np.int64], mu_threshold: float,
) -> npt.NDArray[np.int64]:
    """Per span ``[first[k], end[k])``: the segments whose friction is below ``mu_threshold``.

    Segment ``i``'s friction is ``contact_mu(lubricant_mg[i] * per_m, law)`` (``wet_law``
    where ``wet[i]``), the very products and law of ``friction_mu`` on that segment: the
    count of ``friction_mu(...) < mu_threshold`` over each span, without the field's arrays
    (``tests/twin/test_offline_shortcuts.py``).
    """
    counts = np.zeros(first.shape[0], dtype=np.int64)
    no_rain = np.zeros(0, dtype=np.bool_)
    _count_below(lubricant_mg, per_m, law, no_rain if wet is None else wet, wet_law,
                 first, end, mu_threshold, counts)
    return counts


@jit
def _count_below(
    lubricant_mg: npt.NDArray[np.float64], per_m: float, law: FrictionLaw,
    wet: npt.NDArray[np.bool_], wet_law: FrictionLaw, first: npt.NDArray[np.int64],
    end: npt.NDArray[np.int64], mu_threshold: float, counts: npt.NDArray[np.int64],
) -> None:
    raining = wet.shape[0] > 0
    for k in range(first.shape[0]):
        n = 0
        for i in range(first[k], end[k]):
            here = wet_law if raining and wet[i] else law
            if contact_mu(lubricant_mg[i] * per_m, here) < mu_threshold:
                n += 1
        counts[k] = n


def saturation_mg(params: TransportParameters) -> float:
    """Contact lubricant (mg) above which the friction law gives exactly ``mu_lub`` in float64.

    Above it ``(mu_dry - mu_lub) * exp(-c V)`` is below a quarter of the spacing of doubles at
    ``mu_lub``, so the sum rounds to ``mu_lub``: the kernel may skip ``exp`` there without
    changing a bit of its results (76.8 mg with the defaults, SPEC §1's "about 75 mg"
    plus a quarter-ulp margin).
    """
    return _saturation(params.mu_lub, params.mu_dry, params.c_per_mg)


def _saturation(mu_low: float, mu_dry: float, c_per_mg: float) -> float:
    quarter_ulp = float(np.spacing(mu_low)) / 4.0
    return math.log((mu_dry - mu_low) / quarter_ulp) / c_per_mg


# ----- the top of rail (docs/model.md, Top of rail) ---------------------------------------------


def tor_law(params: TopOfRailParameters) -> FrictionLaw:
    """The top-of-rail law as a ``FrictionLaw``.

    The friction modifier's target ``mu_fm`` in the place of ``mu_lub`` (the law's floor),
    the dry top of rail's ``mu_dry`` (seed 001 §6.1).
    """
    return FrictionLaw(
        params.mu_fm, params.mu_dry, params.c_per_mg,
        _saturation(params.mu_fm, params.mu_dry, params.c_per_mg),
    )


@jit
def tor_mu(v_mg_per_m: float, law: FrictionLaw) -> float:
    """Top-of-rail friction coefficient (-) with ``v_mg_per_m`` (mg/m) of friction modifier.

    ``mu = mu_fm + (mu_dry - mu_fm) exp(-c v)``: the flange law's form (``contact_mu``) with
    the modifier's target ``mu_fm`` as its floor, so a friction modifier holds mu near its
    target and never drives it lower; ``mu_dry`` without product. ``law``: ``tor_law(...)``.
    """
    return contact_mu(v_mg_per_m, law)


def tor_mu_field(
    product_mg_per_m: npt.ArrayLike, params: TopOfRailParameters | FrictionLaw
) -> npt.NDArray[np.float64]:
    """Top-of-rail mu (-) per segment from its product per metre (mg/m): ``tor_mu`` each.

    A published adhesion field passes ``rail_mg / dx`` (the rail's product per metre).
    """
    law = params if isinstance(params, FrictionLaw) else tor_law(params)
    return friction_mu(product_mg_per_m, law)


def negligible_mg(law: FrictionLaw) -> float:
    """Product (mg) too small to move mu off ``mu_dry`` by a quarter of its ulp.

    For small v, ``mu_dry - mu ~ (mu_dry - mu_low) c v``; below this amount that difference is
    under a quarter of the spacing of doubles at mu_dry. The tread kernel leaves a wheel's load
    below it on the rail (docs/model.md, Top of rail: the wheel's residue).
    """
    quarter_ulp = float(np.spacing(law.mu_dry)) / 4.0
    return quarter_ulp / ((law.mu_dry - law.mu_lub) * law.c_per_mg)
