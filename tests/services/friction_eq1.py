"""Seed 000 eq. (1) written out again, for tests of published fields (not ``twin.friction``).

``mu = mu_lub + (mu_dry - mu_lub) * exp(-c * V)``, V the lubricant (mg) of a segment, and
``mu_dry`` where there is none. Tests compare a published mu field with this of the
published lubricant field and the line's own parameters: a field with mu_lub and mu_dry
swapped, or another c, fails.
"""

from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.parameters import TransportParameters

MU_ATOL = 1e-6
"""Published fields are float32 (and JSON rounds them): agreement to 1e-6 of mu."""


def eq1_mu(lubricant_mg: Any, transport: TransportParameters) -> npt.NDArray[np.float64]:
    """mu (-) of segments holding ``lubricant_mg`` (mg), by eq. (1) in numpy."""
    v = np.asarray(lubricant_mg, dtype=np.float64)
    mu_lub, mu_dry, c = transport.mu_lub, transport.mu_dry, transport.c_per_mg
    assert mu_lub < mu_dry  # the line's own law, not a swapped one
    return np.where(v > 0.0, mu_lub + (mu_dry - mu_lub) * np.exp(-c * v), mu_dry)


def assert_eq1(mu: Any, lubricant_mg: Any, transport: TransportParameters) -> None:
    """``mu`` is eq. (1) of ``lubricant_mg`` within ``MU_ATOL``, and some of it is lubricated."""
    v = np.asarray(lubricant_mg, dtype=np.float64)
    assert (v > 0.0).any(), "a field without lubricant does not test the law"
    np.testing.assert_allclose(np.asarray(mu, dtype=np.float64), eq1_mu(v, transport),
                               rtol=0.0, atol=MU_ATOL)
