"""The members' parameter update (state-parameter augmentation; twin.enkf.update_parameters).

Checked against naive arithmetic written here: the damped Kalman mean and square-root
deviations, the spread kept above its floor (RTPS and a floor), the bounds under any
innovation, the estimate's value, std and interval, and the tracks' fusion. A model's
track normals survive its snapshot and a format-5 snapshot migrates to the line's draw.
"""

import io
import json
import math

import numpy as np

from schemas.parameters import EnsembleParameters, TransportParameters
from tests.twin.test_ensemble import drive, line
from twin.enkf import update_parameters
from twin.ensemble import (
    PERTURBED,
    estimate_parameters,
    fuse_tracks,
    normal_bounds,
    parameters_fragment,
)
from twin.model import TwinModel, TwinSnapshot

WIDE = np.full(5, -50.0), np.full(5, 50.0)


def format_5(data: bytes) -> bytes:
    """A format-6 snapshot as format 5 wrote it: no ``ens_track_normals``, no ``ens_tracks``."""
    with np.load(io.BytesIO(data)) as npz:
        arrays = {k: npz[k] for k in npz.files if k != "ens_track_normals"}
    meta = json.loads(arrays["meta"].tobytes().decode())
    meta.pop("ens_tracks")
    meta["format"] = 5
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def linear_members(seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Normals of 16 members and a linear observation ``y = 0.3 + z @ b`` of them."""
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((16, 5))
    b = np.array([0.05, -0.02, 0.0, 0.01, 0.0])
    return z, b


def test_the_damped_update_is_the_kalman_step_times_the_gain() -> None:
    z, b = linear_members()
    y = 0.3 + z @ b
    gamma, sigma, d = 0.2, 0.02, 0.36
    out = update_parameters(z, y, d, sigma, gain=gamma, relaxation=0.0, floor=np.zeros(5),
                            low=WIDE[0], high=WIDE[1])
    n = len(y)
    ybar = sum(y) / n
    var_y = sum((v - ybar) ** 2 for v in y) / (n - 1)
    for j in range(5):
        zbar = sum(z[:, j]) / n
        cov = sum((z[m, j] - zbar) * (y[m] - ybar) for m in range(n)) / (n - 1)
        k = gamma * cov / (var_y + sigma**2)
        alpha = 1.0 / (1.0 + math.sqrt(sigma**2 / (var_y + sigma**2)))
        assert abs(out[:, j].mean() - (zbar + k * (d - ybar))) < 1e-12
        for m in range(n):
            expected = zbar + k * (d - ybar) + (z[m, j] - zbar) - alpha * k * (y[m] - ybar)
            assert abs(out[m, j] - expected) < 1e-12


def test_readings_of_a_linear_truth_bring_the_estimate_to_it() -> None:
    """Members ``y = 0.3 + z @ b``, readings of ``z*``: the identified direction goes to ``z*``."""
    z, b = linear_members()
    truth = np.array([1.5, -1.0, 0.0, 0.5, 0.0])
    d = 0.3 + truth @ b
    start = abs((z.mean(axis=0) - truth) @ b)
    for _ in range(200):
        z = update_parameters(z, 0.3 + z @ b, d, 0.02, gain=0.2, relaxation=0.5,
                              floor=np.full(5, 0.2), low=WIDE[0], high=WIDE[1])
    error = abs((z.mean(axis=0) - truth) @ b)
    spread = float(np.std(z @ b, ddof=1))
    assert error < 0.1 * start and error < 2.0 * spread + 0.02  # moved to it, covered
    # the consumption column (the largest sensitivity) moved towards its truth
    assert abs(z[:, 0].mean() - truth[0]) < abs(linear_members()[0][:, 0].mean() - truth[0])


def test_the_spread_keeps_its_floor_after_many_readings() -> None:
    z0, _ = linear_members()
    b = np.array([0.05, 0.0, 0.0, 0.0, 0.0])  # a reading of the consumption alone
    floor = 0.2 * z0.std(axis=0, ddof=1)
    z = z0
    for _ in range(1000):
        z = update_parameters(z, 0.3 + z @ b, 0.33, 0.005, gain=0.2, relaxation=0.5,
                              floor=floor, low=WIDE[0], high=WIDE[1])
    assert np.all(z.std(axis=0, ddof=1) >= floor * (1 - 1e-9))
    # without relaxation and floor the same readings collapse it (what the floor prevents)
    bare = z0
    for _ in range(1000):
        bare = update_parameters(bare, 0.3 + bare @ b, 0.33, 0.005, gain=0.2, relaxation=0.0,
                                 floor=np.zeros(5), low=WIDE[0], high=WIDE[1])
    assert bare[:, 0].std(ddof=1) < 0.2 * floor[0]


def test_the_bounds_hold_under_any_innovation() -> None:
    base, params = TransportParameters(), EnsembleParameters(members=16)
    low, high = normal_bounds(base, params)
    # by hand: 4 prior sd, inside each range (k <= 1 mg/J is 11.6 sd up: 4 binds)
    assert np.allclose(low, -4.0) and np.allclose(high, 4.0)
    # a wide consumption spread: k <= 1 mg/J binds at ln(1 / 0.003) / 3 = 1.94 sd
    wide = normal_bounds(base, params.model_copy(update={"k_consume_log_sigma": 3.0}))
    assert abs(wide[1][0] - math.log(1.0 / 0.003) / 3.0) < 1e-12 and wide[0][0] == -4.0
    none = normal_bounds(base, params.model_copy(update={"c_per_mg_log_sigma": 0.0}))
    assert none[0][2] == none[1][2] == 0.0  # no spread: it cannot move
    z, b = linear_members()
    for d in (1e6, -1e6):
        out = update_parameters(z, 0.3 + z @ b, d, 0.02, gain=1.0, relaxation=0.5,
                                floor=np.zeros(5), low=low, high=high)
        assert np.all(out >= low) and np.all(out <= high)
        assert np.abs(out).max() == 4.0  # it would have gone far beyond


def test_a_column_without_range_does_not_move() -> None:
    z, b = linear_members()
    low, high = WIDE[0].copy(), WIDE[1].copy()
    low[1] = high[1] = 0.0
    out = update_parameters(z, 0.3 + z @ b, 0.4, 0.02, gain=0.5, relaxation=0.0,
                            floor=np.zeros(5), low=low, high=high)
    assert out[:, 1].tobytes() == z[:, 1].tobytes() and not np.array_equal(out[:, 0], z[:, 0])


def test_the_estimate_by_hand() -> None:
    base, params = TransportParameters(), EnsembleParameters(members=3)
    z = np.array([[1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0], [-0.4, -0.4, 0, 0, 0]])
    est = estimate_parameters(base, params, z)
    mean_k, sd_k = 0.2, float(np.std([1.0, 0.0, -0.4], ddof=1))
    k = 0.003 * math.exp(0.5 * mean_k)
    assert abs(est["k_consume_mg_per_j"].value - k) < 1e-15
    assert abs(est["k_consume_mg_per_j"].std - k * 0.5 * sd_k) < 1e-15
    assert abs(est["k_consume_mg_per_j"].high - 0.003 * math.exp(0.5 * (mean_k + 1.96 * sd_k))) < 1e-15
    logit = math.log(0.75 / 0.25) + 0.3 * 0.2
    s = 1.0 / (1.0 + math.exp(-logit))
    assert abs(est["s_wheel"].value - s) < 1e-15
    assert abs(est["s_wheel"].std - s * (1 - s) * 0.3 * sd_k) < 1e-15
    assert est["c_per_mg"].value == 0.5 and est["c_per_mg"].std == 0.0
    fragment = parameters_fragment(est)
    assert fragment == {"parameters": {"transport": {n: e.value for n, e in est.items()}}}


def test_two_tracks_fuse_over_their_common_prior() -> None:
    base, params = TransportParameters(), EnsembleParameters(members=4)
    prior = np.array([[-1.0] * 5, [1.0] * 5, [-1.0] * 5, [1.0] * 5])  # mean 0, sd 2/sqrt(3)
    t1 = 0.5 + 0.5 * prior  # mean 0.5, sd half the prior's
    t2 = prior.copy()  # no readings: adds nothing
    fused = fuse_tracks(base, params, prior, {"T1": t1, "T2": t2})
    s0 = 2.0 / math.sqrt(3.0)
    s1 = s0 / 2
    precision = 1 / s0**2 + (1 / s1**2 - 1 / s0**2)
    mean = (0.0 / s0**2 + (0.5 / s1**2 - 0.0)) / precision
    assert abs(fused["k_consume_mg_per_j"].value - 0.003 * math.exp(0.5 * mean)) < 1e-15
    expected_std = 0.003 * math.exp(0.5 * mean) * 0.5 / math.sqrt(precision)
    assert abs(fused["k_consume_mg_per_j"].std - expected_std) < 1e-15
    both = fuse_tracks(base, params, prior, {"T1": t1, "T2": t1})  # twice the evidence
    assert both["k_consume_mg_per_j"].std < fused["k_consume_mg_per_j"].std


def test_track_normals_are_in_the_snapshot_and_format_5_migrates() -> None:
    model = TwinModel(line(8))
    drive(model, 0, 6)
    assert model.ensemble is not None
    moved = model.ensemble.normals.copy()
    moved[:, 0] += 0.25
    model.ensemble.set_track_normals("T1", moved)
    data = model.snapshot().to_bytes()
    back = TwinModel.restore(model.line, TwinSnapshot.from_bytes(data))
    assert back.ensemble is not None
    assert back.ensemble.track_normals["T1"].tobytes() == moved.tobytes()
    assert [m.transport for m in back.ensemble.members_of("T1")] == [
        m.transport for m in model.ensemble.members_of("T1")
    ]
    old = TwinSnapshot.from_bytes(format_5(data))  # as format 5 wrote it: no track normals
    assert old.migrated_from == 5 and old.track_normals == {}
    migrated = TwinModel.restore(model.line, old)
    assert migrated.ensemble is not None
    assert migrated.ensemble.track_normals["T1"].tobytes() == model.ensemble.normals.tobytes()
    assert len(PERTURBED) == moved.shape[1]


def test_the_deterministic_twin_runs_at_the_mean_shift_of_its_tracks_members() -> None:
    model = TwinModel(line(8))
    assert model.ensemble is not None
    base = model.line.params.transport
    assert model.ensemble.corrected_transport("T1") is base  # no update: exactly the config's
    assert model.kernel_params("T1") is model._kernel_params
    moved = model.ensemble.normals.copy()
    moved[:, 0] += 0.4  # the consumption's mean normal shifted by 0.4 prior sd
    moved[:, 2] += 1.0  # c is not updated by default: it must not follow
    model.ensemble.set_track_normals("T1", moved)
    corrected = model.ensemble.corrected_transport("T1")
    assert abs(corrected.k_consume_mg_per_j - 0.003 * math.exp(0.5 * 0.4)) < 1e-15
    assert corrected.c_per_mg == base.c_per_mg and corrected.s_wheel == base.s_wheel
    assert model.kernel_params("T1") is not model._kernel_params
    model.ensemble.set_track_normals("T1", model.ensemble.normals)  # back to the draw: the config's
    assert model.kernel_params("T1") is model._kernel_params
