"""The ensemble update (twin.enkf) against a naive dense-matrix Kalman filter written here.

The dense filter builds the augmented state ``z = [x; y]`` (the members' states and their
predictions of the reading), its full sample covariance ``P``, the full Gaspari-Cohn matrix
``L`` over every pair of positions (segments and the reading), the localised ``L * P``, the
gain ``K = (L*P) H^T (H (L*P) H^T + R)^-1`` with ``H`` the selector of ``y``, and the
square-root update of the deviations; nothing of it comes from ``twin.enkf`` except the
function under test's result it is compared with.
"""

import math

import numpy as np
import pytest

from twin.enkf import distance_to_reading, gaspari_cohn, update_members


def gc_by_hand(r: float) -> float:
    """Gaspari & Cohn 1999 eq. 4.10, z = |distance| / c, written out as printed."""
    z = abs(r)
    if z <= 1.0:
        return -z**5 / 4 + z**4 / 2 + 5 * z**3 / 8 - 5 * z**2 / 3 + 1
    if z < 2.0:
        return z**5 / 12 - z**4 / 2 + 5 * z**3 / 8 + 5 * z**2 / 3 - 5 * z + 4 - 2 / (3 * z)
    return 0.0


def test_gaspari_cohn_values() -> None:
    c = 200.0
    d = np.array([0.0, 50.0, 200.0, 300.0, 399.0, 400.0, 1000.0, -120.0])
    expected = [gc_by_hand(v / c) for v in d]
    assert gaspari_cohn(d, c) == pytest.approx(expected, abs=1e-15)
    assert gaspari_cohn([0.0], c)[0] == 1.0
    assert gaspari_cohn([c], c)[0] == pytest.approx(5.0 / 24.0, abs=1e-15)  # 0.2083, both sides
    assert gaspari_cohn([2 * c, 3 * c], c).tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="half-width"):
        gaspari_cohn([1.0], 0.0)


def test_distance_to_a_point_and_a_span() -> None:
    centres = np.array([0.5, 1.5, 2.5, 3.5, 4.5])
    assert distance_to_reading(centres, 2.0, 2.0).tolist() == [1.5, 0.5, 0.5, 1.5, 2.5]
    assert distance_to_reading(centres, 1.0, 3.0).tolist() == [0.5, 0.0, 0.0, 0.5, 1.5]


def dense_enkf(
    x: np.ndarray, y: np.ndarray, d: float, sigma: float, pos: np.ndarray, obs_pos: float,
    c: float,
) -> np.ndarray:
    """Naive square-root EnKF on the augmented state, with full matrices."""
    n_members, n = x.shape
    z = np.hstack([x, y[:, None]])  # members x (n + 1)
    mean = z.sum(axis=0) / n_members
    dev = z - mean
    p = np.zeros((n + 1, n + 1))
    for m in range(n_members):
        p += np.outer(dev[m], dev[m])
    p /= n_members - 1
    where = np.append(pos, obs_pos)
    loc = np.array([[gc_by_hand((a - b) / c) for b in where] for a in where])
    p_loc = loc * p
    h = np.zeros((1, n + 1))
    h[0, n] = 1.0
    r = np.array([[sigma**2]])
    s = h @ p_loc @ h.T + r
    k = p_loc @ h.T @ np.linalg.inv(s)  # (n + 1) x 1
    mean_a = mean + (k @ (np.array([[d]]) - h @ mean[:, None]))[:, 0]
    alpha = 1.0 / (1.0 + math.sqrt(r[0, 0] / s[0, 0]))
    dev_a = dev - alpha * (k @ (h @ dev.T)).T
    return (mean_a + dev_a)[:, :n]


@pytest.mark.parametrize("n_members", [4, 16, 33])
def test_update_matches_the_dense_filter(n_members: int) -> None:
    rng = np.random.default_rng(n_members)
    n = 60
    pos = (np.arange(n) + 0.5) * 2.0  # segment centres of dx = 2 m
    x = rng.gamma(2.0, 30.0, size=(n_members, n))
    y = 0.127 + 0.323 * np.exp(-0.5 * x[:, 20:23].mean(axis=1) / 20.0)  # nonlinear h
    obs_pos, c = 41.0, 25.0
    rho = np.array([gc_by_hand((p - obs_pos) / c) for p in pos])
    got = update_members(x, y, 0.2, 0.02, rho)
    want = dense_enkf(x, y, 0.2, 0.02, pos, obs_pos, c)
    assert np.max(np.abs(got - want)) <= 1e-12 * max(1.0, np.max(np.abs(want)))
    far = np.abs(pos - obs_pos) >= 2 * c
    assert far.any() and np.array_equal(got[:, far], x[:, far])  # nothing moves beyond 2c


def test_square_root_analysis_covariance() -> None:
    """Unlocalised, linear h = x_j: the analysis covariance is exactly (I - K H) P."""
    rng = np.random.default_rng(7)
    x = rng.normal(50.0, 10.0, size=(20, 8)) + np.arange(8)
    j, sigma = 3, 4.0
    analysis = update_members(x, x[:, j].copy(), 60.0, sigma, np.ones(8))
    p = np.cov(x, rowvar=False)
    k = p[:, j] / (p[j, j] + sigma**2)
    expected = p - np.outer(k, p[j, :])
    assert np.cov(analysis, rowvar=False) == pytest.approx(expected, rel=1e-10, abs=1e-10)
    assert analysis.mean(axis=0) == pytest.approx(x.mean(axis=0) + k * (60.0 - x[:, j].mean()))


def test_nothing_moves_without_spread_or_members() -> None:
    x = np.full((5, 4), 10.0)
    assert np.array_equal(update_members(x, np.full(5, 0.3), 0.2, 0.02, np.ones(4)), x)
    one = np.array([[1.0, 2.0]])
    assert np.array_equal(update_members(one, np.array([0.3]), 0.2, 0.02, np.ones(2)), one)
