"""The numba transport kernel against the slow oracle, and the kernel's own properties (SPEC §1).

Also run as plain Python by ``test_kernel_nojit.py`` (``NUMBA_DISABLE_JIT=1``).
"""

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from schemas.parameters import TransportParameters
from tests.naive import NaiveResult, naive_transport
from tests.twin._helpers import JIT_DISABLED
from twin.friction import FrictionLaw, contact_mu, friction_mu, saturation_mg
from twin.kernel import ContactRuns, KernelParameters, RailPassageOutput, transport_rail

EXAMPLES = 40 if JIT_DISABLED else 100
SETTINGS = settings(
    max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)

# Plain Python (NUMBA_DISABLE_JIT=1) evaluates the kernel's ``np.exp`` with numpy, which on
# AVX512 machines differs from libm's ``exp`` (the oracle's ``math.exp``) by one ulp now and
# then; compiled, numba calls libm. See test_kernel_bit_exact_fixed_case.
BIT_EXACT = True  # the kernel uses math.exp (libm) compiled and as plain Python


# ----- strategies ----------------------------------------------------------------------------
@dataclass
class Case:
    rail_mg: np.ndarray
    q_max_j: np.ndarray
    area_mm2: np.ndarray | None
    dose_seg: list[int]
    dose_mg: np.ndarray  # wheels × doses
    wheel_mg_in: np.ndarray | None
    record_wheels: tuple[int, ...]
    params: TransportParameters
    dx_m: float
    wet: np.ndarray | None = None  # segments where it rains
    wet_mu_dry: float | None = None
    boundaries: list[int] | None = None  # where the wheels' flux is added up (0..n_seg)

    @property
    def n_wheels(self) -> int:
        return int(self.q_max_j.shape[0])

    @property
    def n_seg(self) -> int:
        return int(self.q_max_j.shape[1])


q_values = st.one_of(
    st.just(0.0), st.just(0.0), st.floats(1e-6, 1.0), st.floats(1.0, 3000.0),
)
rail_values = st.one_of(
    st.just(0.0), st.just(0.0), st.just(0.0), st.floats(0.0, 5.0), st.floats(5.0, 100.0),
    st.floats(100.0, 1e5),
)
dose_values = st.one_of(st.just(0.0), st.floats(0.0, 50.0), st.floats(50.0, 1e4))


@st.composite
def transport_params(draw: st.DrawFn) -> TransportParameters:
    if draw(st.integers(0, 3)) == 0:
        return TransportParameters()
    mu_lub = draw(st.floats(1e-3, 0.95))
    mu_dry = draw(st.floats(mu_lub, 1.0, exclude_min=True))
    loss = draw(st.one_of(st.just(0.0), st.floats(1e-6, 0.1)))  # off-contact losses (1/m)
    return TransportParameters(
        off_contact_loss_per_m=loss,
        mu_lub=mu_lub,
        mu_dry=mu_dry,
        c_per_mg=draw(st.floats(0.0, 100.0, exclude_min=True).filter(lambda c: c > 1e-6)),
        k_consume_mg_per_j=draw(st.one_of(st.floats(0.0, 0.01), st.floats(0.0, 1.0))),
        s_wheel=draw(st.floats(0.0, 1.0, exclude_min=True, exclude_max=True)),
    )


@st.composite
def kernel_cases(draw: st.DrawFn, max_wheels: int = 4, max_seg: int = 40) -> Case:
    n_wheels = draw(st.integers(1, max_wheels))
    n_seg = draw(st.integers(1, max_seg))
    q = np.array(draw(st.lists(q_values, min_size=n_wheels * n_seg, max_size=n_wheels * n_seg)))
    q = q.reshape(n_wheels, n_seg)
    for w in range(n_wheels):
        if draw(st.integers(0, 4)) == 0:  # a wheel never in flange contact
            q[w] = 0.0
        for _ in range(draw(st.integers(0, 2))):  # tangent stretches
            lo = draw(st.integers(0, n_seg - 1))
            q[w, lo : lo + draw(st.integers(1, n_seg))] = 0.0
    rail = np.array(draw(st.lists(rail_values, min_size=n_seg, max_size=n_seg)))
    segs = sorted(draw(st.sets(st.integers(0, n_seg - 1), max_size=min(5, n_seg))))
    doses = np.array(
        draw(st.lists(dose_values, min_size=n_wheels * len(segs), max_size=n_wheels * len(segs)))
    ).reshape(n_wheels, len(segs))
    area = None
    if draw(st.booleans()):
        area = np.array(
            draw(st.lists(st.floats(1.0, 500.0), min_size=n_wheels * n_seg,
                          max_size=n_wheels * n_seg))
        ).reshape(n_wheels, n_seg)
    wheel_in = None
    if draw(st.booleans()):
        wheel_in = np.array(
            draw(st.lists(dose_values, min_size=n_wheels, max_size=n_wheels)), dtype=np.float64
        )
    order = draw(st.permutations(range(n_wheels)))
    recorded = tuple(order[: draw(st.integers(0, n_wheels))])
    params = draw(transport_params())
    wet, wet_mu_dry = None, None
    if draw(st.integers(0, 2)) == 0:  # rain on some segments
        wet = np.array(draw(st.lists(st.booleans(), min_size=n_seg, max_size=n_seg)))
        wet_mu_dry = draw(st.floats(params.mu_lub, 1.0, exclude_min=True))
    boundaries = sorted(draw(st.sets(st.integers(0, n_seg), max_size=min(6, n_seg + 1))))
    return Case(
        boundaries=boundaries,
        rail_mg=rail,
        q_max_j=q,
        area_mm2=area,
        dose_seg=segs,
        dose_mg=doses,
        wheel_mg_in=wheel_in,
        record_wheels=recorded,
        params=params,
        dx_m=draw(st.sampled_from([1.0, 0.5, 2.0, 0.25, 4.0, 0.3, 1.7])),
        wet=wet,
        wet_mu_dry=wet_mu_dry,
    )


# ----- running both --------------------------------------------------------------------------
def run_kernel(case: Case) -> tuple[np.ndarray, RailPassageOutput]:
    rail = case.rail_mg.copy()
    out = transport_rail(
        rail,
        case.q_max_j,
        KernelParameters.from_params(case.params, case.dx_m, case.wet_mu_dry),
        area_mm2=case.area_mm2,
        dose_seg=case.dose_seg,
        dose_mg=case.dose_mg,
        wheel_mg_in=case.wheel_mg_in,
        record_wheels=case.record_wheels,
        wet=case.wet,
        boundaries=case.boundaries or (),
    )
    return rail, out


def run_oracle(case: Case) -> NaiveResult:
    p = case.params
    doses = {
        (w, s): float(case.dose_mg[w, k])
        for k, s in enumerate(case.dose_seg)
        for w in range(case.n_wheels)
    }
    return naive_transport(
        case.rail_mg.tolist(),
        case.q_max_j.tolist(),
        mu_lub=p.mu_lub,
        mu_dry=p.mu_dry,
        c_per_mg=p.c_per_mg,
        k_consume=p.k_consume_mg_per_j,
        s_wheel=p.s_wheel,
        dx_m=case.dx_m,
        doses=doses,
        area_mm2=None if case.area_mm2 is None else case.area_mm2.tolist(),
        wheel_mg_in=None if case.wheel_mg_in is None else case.wheel_mg_in.tolist(),
        loss_per_m=p.off_contact_loss_per_m,
        wet=None if case.wet is None else case.wet.tolist(),
        wet_mu_dry=case.wet_mu_dry,
        boundaries=tuple(case.boundaries or ()),
    )


def assert_matches_oracle(case: Case, *, exact: bool = True) -> None:
    rail, out = run_kernel(case)
    naive = run_oracle(case)
    pairs = [
        ("rail_mg", rail, naive.rail_mg),
        ("energy_j", out.energy_j, naive.energy_j),
        ("consumed_mg", out.consumed_mg, naive.consumed_mg),
        ("wear_ug", out.wear_ug, naive.wear_ug),
        ("wheel_exit_mg", out.wheel_exit_mg, naive.wheel_exit_mg),
        ("off_contact_lost_mg", out.off_contact_lost_mg, naive.off_contact_lost_mg),
        ("boundary_flux_mg", out.boundary_flux_mg, naive.boundary_flux_mg),
    ]
    for row, wheel in enumerate(case.record_wheels):
        pairs.append((f"mu[{wheel}]", out.mu_rec[row], naive.mu[wheel]))
        pairs.append((f"wheel_mg[{wheel}]", out.wheel_rec[row], naive.wheel_mg[wheel]))
    scale = max(
        1.0, float(np.sum(case.rail_mg) + np.sum(case.dose_mg))
        + (0.0 if case.wheel_mg_in is None else float(np.sum(case.wheel_mg_in)))
    )
    for name, fast, slow in pairs:
        slow_array = np.asarray(slow, dtype=np.float64)
        if exact:
            assert np.array_equal(fast, slow_array, equal_nan=True), (
                f"{name}: kernel {fast!r} != oracle {slow_array!r}"
            )
        else:
            np.testing.assert_allclose(fast, slow_array, rtol=1e-9, atol=1e-9 * scale,
                                       err_msg=name)
            assert np.array_equal(np.isnan(fast), np.isnan(slow_array)), name


# ----- kernel == oracle ----------------------------------------------------------------------
@SETTINGS
@given(kernel_cases())
def test_kernel_matches_oracle(case: Case) -> None:
    """Bit for bit (compiled); to rounding as plain Python where numpy's exp is not libm's."""
    assert_matches_oracle(case, exact=BIT_EXACT)


@SETTINGS
@given(
    kernel_cases(max_wheels=3, max_seg=12),
    st.one_of(st.floats(70.0, 80.0), st.floats(100.0, 1e4)),
)
def test_kernel_matches_oracle_saturated(case: Case, rail_floor: float) -> None:
    """Greased rail everywhere, around and above saturation: the shortcut changes no bit."""
    case.rail_mg = np.minimum(case.rail_mg, 5.0) + rail_floor
    case.params = TransportParameters(k_consume_mg_per_j=case.params.k_consume_mg_per_j)
    case.wet_mu_dry = None if case.wet is None else 0.3
    assert_matches_oracle(case, exact=BIT_EXACT)


def test_kernel_bit_exact_fixed_case() -> None:
    """A deterministic, moderately large case: equality is exact, not to rounding."""
    rng = np.random.default_rng(20240611)
    n_wheels, n_seg = 4, 400
    q = rng.uniform(0.0, 1500.0, (n_wheels, n_seg))
    q[:, 50:120] = 0.0
    q[2] = 0.0
    q[rng.random((n_wheels, n_seg)) < 0.1] = 0.0
    rail = np.where(rng.random(n_seg) < 0.5, 0.0, rng.uniform(0.0, 150.0, n_seg))
    segs = [0, 33, 130, 250]
    case = Case(
        boundaries=[0, 33, 60, 131, 250, 399, 400],
        rail_mg=rail,
        q_max_j=q,
        area_mm2=rng.uniform(20.0, 200.0, (n_wheels, n_seg)),
        dose_seg=segs,
        dose_mg=rng.uniform(0.0, 200.0, (n_wheels, len(segs))),
        wheel_mg_in=None,
        record_wheels=(0, 3, 2),
        params=TransportParameters(),
        dx_m=1.0,
    )
    assert_matches_oracle(case, exact=True)


@SETTINGS
@given(kernel_cases(max_wheels=6, max_seg=40), st.lists(st.booleans(), min_size=5, max_size=5))
def test_kernel_matches_oracle_with_alike_wheels(case: Case, alike: list[bool]) -> None:
    """Wheels in flange contact on the same segments as the wheel before them (alike
    wheelsets, the common case of a real train) pass side by side in the kernel, one segment
    behind: still the oracle's numbers, bit for bit, with and without losses, doses,
    boundaries, records and rain."""
    q = case.q_max_j.copy()
    for w in range(1, case.n_wheels):
        if alike[w - 1]:  # wheel w touches where wheel w - 1 does, with loads of its own
            q[w] = np.where(q[w - 1] > 0.0, np.maximum(q[w], 0.5) + 0.25 * w, 0.0)
    case.q_max_j = q
    if case.area_mm2 is not None:
        case.area_mm2 = np.where(q > 0.0, case.area_mm2, 50.0)
    assert_matches_oracle(case, exact=BIT_EXACT)


def test_kernel_alike_wheels_fixed_case() -> None:
    """Six alike wheels over greased and dry stretches, with doses and zone boundaries in
    the gaps and the runs, fling-off losses on: equal to the oracle, exactly (the wheels'
    terms added to each segment and boundary in wheel order)."""
    rng = np.random.default_rng(20261225)
    n_wheels, n_seg = 6, 300
    touch = np.ones(n_seg, dtype=bool)
    touch[40:90] = False
    touch[150:152] = False
    touch[200:260] = False
    q = np.where(touch, rng.uniform(200.0, 1500.0, (n_wheels, n_seg)), 0.0)
    rail = np.where(rng.random(n_seg) < 0.9, rng.uniform(0.0, 300.0, n_seg), 0.0)
    segs = [5, 41, 60, 151, 210, 299]
    case = Case(
        boundaries=[0, 5, 40, 41, 89, 90, 150, 205, 299, 300],
        rail_mg=rail,
        q_max_j=q,
        area_mm2=rng.uniform(20.0, 200.0, (n_wheels, n_seg)),
        dose_seg=segs,
        dose_mg=rng.uniform(0.0, 40.0, (n_wheels, len(segs))) * rng.uniform(0.01, 3.0, (n_wheels, 1)),
        wheel_mg_in=np.array([0.0, 3.0, 0.7, 11.0, 0.01, 5.0]),  # sums that round by order
        record_wheels=(),
        params=TransportParameters(off_contact_loss_per_m=0.002),
        dx_m=1.0,
    )
    assert_matches_oracle(case, exact=True)
    case.record_wheels = (1,)  # a recorded wheel walks alone; the others pair around it
    assert_matches_oracle(case, exact=True)


# ----- chunking ------------------------------------------------------------------------------
@SETTINGS
@given(kernel_cases(), st.lists(st.floats(0.0, 1.0), max_size=4))
def test_chunking_invariance(case: Case, cut_shares: list[float]) -> None:
    """Running the track chunk by chunk, carrying the wheels' lubricant on, changes no bit."""
    whole_rail, whole = run_kernel(case)

    n_seg = case.n_seg
    cuts = sorted({0, n_seg, *(int(share * n_seg) for share in cut_shares)})
    rail = case.rail_mg.copy()
    carried = case.wheel_mg_in
    parts: list[RailPassageOutput] = []
    for lo, hi in zip(cuts, cuts[1:], strict=False):
        inside = [k for k, s in enumerate(case.dose_seg) if lo <= s < hi]
        out = transport_rail(
            rail[lo:hi],  # a contiguous view: updated in place
            case.q_max_j[:, lo:hi],
            KernelParameters.from_params(case.params, case.dx_m, case.wet_mu_dry),
            area_mm2=None if case.area_mm2 is None else case.area_mm2[:, lo:hi],
            dose_seg=[case.dose_seg[k] - lo for k in inside],
            dose_mg=case.dose_mg[:, inside],
            wheel_mg_in=carried,
            record_wheels=case.record_wheels,
            wet=None if case.wet is None else case.wet[lo:hi],
        )
        carried = out.wheel_exit_mg
        parts.append(out)

    assert np.array_equal(rail, whole_rail)
    assert carried is not None
    assert np.array_equal(carried, whole.wheel_exit_mg)
    for name in ("energy_j", "consumed_mg", "wear_ug", "off_contact_lost_mg"):
        chunked = np.concatenate([getattr(p, name) for p in parts])
        assert np.array_equal(chunked, getattr(whole, name)), name
    for name in ("mu_rec", "wheel_rec"):
        chunked = np.concatenate([getattr(p, name) for p in parts], axis=1)
        assert np.array_equal(chunked, getattr(whole, name), equal_nan=True), name


def test_explicit_runs_equal_derived_runs() -> None:
    rng = np.random.default_rng(3)
    q = np.where(rng.random((3, 60)) < 0.4, 0.0, rng.uniform(1.0, 900.0, (3, 60)))
    rail = rng.uniform(0.0, 20.0, 60)
    a, b = rail.copy(), rail.copy()
    params = KernelParameters.from_params(TransportParameters(), 1.0)
    out_a = transport_rail(a, q, params, dose_seg=[5], dose_mg=[[9.0], [0.0], [3.0]])
    out_b = transport_rail(
        b, q, params, runs=ContactRuns.from_q_max(q), dose_seg=[5],
        dose_mg=[[9.0], [0.0], [3.0]],
    )
    assert np.array_equal(a, b)
    assert np.array_equal(out_a.energy_j, out_b.energy_j)
    assert np.array_equal(out_a.wheel_exit_mg, out_b.wheel_exit_mg)


def test_contact_runs_csr() -> None:
    q = np.array([[0.0, 1.0, 2.0, 0.0, 3.0], [0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 1.0]])
    runs = ContactRuns.from_q_max(q)
    assert runs.ptr.tolist() == [0, 2, 2, 4]
    assert list(zip(runs.lo.tolist(), runs.hi.tolist(), strict=True)) == [
        (1, 3), (4, 5), (0, 1), (4, 5)
    ]


# ----- physics properties --------------------------------------------------------------------
@SETTINGS
@given(kernel_cases())
def test_dry_rail_without_dose_is_unchanged(case: Case) -> None:
    rail = np.zeros(case.n_seg)
    out = transport_rail(
        rail, case.q_max_j, KernelParameters.from_params(case.params, case.dx_m), area_mm2=case.area_mm2,
        record_wheels=case.record_wheels,
    )
    assert np.array_equal(rail, np.zeros(case.n_seg))
    assert np.array_equal(out.consumed_mg, np.zeros(case.n_seg))
    assert np.array_equal(out.wheel_exit_mg, np.zeros(case.n_wheels))
    expected_energy = np.zeros(case.n_seg)
    for w in range(case.n_wheels):
        expected_energy += case.params.mu_dry * case.q_max_j[w]
    assert np.array_equal(out.energy_j, expected_energy)
    for row, wheel in enumerate(case.record_wheels):
        contact = case.q_max_j[wheel] > 0.0
        assert np.all(out.mu_rec[row][contact] == case.params.mu_dry)
        assert np.all(np.isnan(out.mu_rec[row][~contact]))
        assert np.array_equal(out.wheel_rec[row], np.zeros(case.n_seg))


@pytest.mark.parametrize("s_wheel", [0.75, 0.5, 0.9])
def test_geometric_decay_on_clean_rail(s_wheel: float) -> None:
    """Seed 000's "exponential decrease": negligible consumption, factor s_wheel per segment."""
    params = TransportParameters(s_wheel=s_wheel)
    n_seg, dose = 30, 5000.0
    q = np.full((1, n_seg), 1e-12)
    rail = np.zeros(n_seg)
    out = transport_rail(
        rail, q, KernelParameters.from_params(params, 1.0), dose_seg=[0], dose_mg=[[dose]], record_wheels=(0,)
    )
    expected_wheel = dose * s_wheel ** np.arange(n_seg)
    np.testing.assert_allclose(out.wheel_rec[0], expected_wheel, rtol=1e-9)
    np.testing.assert_allclose(rail, (1.0 - s_wheel) * expected_wheel, rtol=1e-9)
    np.testing.assert_allclose(out.wheel_exit_mg[0], dose * s_wheel**n_seg, rtol=1e-9)
    # the lubricant is shared, not created: the rail got what the wheel lost
    assert math.isclose(rail.sum() + out.wheel_exit_mg[0] + out.consumed_mg.sum(), dose,
                        rel_tol=1e-12)


def test_dose_out_of_contact_is_carried_on() -> None:
    """A dose on a wheel not yet in flange contact rides on into the contact (SPEC §1 step 1-2)."""
    params = TransportParameters()
    q = np.array([[0.0, 0.0, 0.0, 500.0, 500.0]])
    rail = np.zeros(5)
    out = transport_rail(rail, q, KernelParameters.from_params(params, 1.0), dose_seg=[1], dose_mg=[[80.0]],
                         record_wheels=(0,))
    assert out.wheel_rec[0].tolist()[:4] == [0.0, 80.0, 80.0, 80.0]
    assert rail[:3].tolist() == [0.0, 0.0, 0.0]
    assert rail[3] > 0.0 and rail[4] > 0.0
    assert np.isnan(out.mu_rec[0, :3]).all() and out.mu_rec[0, 3] == params.mu_lub


def test_lubricant_rides_across_a_tangent() -> None:
    """Out of contact nothing is picked up or left: wheel_mg is unchanged over the gap."""
    params = TransportParameters()
    q = np.array([[300.0, 0.0, 0.0, 0.0, 300.0]])
    rail = np.array([40.0, 7.0, 7.0, 7.0, 0.0])
    out = transport_rail(rail, q, KernelParameters.from_params(params, 1.0), record_wheels=(0,))
    assert out.wheel_rec[0, 1] == out.wheel_rec[0, 2] == out.wheel_rec[0, 3] == out.wheel_rec[0, 4]
    assert out.wheel_rec[0, 1] > 0.0
    assert rail[1:4].tolist() == [7.0, 7.0, 7.0]
    assert rail[4] > 0.0


def test_full_consumption_clamps_at_zero() -> None:
    params = TransportParameters(k_consume_mg_per_j=1.0)
    rail = np.array([2.0])
    kernel = KernelParameters.from_params(params, 1.0)
    out = transport_rail(rail, np.array([[3000.0]]), kernel, record_wheels=(0,))
    assert rail.tolist() == [0.0]
    assert out.consumed_mg.tolist() == [2.0]
    assert out.wheel_exit_mg.tolist() == [0.0]


def test_rail_is_updated_in_place_and_inputs_are_not() -> None:
    params = TransportParameters()
    q = np.full((2, 4), 200.0)
    q_copy = q.copy()
    wheel_in = np.array([10.0, 0.0])
    rail = np.zeros(4)
    out = transport_rail(rail, q, KernelParameters.from_params(params, 1.0), wheel_mg_in=wheel_in)
    assert rail.sum() > 0.0
    assert np.array_equal(q, q_copy)
    assert wheel_in.tolist() == [10.0, 0.0]
    assert out.wheel_exit_mg is not wheel_in


# ----- validation ----------------------------------------------------------------------------
PARAMS = TransportParameters()
KERNEL = KernelParameters.from_params(PARAMS, 1.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"q_max_j": np.zeros(4)}, "wheels × segments"),
        ({"q_max_j": np.zeros((2, 5))}, r"\(2, 5\) and \(4,\)"),
        ({"rail_mg": np.zeros(4, dtype=np.float32)}, "float64"),
        ({"rail_mg": np.zeros(8)[::2]}, "contiguous"),
        ({"area_mm2": np.full((2, 3), 50.0)}, "area_mm2"),
        ({"area_mm2": np.zeros((2, 4))}, "area_mm2 must be positive"),
        ({"area_mm2": np.full((2, 4), np.nan)}, "area_mm2 must be positive"),
        ({"dose_seg": [2, 2], "dose_mg": np.ones((2, 2))}, "strictly increasing"),
        ({"dose_seg": [3, 1], "dose_mg": np.ones((2, 2))}, "strictly increasing"),
        ({"dose_seg": [4], "dose_mg": np.ones((2, 1))}, "segment indices on the rail"),
        ({"dose_seg": [-1], "dose_mg": np.ones((2, 1))}, "segment indices on the rail"),
        ({"dose_seg": [1], "dose_mg": [[1.0], [-0.5]]}, "non-negative"),
        ({"dose_seg": [1], "dose_mg": [[np.nan], [1.0]]}, "finite"),
        ({"dose_seg": [1], "dose_mg": [[np.inf], [1.0]]}, "finite"),
        ({"dose_seg": [1, 2], "dose_mg": np.ones(3)}, "reshape|dose_mg"),
    ],
)
def test_invalid_input_raises(kwargs: dict, match: str) -> None:
    args = {"rail_mg": np.zeros(4), "q_max_j": np.full((2, 4), 100.0)}
    args.update(kwargs)
    rail, q = args.pop("rail_mg"), args.pop("q_max_j")
    with pytest.raises(ValueError, match=match):
        transport_rail(rail, q, KERNEL, **args)


def test_transposed_dose_mg_is_rejected() -> None:
    q = np.full((3, 4), 100.0)
    with pytest.raises(ValueError, match="dose_mg"):
        transport_rail(np.zeros(4), q, KERNEL, dose_seg=[0, 2], dose_mg=np.ones((2, 3)))


def test_wheel_mg_in_of_wrong_length_is_rejected() -> None:
    q = np.full((3, 4), 100.0)
    with pytest.raises(ValueError, match="wheel_mg_in"):
        transport_rail(np.zeros(4), q, KERNEL, wheel_mg_in=np.ones(5))


def test_record_wheels_out_of_range_is_rejected() -> None:
    q = np.full((3, 4), 100.0)
    with pytest.raises(ValueError, match="record_wheels"):
        transport_rail(np.zeros(4), q, KERNEL, record_wheels=(3,))


def test_negative_q_max_is_rejected() -> None:
    q = np.array([[-5.0, 100.0, 100.0, 100.0]])
    with pytest.raises(ValueError, match="q_max_j"):
        transport_rail(np.full(4, 10.0), q, KERNEL)


# ----- friction law --------------------------------------------------------------------------
def exp_mu(v: float, params: TransportParameters) -> float:
    """``contact_mu`` with the saturation shortcut off: exp evaluated at every ``v``."""
    return contact_mu(v, FrictionLaw.from_params(params)._replace(saturation_mg=math.inf))


def test_saturation_mg_defaults() -> None:
    """About 75 mg with the defaults (SPEC §1); it is a safe bound: mu is mu_lub above it."""
    params = TransportParameters()
    sat = saturation_mg(params)
    assert 75.0 <= sat <= 77.5
    assert exp_mu(sat, params) == params.mu_lub
    assert exp_mu(math.nextafter(sat, math.inf), params) == params.mu_lub
    assert exp_mu(sat + 1e-9, params) == params.mu_lub
    assert exp_mu(sat * 10.0, params) == params.mu_lub
    # not so generous that the law is still above mu_lub well below the bound
    assert exp_mu(sat - 2.0 / params.c_per_mg, params) > params.mu_lub
    assert friction_mu(sat - 2.0 / params.c_per_mg, params) > params.mu_lub
    assert friction_mu(0.0, params) == params.mu_dry


def test_friction_mu_is_seed_000_eq_1() -> None:
    """The field and the scalar law against the formula written out here (seed 000 eq. (1))."""
    params = TransportParameters(mu_lub=0.1, mu_dry=0.6, c_per_mg=0.25)
    v = [0.0, 0.5, 1.0, 4.0, 10.0, 40.0, 200.0]
    expected = [0.6 if x == 0.0 else min(0.6, 0.1 + 0.5 * math.exp(-0.25 * x)) for x in v]
    assert friction_mu(np.array(v), params).tolist() == expected
    law = FrictionLaw.from_params(params)
    assert [contact_mu(x, law) for x in v] == expected
    assert contact_mu(math.nan, law) == 0.6  # no lubricant known: dry


@settings(max_examples=100, deadline=None)
@given(transport_params(), st.floats(0.0, 50.0))
def test_saturation_is_exact_for_any_parameters(params: TransportParameters, extra: float) -> None:
    sat = saturation_mg(params)
    assert sat > 0.0
    v = sat + extra / params.c_per_mg
    assert friction_mu(v, params) == params.mu_lub
    lub_plus = params.mu_lub + (params.mu_dry - params.mu_lub) * math.exp(-params.c_per_mg * v)
    assert lub_plus == params.mu_lub


@settings(max_examples=100, deadline=None)
@given(transport_params(), st.lists(st.floats(0.0, 1e4), min_size=1, max_size=30))
def test_friction_mu_is_bounded_and_decreasing(
    params: TransportParameters, lubricant: list[float]
) -> None:
    v = np.sort(np.array(lubricant))
    mu = friction_mu(v, params)
    # within one ulp of mu_dry: see test_friction_mu_never_exceeds_mu_dry
    assert np.all(mu >= params.mu_lub) and np.all(mu <= np.nextafter(params.mu_dry, 2.0))
    assert np.all(np.diff(mu) <= 0.0)


def test_friction_mu_defaults_dry_is_exactly_mu_dry() -> None:
    params = TransportParameters()
    assert friction_mu(0.0, params) == params.mu_dry
    assert friction_mu(1e-300, params) == params.mu_dry
    assert friction_mu(1e-3, params) < params.mu_dry


def test_friction_mu_never_exceeds_mu_dry() -> None:
    params = TransportParameters(mu_lub=0.3, mu_dry=0.81639999870554)
    assert friction_mu(1e-300, params) <= params.mu_dry


def test_friction_mu_matches_kernel_bit_for_bit() -> None:
    """The published field mu(rail_mg) equals the mu a clean wheel meets in the kernel."""
    # s_wheel tiny: the wheel takes (almost) nothing on, so it meets each segment clean
    params = TransportParameters(s_wheel=1e-300)
    lubricant = np.linspace(1e-3, 80.0, 4001)
    rail = lubricant.copy()
    q = np.full((1, lubricant.size), 1e-12)
    out = transport_rail(rail, q, KernelParameters.from_params(params, 1.0), record_wheels=(0,))
    assert np.all(out.wheel_rec[0] < 1e-290)
    assert np.array_equal(friction_mu(lubricant, params), out.mu_rec[0])


def test_tiny_mu_lub_is_refused_so_saturation_mg_stays_finite() -> None:
    with pytest.raises(ValidationError, match="mu_lub"):
        TransportParameters(mu_lub=1e-320)
    params = TransportParameters(mu_lub=0.001, mu_dry=0.45)
    assert 0.0 < saturation_mg(params) < 200.0


# ----- losses out of contact and rain (docs/model.md, Losses and weather) -------------------
@pytest.mark.parametrize("dx_m", [0.25, 0.5, 1.0, 2.0, 4.0])
def test_off_contact_loss_is_the_closed_form_at_any_dx(dx_m: float) -> None:
    """A wheel rolling 100 m out of contact keeps W exp(-lambda 100 m), whatever dx."""
    n_seg = int(round(100.0 / dx_m))
    params = TransportParameters(off_contact_loss_per_m=0.002)
    out = transport_rail(
        np.zeros(n_seg), np.zeros((2, n_seg)), KernelParameters.from_params(params, dx_m),
        wheel_mg_in=np.array([50.0, 8.0]),
    )
    expected = np.array([50.0, 8.0]) * math.exp(-0.2)  # hand-computed: exp(-0.002 * 100)
    np.testing.assert_allclose(out.wheel_exit_mg, expected, rtol=1e-12)
    assert math.isclose(out.off_contact_lost_mg.sum(), 58.0 * (1.0 - math.exp(-0.2)),
                        rel_tol=1e-12)
    # what the wheels lose is lost, not put on the rail
    assert out.energy_j.sum() == 0.0


@pytest.mark.parametrize("dx_m", [0.25, 1.0, 4.0])
def test_losses_on_oracle_at_several_dx(dx_m: float) -> None:
    """A fixed mixed case with losses and rain: kernel == oracle bit for bit at each dx."""
    rng = np.random.default_rng(11)
    n_wheels, n_seg = 4, int(400 / dx_m)
    q = rng.uniform(0.0, 1500.0 * dx_m, (n_wheels, n_seg))
    q[:, n_seg // 8: n_seg // 3] = 0.0
    q[rng.random((n_wheels, n_seg)) < 0.2] = 0.0
    case = Case(
        rail_mg=np.where(rng.random(n_seg) < 0.5, 0.0, rng.uniform(0.0, 150.0 * dx_m, n_seg)),
        q_max_j=q, area_mm2=None, dose_seg=[0, n_seg // 5],
        dose_mg=rng.uniform(0.0, 200.0, (n_wheels, 2)), wheel_mg_in=None, record_wheels=(1,),
        params=TransportParameters(off_contact_loss_per_m=0.002), dx_m=dx_m,
        wet=np.arange(n_seg) > n_seg // 2, wet_mu_dry=0.3,
    )
    assert_matches_oracle(case, exact=True)
    _, out = run_kernel(case)
    assert out.off_contact_lost_mg.sum() > 0.0


def test_rain_moves_the_dry_value_only_where_it_rains() -> None:
    """A dry contact dissipates wet_mu_dry q where wet, mu_dry q elsewhere."""
    q = np.full((1, 4), 100.0)
    params = KernelParameters.from_params(TransportParameters(), 1.0, wet_mu_dry=0.3)
    out = transport_rail(np.zeros(4), q, params, wet=[False, True, True, False],
                         record_wheels=(0,))
    assert out.mu_rec[0].tolist() == [0.45, 0.3, 0.3, 0.45]
    assert out.energy_j.tolist() == [45.0, 30.0, 30.0, 45.0]
    with pytest.raises(ValueError, match="one flag per segment"):
        transport_rail(np.zeros(4), q, params, wet=[True])
