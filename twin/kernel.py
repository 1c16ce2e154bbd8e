"""The lubricant transport kernel of seed 000, section 2 (SPEC §1).

Three levels, after stumpy: ``_transport_rail`` is the numba kernel (arrays, scalars and named
tuples of them only, writes into preallocated outputs, no allocation in the loop);
``transport_rail`` validates, prepares and calls it; ``twin.model.TwinModel`` holds the state
on top. The friction law is ``twin.friction.contact_mu``, the one the published field uses.

One call advances one rail through one passage: every flange-contact wheel of the train runs
over the rail in order, front wheel first, segment by segment in the direction of travel.
For wheel ``w`` at segment ``i`` (SPEC §1 steps 1-4):

1. a dose at ``i`` is added to ``wheel_mg`` (even out of flange contact; it is carried on);
2. out of flange contact (``q_max[w, i] == 0``) the wheel keeps ``exp(-lambda dx)`` of its
   load, the rest is lost (fling-off; ``lambda`` = ``off_contact_loss_per_m``, 1/m, 0 by
   default: then nothing else happens);
3. in flange contact, with ``total = wheel_mg + rail_mg[i]`` (mg) and the contact's
   lubricant per metre ``v = wheel_mg / 1 m + rail_mg[i] / dx`` (mg/m):
   ``mu = mu_lub + (mu_dry - mu_lub) exp(-c v)`` (seed 000 eq. (1), corrected; on a
   segment where it rains, ``wet[i]``, the wet law with ``wet_mu_dry`` in place of mu_dry),
   ``E = mu q_max[w, i]`` (J; ``q_max`` is per segment, so E scales with dx),
   ``C = min(total, k_consume E)`` (mg; seed 000, 0.003 mg/J), ``total -= C``,
   ``wheel_mg = s**n wheel_mg + p_n (rail_mg[i] - C)`` (clamped to 0..total) and
   ``rail_mg[i] = total - wheel_mg``: the seed's split ``s_wheel`` = 0.75 per metre applied
   over the segment's ``n = dx / 1 m`` metres (``segment_shares``); at dx = 1 m exactly the
   seed's ``wheel_mg = s_wheel total``;
   a dry contact (``total == 0``) dissipates ``mu_dry q_max`` and moves nothing;
4. ``wheel_mg`` moves on to ``i + 1``.

Zone balance (docs/model.md "Per zone"): at each of the given ``boundaries`` (travel-order
indices, boundary ``j`` just before segment ``j``, ``n_seg`` the rail's end) every wheel adds
the load it carries there, before segment ``j``'s dose, to ``boundary_flux_mg`` — what the
wheels carry across a zone's edge. The fast path counts the boundaries in the gaps it jumps
(no contact, no loss there: only doses change a load, taken in segment order).

Work is skipped only where nothing can change: segments out of flange contact are jumped
over by precomputed contact runs (doses there are still applied; with off-contact losses on,
a wheel carrying lubricant walks the gap segment by segment, one carrying none loses nothing
and jumps; a recorded wheel walks every segment), and ``exp`` is skipped
where its result is exactly ``mu_lub`` in float64 (``twin.friction.saturation_mg``).

Two consecutive wheels in flange contact on the same segments (alike wheelsets, most of a
train) pass side by side, the second one segment behind the first: it meets every segment's
rail as the first left it and every output element gets the first wheel's term before the
second's, so the numbers are those of one wheel after the other, bit for bit
(``tests/twin/test_kernel.py``), while the processor overlaps the two wheels' chains of
dependent steps.

At dx = 1 m every step is the seed's own arithmetic, bit for bit; docs/transport.md derives
the per-metre form and measures how far results move with dx.
"""

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from schemas.parameters import TransportParameters
from twin.friction import FrictionLaw, contact_mu
from twin.jit import jit
from twin.wear import wear_rate_ug_per_m_mm2

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


class ContactRuns(NamedTuple):
    """Runs of consecutive flange-contact segments per wheel, in CSR form.

    Wheel ``w`` is in flange contact on segments ``lo[r] <= i < hi[r]`` for
    ``ptr[w] <= r < ptr[w + 1]``.
    """

    ptr: IntArray
    lo: IntArray
    hi: IntArray

    @classmethod
    def from_q_max(cls, q_max_j: FloatArray) -> "ContactRuns":
        """The runs where ``q_max_j > 0``, per wheel (row)."""
        ptr = [0]
        lo: list[int] = []
        hi: list[int] = []
        for row in q_max_j:
            contact = np.concatenate(([False], row > 0.0, [False]))
            edges = np.flatnonzero(np.diff(contact.astype(np.int8)))
            lo.extend(edges[0::2].tolist())
            hi.extend(edges[1::2].tolist())
            ptr.append(len(lo))
        return cls(
            np.asarray(ptr, dtype=np.int64),
            np.asarray(lo, dtype=np.int64),
            np.asarray(hi, dtype=np.int64),
        )


class RailPassageOutput(NamedTuple):
    """What one rail's passage produced, all arrays in travel order (segment 0 met first).

    ``mu_rec``/``wheel_rec`` hold one row per recorded wheel: ``wheel_rec[r, i]`` is the
    lubricant (mg) the wheel brings into segment ``i`` after any dose there, ``mu_rec[r, i]``
    the friction coefficient it met there (NaN where it is not in flange contact). The kernel
    writes into it (``wheel_exit_mg`` holds the lubricant each wheel brings in until then).
    """

    energy_j: FloatArray
    consumed_mg: FloatArray
    wear_ug: FloatArray
    wheel_exit_mg: FloatArray
    mu_rec: FloatArray
    wheel_rec: FloatArray
    off_contact_lost_mg: FloatArray
    """Lubricant the wheels lost out of flange contact, per segment (mg)."""
    boundary_flux_mg: FloatArray
    """Per boundary (``boundary_seg``), the lubricant every wheel carries across it (mg): the
    sum over wheels of the load it brings to that segment before the dose there (at boundary
    ``n_seg``, the load it leaves the rail with)."""

    @classmethod
    def empty(
        cls, wheel_mg_in: FloatArray, n_seg: int, n_records: int, n_boundaries: int = 0
    ) -> "RailPassageOutput":
        """Zeroed outputs (NaN mu records) for a passage whose wheels bring ``wheel_mg_in``."""
        return cls(
            energy_j=np.zeros(n_seg),
            consumed_mg=np.zeros(n_seg),
            wear_ug=np.zeros(n_seg),
            wheel_exit_mg=wheel_mg_in,
            mu_rec=np.full((n_records, n_seg), np.nan),
            wheel_rec=np.zeros((n_records, n_seg)),
            off_contact_lost_mg=np.zeros(n_seg),
            boundary_flux_mg=np.zeros(n_boundaries),
        )


REFERENCE_LENGTH_M = 1.0
"""The length (m) the seed's per-segment quantities refer to: seed 000 discretises in 1 m
segments, so its share ``s_wheel`` is per metre of rolling and its contact lubricant ``V`` is
what one metre of contact holds (docs/transport.md)."""


class KernelParameters(NamedTuple):
    """Everything scalar the kernel needs, built once per line (``from_params``)."""

    friction: FrictionLaw
    k_consume_mg_per_j: float
    """Lubricant consumed per joule of friction energy (mg/J; seed 000, 0.003)."""
    s_wheel: float
    """Share of the wheel's own load it keeps over one segment (-): ``s ** (dx / 1 m)``, the
    seed's per-metre share ``s`` (0.75) applied ``dx / 1 m`` times."""
    dx_m: float
    """Segment length (m)."""
    per_m: float
    """``1 m / dx`` (-): a segment's rail lubricant (mg) times it is its lubricant per metre."""
    pickup: float
    """Share of the segment's rail lubricant, less what is consumed, that the wheel leaves the
    segment with (-): ``s (1 - s ** n) / ((1 - s) n)``, ``n = dx / 1 m`` (docs/transport.md)."""
    seed_step: bool
    """dx is exactly 1 m: the kernel evaluates the seed's own ``s * (wheel + rail - consumed)``
    (the general form's value in exact arithmetic), so seed-000 results stay bit for bit."""
    off_keep: float
    """Share of its load a wheel keeps over one segment out of flange contact (-):
    ``exp(-off_contact_loss_per_m dx)``; 1 without losses."""
    lossy: bool
    """``off_keep < 1``: every wheel walks every segment (contact runs are not jumped over)."""
    friction_wet: FrictionLaw
    """The law on a segment where it rains (``wet_mu_dry`` in place of mu_dry; the dry law
    when ``wet_mu_dry`` is not set)."""

    @classmethod
    def from_params(
        cls, params: TransportParameters, dx_m: float, wet_mu_dry: float | None = None
    ) -> "KernelParameters":
        """The kernel parameters of a parameter set on segments of ``dx_m`` (m).

        ``wet_mu_dry``: mu of an unlubricated contact while it rains (``WeatherParameters``).
        """
        dx = float(dx_m)
        if not (math.isfinite(dx) and dx > 0.0):
            raise ValueError(f"segment length dx_m must be finite and > 0 (m), got {dx_m!r}")
        share, pickup = segment_shares(params.s_wheel, dx)
        law = FrictionLaw.from_params(params)
        wet = law if wet_mu_dry is None else FrictionLaw.from_params(
            params.model_copy(update={"mu_dry": wet_mu_dry})
        )
        off_keep = math.exp(-params.off_contact_loss_per_m * dx)
        return cls(
            law, params.k_consume_mg_per_j, share, dx,
            REFERENCE_LENGTH_M / dx, pickup, dx == REFERENCE_LENGTH_M,
            off_keep, off_keep < 1.0, wet,
        )


def segment_shares(s_wheel_per_m: float, dx_m: float) -> tuple[float, float]:
    """What the wheel leaves a segment of ``dx_m`` (m) with: (of its own load, of the rail's).

    The seed's step over one metre is ``W' = s (W + r - c)`` (r the rail's lubricant, c the
    consumption, mg per metre). ``n`` such steps over uniform ``r`` and ``c`` give
    ``W_n = s**n W + (r - c) (s + s**2 + ... + s**n) = s**n W + (R - C) s (1 - s**n) / ((1 - s) n)``
    with ``R = n r``, ``C = n c`` the segment's totals: the shares ``s**n`` and
    ``s (1 - s**n) / ((1 - s) n)``, for any real ``n = dx / 1 m`` (both ``s`` at n = 1).
    """
    n = dx_m / REFERENCE_LENGTH_M
    s = s_wheel_per_m
    return float(s**n), float(s * (1.0 - s**n) / ((1.0 - s) * n))


DEFAULT_AREA_MM2 = 50.0
"""Contact area for the wear index when none is given (mm²; ``ContactParameters`` default)."""


def check_contact(q_max_j: FloatArray, area_mm2: FloatArray | None) -> None:
    """Refuse contact conditions the kernel cannot use.

    ``q_max_j`` must be finite and >= 0 (J), the area positive (mm²) and shaped like it.
    """
    if not np.all(np.isfinite(q_max_j)) or np.any(q_max_j < 0.0):
        raise ValueError("q_max_j must be finite and non-negative (J); 0 means no flange contact")
    if area_mm2 is not None and (
        np.shape(area_mm2) != q_max_j.shape or not np.all(np.asarray(area_mm2) > 0.0)
    ):
        raise ValueError("area_mm2 must be positive (mm²) and shaped like q_max_j")


@jit
def _contact_step(
    wheel_mg: float, rail_mg: float, q_j: float, area_mm2: float, p: KernelParameters,
    wet: bool,
) -> tuple[float, float, float, float, float, float]:
    """One wheel in flange contact over one segment: (wheel, rail, mu, E, consumed, wear).

    ``wheel_mg`` is the wheel's load (mg), ``rail_mg`` the segment's (mg over ``dx``); the law
    sees the contact's lubricant per metre, ``wheel_mg / 1 m + rail_mg / dx`` (mg/m). The
    clamps keep both bodies non-negative where consumption exceeds the rail's share.
    """
    total = wheel_mg + rail_mg
    mu = contact_mu(wheel_mg + rail_mg * p.per_m, p.friction_wet if wet else p.friction)
    energy = mu * q_j
    if total > 0.0:
        consumed = min(total, p.k_consume_mg_per_j * energy)
        total -= consumed
        if p.seed_step:  # the seed's step, bit for bit
            wheel_mg = p.s_wheel * total
        else:  # the seed's per-metre steps over the segment's dx metres (segment_shares)
            wheel_mg = min(total, max(0.0, p.s_wheel * wheel_mg + p.pickup * (rail_mg - consumed)))
        rail_mg = total - wheel_mg
    else:  # a dry contact dissipates mu_dry q_max and moves nothing
        consumed = 0.0
    # thesis eq. 22 with Iw = E / (dx A) (N/mm²); wear mass = rate * dx * A (µg)
    wear = wear_rate_ug_per_m_mm2(energy / (p.dx_m * area_mm2)) * p.dx_m * area_mm2
    return wheel_mg, rail_mg, mu, energy, consumed, wear


@jit
def _gap(
    w: int, i: int, lo: int, carried: float, k: int, kb: int, dose_seg: IntArray,
    dose_mg: FloatArray, boundary_seg: IntArray, flux: FloatArray, off_lost: FloatArray,
    p: KernelParameters,
) -> tuple[float, int, int]:
    """Wheel ``w`` from segment ``i`` up to ``lo`` (exclusive), out of flange contact there.

    Doses and boundaries are taken in segment order, a boundary before its segment's dose;
    returns the wheel's load and the next dose's and boundary's indices ``(carried, k, kb)``.
    Without off-contact losses only doses change the load, so the gap is jumped. With them
    a wheel carrying lubricant keeps ``off_keep`` of it per segment, segment by segment (the
    same products as a walk over every segment, so the same bits); a wheel carrying nothing
    loses nothing (``0 * off_keep`` is 0) and jumps to the next dose.
    """
    n_doses = dose_seg.shape[0]
    n_bnd = boundary_seg.shape[0]
    if not p.lossy:
        while True:
            if kb < n_bnd and boundary_seg[kb] < lo and (
                k >= n_doses or boundary_seg[kb] <= dose_seg[k]
            ):
                flux[kb] += carried
                kb += 1
            elif k < n_doses and dose_seg[k] < lo:
                carried += dose_mg[w, k]
                k += 1
            else:
                break
        return carried, k, kb
    while i < lo:
        if carried == 0.0:  # nothing to lose up to the next dose; boundaries there add 0
            nxt = lo
            if k < n_doses and dose_seg[k] < lo:
                nxt = dose_seg[k]
            while kb < n_bnd and boundary_seg[kb] < nxt:
                flux[kb] += carried
                kb += 1
            i = nxt
            if i >= lo:
                break
        if kb < n_bnd and boundary_seg[kb] == i:
            flux[kb] += carried
            kb += 1
        if k < n_doses and dose_seg[k] == i:
            carried += dose_mg[w, k]
            k += 1
        kept = carried * p.off_keep
        off_lost[i] += carried - kept
        carried = kept
        i += 1
    return carried, k, kb


@jit
def _gap_pair(
    a: int, b: int, i: int, lo: int, ca: float, cb: float, k: int, kb: int,
    dose_seg: IntArray, dose_mg: FloatArray, boundary_seg: IntArray, flux: FloatArray,
    off_lost: FloatArray, p: KernelParameters,
) -> tuple[float, float, int, int]:
    """``_gap`` for two wheels ``a`` then ``b`` over the same segments, side by side.

    Every element gets ``a``'s term before ``b``'s, as when ``a`` passes first: the same
    sums. The two loads' losses are two independent chains of products, which the processor
    overlaps (one wheel's chain alone waits on each multiplication).
    """
    n_doses = dose_seg.shape[0]
    n_bnd = boundary_seg.shape[0]
    if not p.lossy:
        while True:
            if kb < n_bnd and boundary_seg[kb] < lo and (
                k >= n_doses or boundary_seg[kb] <= dose_seg[k]
            ):
                flux[kb] += ca
                flux[kb] += cb
                kb += 1
            elif k < n_doses and dose_seg[k] < lo:
                ca += dose_mg[a, k]
                cb += dose_mg[b, k]
                k += 1
            else:
                break
        return ca, cb, k, kb
    keep = p.off_keep
    while i < lo:
        if ca == 0.0 and cb == 0.0:  # nothing to lose up to the next dose
            nxt = lo
            if k < n_doses and dose_seg[k] < lo:
                nxt = dose_seg[k]
            while kb < n_bnd and boundary_seg[kb] < nxt:
                flux[kb] += ca
                flux[kb] += cb
                kb += 1
            i = nxt
            if i >= lo:
                break
        if kb < n_bnd and boundary_seg[kb] == i:
            flux[kb] += ca
            flux[kb] += cb
            kb += 1
        if k < n_doses and dose_seg[k] == i:
            ca += dose_mg[a, k]
            cb += dose_mg[b, k]
            k += 1
        stop = lo  # up to the next boundary or dose: the losses alone
        if kb < n_bnd and boundary_seg[kb] < stop:
            stop = boundary_seg[kb]
        if k < n_doses and dose_seg[k] < stop:
            stop = dose_seg[k]
        stop = max(stop, i + 1)
        for j in range(i, stop):
            kept_a = ca * keep
            off_lost[j] += ca - kept_a
            ca = kept_a
            kept_b = cb * keep
            off_lost[j] += cb - kept_b
            cb = kept_b
        i = stop
    return ca, cb, k, kb


@jit
def _same_runs(runs: ContactRuns, a: int, b: int) -> bool:
    """Whether wheels ``a`` and ``b`` are in flange contact on the same segments."""
    ptr, lo, hi = runs
    n = ptr[a + 1] - ptr[a]
    if ptr[b + 1] - ptr[b] != n:
        return False
    for j in range(n):  # noqa: SIM110 - a compiled loop, not a generator
        if lo[ptr[a] + j] != lo[ptr[b] + j] or hi[ptr[a] + j] != hi[ptr[b] + j]:
            return False
    return True


@jit
def _transport_rail(
    rail_mg: FloatArray,
    q_max_j: FloatArray,
    area_mm2: FloatArray,
    runs: ContactRuns,
    dose_seg: IntArray,
    dose_mg: FloatArray,
    record_row: IntArray,
    out: RailPassageOutput,
    p: KernelParameters,
    wet: BoolArray,
    boundary_seg: IntArray,
) -> None:
    n_wheels, n_seg = q_max_j.shape
    wheel_mg, mu_rec, wheel_rec = out.wheel_exit_mg, out.mu_rec, out.wheel_rec
    energy_j, consumed_mg, wear_ug = out.energy_j, out.consumed_mg, out.wear_ug
    off_lost = out.off_contact_lost_mg
    flux = out.boundary_flux_mg
    run_ptr, run_lo, run_hi = runs
    n_doses = dose_seg.shape[0]
    n_bnd = boundary_seg.shape[0]
    w = 0
    while w < n_wheels:
        a = w
        ca = wheel_mg[a]
        k_a = 0
        kb_a = 0
        row = record_row[a]
        if row >= 0:
            # A recorded wheel walks every segment so its records are complete.
            for i in range(n_seg):
                if kb_a < n_bnd and boundary_seg[kb_a] == i:  # crossing, before the dose here
                    flux[kb_a] += ca
                    kb_a += 1
                if k_a < n_doses and dose_seg[k_a] == i:
                    ca += dose_mg[a, k_a]
                    k_a += 1
                wheel_rec[row, i] = ca
                q = q_max_j[a, i]
                if q > 0.0:
                    ca, rail_mg[i], mu, energy, consumed, wear = _contact_step(
                        ca, rail_mg[i], q, area_mm2[a, i], p, wet[i]
                    )
                    mu_rec[row, i] = mu
                    energy_j[i] += energy
                    consumed_mg[i] += consumed
                    wear_ug[i] += wear
                else:
                    mu_rec[row, i] = np.nan
                    if p.lossy:
                        kept = ca * p.off_keep
                        off_lost[i] += ca - kept
                        ca = kept
            while kb_a < n_bnd:  # leaving the rail (boundary n_seg)
                flux[kb_a] += ca
                kb_a += 1
            wheel_mg[a] = ca
            w += 1
            continue
        # The next wheel runs beside this one, one segment behind, where both touch the same
        # segments (alike wheelsets): it meets each segment's rail after this one, as when it
        # follows the whole way, and the two wheels' chains of steps overlap in the processor.
        pair = w + 1 < n_wheels and record_row[w + 1] < 0 and _same_runs(runs, w, w + 1)
        b = w + 1 if pair else w
        cb = wheel_mg[b] if pair else 0.0
        k_b = 0
        kb_b = 0
        i = 0  # the first segment not yet passed
        for r in range(run_ptr[a], run_ptr[a + 1]):
            lo = run_lo[r]
            hi = run_hi[r]
            if pair:  # both wheels have passed every dose and boundary before segment i
                ca, cb, k_a, kb_a = _gap_pair(a, b, i, lo, ca, cb, k_a, kb_a, dose_seg, dose_mg,
                                            boundary_seg, flux, off_lost, p)
                k_b, kb_b = k_a, kb_a
            else:
                ca, k_a, kb_a = _gap(a, i, lo, ca, k_a, kb_a, dose_seg, dose_mg, boundary_seg, flux,
                                   off_lost, p)
            for t in range(lo, hi + 1 if pair else hi):
                if t < hi:  # wheel a at segment t
                    if kb_a < n_bnd and boundary_seg[kb_a] == t:
                        flux[kb_a] += ca
                        kb_a += 1
                    if k_a < n_doses and dose_seg[k_a] == t:
                        ca += dose_mg[a, k_a]
                        k_a += 1
                    ca, rail_mg[t], mu, energy, consumed, wear = _contact_step(
                        ca, rail_mg[t], q_max_j[a, t], area_mm2[a, t], p, wet[t]
                    )
                    energy_j[t] += energy
                    consumed_mg[t] += consumed
                    wear_ug[t] += wear
                if pair and t > lo:  # wheel b at segment t - 1, which a has left
                    s = t - 1
                    if kb_b < n_bnd and boundary_seg[kb_b] == s:
                        flux[kb_b] += cb
                        kb_b += 1
                    if k_b < n_doses and dose_seg[k_b] == s:
                        cb += dose_mg[b, k_b]
                        k_b += 1
                    cb, rail_mg[s], mu, energy, consumed, wear = _contact_step(
                        cb, rail_mg[s], q_max_j[b, s], area_mm2[b, s], p, wet[s]
                    )
                    energy_j[s] += energy
                    consumed_mg[s] += consumed
                    wear_ug[s] += wear
            i = hi
        # after the last run: the rest of the rail, its doses and boundaries below n_seg
        if pair:
            ca, cb, k_a, kb_a = _gap_pair(a, b, i, n_seg, ca, cb, k_a, kb_a, dose_seg, dose_mg,
                                        boundary_seg, flux, off_lost, p)
        else:
            ca, k_a, kb_a = _gap(a, i, n_seg, ca, k_a, kb_a, dose_seg, dose_mg, boundary_seg, flux,
                               off_lost, p)
        while kb_a < n_bnd:  # leaving the rail (boundary n_seg)
            flux[kb_a] += ca
            if pair:
                flux[kb_a] += cb
            kb_a += 1
        wheel_mg[a] = ca
        if pair:
            wheel_mg[b] = cb
        w += 2 if pair else 1


def transport_rail(
    rail_mg: FloatArray,
    q_max_j: FloatArray,
    params: KernelParameters,
    *,
    area_mm2: FloatArray | None = None,
    runs: ContactRuns | None = None,
    dose_seg: npt.ArrayLike = (),
    dose_mg: npt.ArrayLike | None = None,
    wheel_mg_in: FloatArray | None = None,
    record_wheels: tuple[int, ...] = (),
    wet: npt.ArrayLike | None = None,
    boundaries: npt.ArrayLike = (),
) -> RailPassageOutput:
    """Advance one rail through one passage, in place on ``rail_mg`` (mg per segment).

    ``q_max_j`` (wheels × segments, J) is the frictional energy per wheel and segment at
    mu = 1, zero out of flange contact; rows are wheels front to back, columns segments in
    the direction of travel. ``dose_seg`` (segment indices) with ``dose_mg`` (wheels × doses,
    mg) are the wheel doses; rail deposits are added to ``rail_mg`` by the caller before the
    call (SPEC §1 step 0). ``wheel_mg_in`` is the lubricant each wheel brings into segment 0
    (zero for a whole track; a chunk passes on the previous chunk's ``wheel_exit_mg``).
    ``area_mm2`` (wheels × segments) is the contact area for the wear index (default 50 mm²).
    ``params`` are the law's and the line's scalars (``KernelParameters.from_params``, built
    once per line). ``wet`` (segments, bool) marks where it rains: there the contact follows
    ``params.friction_wet`` (default nowhere). ``boundaries`` (strictly increasing travel-order
    indices in 0..n_seg) are where ``out.boundary_flux_mg`` adds up what every wheel carries
    across: boundary ``j`` lies before segment ``j`` (``n_seg``: the rail's end).
    """
    q = np.ascontiguousarray(q_max_j, dtype=np.float64)
    if q.ndim != 2 or rail_mg.shape != (q.shape[1],):
        raise ValueError(
            f"q_max_j must be wheels × segments matching rail_mg; got {q.shape} and {rail_mg.shape}"
        )
    if rail_mg.dtype != np.float64 or not rail_mg.flags.c_contiguous:
        raise ValueError("rail_mg must be a contiguous float64 array (it is updated in place)")
    n_wheels, n_seg = q.shape
    if runs is None:  # prepared contacts (RailContact) were checked when they were built
        check_contact(q, area_mm2)
        runs = ContactRuns.from_q_max(q)
    area = (
        np.full_like(q, DEFAULT_AREA_MM2) if area_mm2 is None
        else np.ascontiguousarray(area_mm2, np.float64)
    )
    segs, doses, carried = check_passage_inputs(n_wheels, n_seg, dose_seg, dose_mg, wheel_mg_in)
    wet_mask = np.zeros(n_seg, np.bool_) if wet is None else np.ascontiguousarray(wet, np.bool_)
    if wet_mask.shape != (n_seg,):
        raise ValueError(f"wet must hold one flag per segment ({n_seg}), got {wet_mask.shape}")
    bnd = check_boundaries(n_seg, boundaries)
    record_row = record_rows(n_wheels, record_wheels)
    out = RailPassageOutput.empty(carried, n_seg, len(record_wheels), bnd.shape[0])
    _transport_rail(rail_mg, q, area, runs, segs, np.ascontiguousarray(doses), record_row, out,
                    params, wet_mask, bnd)
    return out


def check_passage_inputs(
    n_wheels: int, n_seg: int, dose_seg: npt.ArrayLike, dose_mg: npt.ArrayLike | None,
    wheel_mg_in: npt.ArrayLike | None,
) -> tuple[IntArray, FloatArray, FloatArray]:
    """The doses and the wheels' incoming loads of one rail's passage, checked (either kernel).

    ``dose_seg``: strictly increasing segment indices; ``dose_mg``: wheels × doses, finite and
    >= 0 (mg); ``wheel_mg_in``: one finite load >= 0 per wheel (mg; zeros when not given).
    Returns ``(segments, doses, loads)`` as int64 / float64 arrays; ``ValueError`` otherwise.
    """
    segs = np.asarray(dose_seg, dtype=np.int64).reshape(-1)
    doses = np.zeros((n_wheels, 0)) if dose_mg is None else np.asarray(dose_mg, dtype=np.float64)
    if doses.shape != (n_wheels, segs.shape[0]):
        raise ValueError(
            f"dose_mg must be wheels × doses = {(n_wheels, segs.shape[0])}, got {doses.shape}"
        )
    if segs.size:
        if np.any(np.diff(segs) <= 0) or segs[0] < 0 or segs[-1] >= n_seg:
            raise ValueError("dose_seg must be strictly increasing segment indices on the rail")
        if not np.all(np.isfinite(doses)) or np.any(doses < 0.0):
            raise ValueError("dose_mg must be finite and non-negative (mg)")
    carried = np.zeros(n_wheels) if wheel_mg_in is None else np.array(wheel_mg_in, np.float64)
    if carried.shape != (n_wheels,) or not np.all(np.isfinite(carried)) or np.any(carried < 0):
        raise ValueError(
            f"wheel_mg_in must hold {n_wheels} finite non-negative values (mg), got {carried!r}"
        )
    return segs, doses, carried


def check_boundaries(n_seg: int, boundaries: npt.ArrayLike) -> IntArray:
    """Zone edges in travel order (``0..n_seg``, before segment j), strictly increasing."""
    bnd = np.asarray(boundaries, dtype=np.int64).reshape(-1)
    if bnd.size and (np.any(np.diff(bnd) <= 0) or bnd[0] < 0 or bnd[-1] > n_seg):
        raise ValueError(
            f"boundaries must be strictly increasing indices in 0..{n_seg} (before segment j; "
            f"{n_seg}: the rail's end), got {bnd.tolist()}"
        )
    return bnd


def record_rows(n_wheels: int, record_wheels: tuple[int, ...]) -> IntArray:
    """Per wheel, its row in the records (-1: not recorded); refuses repeated or unknown wheels."""
    record_row = np.full(n_wheels, -1, dtype=np.int64)
    for row, wheel in enumerate(record_wheels):
        if not 0 <= wheel < n_wheels or record_row[wheel] >= 0:
            raise ValueError(
                f"record_wheels must be distinct wheel indices in 0..{n_wheels - 1}, "
                f"got {record_wheels}"
            )
        record_row[wheel] = row
    return record_row


def transport_rail_into(
    rail_mg: FloatArray,
    q_max_j: FloatArray,
    area_mm2: FloatArray,
    runs: ContactRuns,
    dose_seg: IntArray,
    dose_mg: FloatArray,
    record_row: IntArray,
    out: RailPassageOutput,
    params: KernelParameters,
    wet: BoolArray | None = None,
    boundary_seg: IntArray | None = None,
) -> None:
    """The kernel itself, unchecked, writing into ``out`` (its outputs accumulate).

    For callers that prepared every argument the way ``transport_rail`` does (contiguous
    float64/int64 arrays, ``record_rows``, ``RailPassageOutput.empty``) and reuse them: the
    kernel benchmark's raw figure. ``out.wheel_exit_mg`` is the lubricant the wheels bring in.
    """
    if wet is None:
        wet = np.zeros(rail_mg.shape[0], np.bool_)
    if boundary_seg is None:
        boundary_seg = np.zeros(0, np.int64)
    _transport_rail(rail_mg, q_max_j, area_mm2, runs, dose_seg, dose_mg, record_row, out, params,
                    wet, boundary_seg)


RailTransport = Callable[..., RailPassageOutput]
"""What ``TwinModel`` calls for each rail of a passage: ``transport_rail``'s signature."""
