"""The ensemble Kalman update of a reading, localised along the track (issue 13 item 4).

A serial ensemble square-root filter for one scalar reading (Whitaker & Hamill 2002, Mon.
Wea. Rev. 130:1913, eqs. 2-5): with the members' states ``x_m`` (mg per segment of one
rail) and their predicted readings ``y_m = h_m(x_m)`` (the observation operator
``twin.observation`` at each member's own friction law), ``d`` the reading and ``R =
sigma**2`` its error variance,

- ``K = rho * cov(x, y) / (var(y) + R)`` (per segment; ``rho`` the localisation),
- the mean moves by ``K (d - mean(y))``,
- each member's deviation by ``-alpha K (y_m - mean(y))``, ``alpha = 1 / (1 + sqrt(R /
  (var(y) + R)))``,

so the analysis covariance is ``(1 - K H) P`` without perturbed observations: the update is
deterministic (no random draw), a replay or a roll-back repeats it bit for bit. Covariances
are the ensemble's (divided by N - 1). The nonlinear operator enters only through the
members' ``y_m``, the usual augmented-state form (Anderson 2001, Mon. Wea. Rev. 129:2884).

Localisation: ``rho`` is Gaspari & Cohn's fifth-order compactly supported correlation (1999,
Q. J. R. Meteorol. Soc. 125:723, eq. 4.10) of the distance along the chainage between a
segment's centre and the reading (a span: the nearest point of it, 0 inside), half-width
``c`` (``EnsembleParameters.localisation_radius_m``): 1 at the reading, 0 from 2c on.

Parameters (``update_parameters``): the members' parameter normals ``z`` (members x p, the
log or logit of each perturbed parameter in prior sd, ``twin.ensemble``) are the augmented
part of the state (state-parameter augmentation, Evensen 2009, "The ensemble Kalman filter for
combined state and parameter estimation", IEEE Control Syst. 29(3):83-104; Anderson 2001): the
same innovation and ``var(y)``, the gain ``gamma cov(z, y) / (var(y) + R)``, ``gamma`` (
``parameter_gain``) the damping that makes the update slow, no localisation (a parameter is the
track's, not a segment's). After it the spread of each parameter is relaxed back towards its
spread before (RTPS, Whitaker & Hamill 2012, MWR 140:3078, eq. 3) and kept at least
``floor`` (so it cannot collapse after many readings: the filter would stop learning), and
every member's ``z`` is clipped to its bounds (the parameter's physical range).

The update itself is ``update_members`` (pure arithmetic, tested against a dense-matrix
Kalman gain in tests/twin/test_enkf.py); ``twin.assimilation`` applies it to a model.
"""

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def gaspari_cohn(distance_m: npt.ArrayLike, half_width_m: float) -> FloatArray:
    """Gaspari & Cohn (1999) eq. 4.10 at ``|distance| / c``: 1 at 0, 0 from ``2c`` on (-)."""
    if not half_width_m > 0.0:
        raise ValueError(f"localisation half-width must be > 0 m, got {half_width_m!r}")
    r = np.abs(np.asarray(distance_m, dtype=np.float64)) / half_width_m
    out = np.zeros_like(r)
    near = r <= 1.0
    far = (r > 1.0) & (r < 2.0)
    a = r[near]
    out[near] = -0.25 * a**5 + 0.5 * a**4 + 0.625 * a**3 - 5.0 / 3.0 * a**2 + 1.0
    b = r[far]
    out[far] = (
        b**5 / 12.0 - 0.5 * b**4 + 0.625 * b**3 + 5.0 / 3.0 * b**2 - 5.0 * b + 4.0
        - 2.0 / (3.0 * b)
    )
    return out


def distance_to_reading(centres_m: FloatArray, low_m: float, high_m: float) -> FloatArray:
    """Distance (m) from each segment centre to a reading at ``low..high`` (a point: equal)."""
    return np.maximum(0.0, np.maximum(low_m - centres_m, centres_m - high_m))


def update_members(
    states: FloatArray, predicted: FloatArray, measured: float, sigma: float, rho: FloatArray
) -> FloatArray:
    """The square-root analysis of members ``states`` (members x n) given one reading.

    ``predicted``: each member's prediction of the reading; ``rho`` (n): the localisation of
    each state element. Returns the analysis states (not clipped; members x n). With fewer
    than 2 members, or members that all predict the same, nothing moves.
    """
    x = np.asarray(states, dtype=np.float64)
    y = np.asarray(predicted, dtype=np.float64)
    n_members = x.shape[0]
    if n_members < 2:
        return x.copy()
    x_mean = x.mean(axis=0)
    y_mean = float(y.mean())
    x_dev = x - x_mean
    y_dev = y - y_mean
    var_y = float(y_dev @ y_dev) / (n_members - 1)
    if not var_y > 0.0:
        return x.copy()
    r = sigma * sigma
    gain = rho * (y_dev @ x_dev) / (n_members - 1) / (var_y + r)
    alpha = 1.0 / (1.0 + np.sqrt(r / (var_y + r)))
    mean_a = x_mean + gain * (measured - y_mean)
    out = x.copy()
    moved = rho > 0.0  # beyond 2c the states stay as they are, bit for bit
    out[:, moved] = (mean_a + x_dev - alpha * np.outer(y_dev, gain))[:, moved]
    return out


def update_parameters(
    normals: FloatArray,
    predicted: FloatArray,
    measured: float,
    sigma: float,
    *,
    gain: float,
    relaxation: float,
    floor: FloatArray,
    low: FloatArray,
    high: FloatArray,
) -> FloatArray:
    """The damped square-root analysis of the members' parameter normals (members x p).

    ``predicted``: each member's prediction of the reading (the same as the state's update);
    ``gain``: the damping ``gamma`` (0: nothing moves); ``relaxation``: RTPS ``alpha``;
    ``floor`` (p): the least spread (sd) of each column after the update; ``low``/``high``
    (p): the bounds of each column (a column with ``low == high`` does not move). Returns the
    analysis normals (members x p).
    """
    z = np.asarray(normals, dtype=np.float64)
    y = np.asarray(predicted, dtype=np.float64)
    n_members = z.shape[0]
    if n_members < 2 or not gain > 0.0:
        return z.copy()
    y_dev = y - y.mean()
    var_y = float(y_dev @ y_dev) / (n_members - 1)
    if not var_y > 0.0:
        return z.copy()
    r = sigma * sigma
    z_mean = z.mean(axis=0)
    z_dev = z - z_mean
    k = gain * (y_dev @ z_dev) / (n_members - 1) / (var_y + r)
    alpha = 1.0 / (1.0 + np.sqrt(r / (var_y + r)))
    mean_a = z_mean + k * (measured - float(y.mean()))
    dev_a = z_dev - alpha * np.outer(y_dev, k)
    before = z_dev.std(axis=0, ddof=1)
    after = dev_a.std(axis=0, ddof=1)
    # RTPS: sd_a <- (1 - alpha) sd_a + alpha sd_b, then at least the floor
    target = np.maximum((1.0 - relaxation) * after + relaxation * before, floor)
    scale = np.divide(target, after, out=np.ones_like(after), where=after > 0.0)
    out = np.clip(mean_a + dev_a * scale, low, high)
    fixed = ~(high > low)
    out[:, fixed] = z[:, fixed]
    return np.asarray(out, dtype=np.float64)
