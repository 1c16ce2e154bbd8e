"""Throughput of the lubricant transport kernel (SPEC §1), end to end and kernel only.

Run from the repository root::

    .venv/bin/python benchmarks/kernel.py           # full run (a few minutes at most)
    .venv/bin/python benchmarks/kernel.py --quick   # smoke test (< 30 s)

Unit of work: a **wheel-segment update** is one flange-contact wheel of a passage over one
segment of its rail. The nominal count of a passage on a rail is
``len(RailContact.flange_wheels) × segments``, whatever the kernel skips (tangent track,
saturated friction): a throughput in updates/s is nominal updates over wall time.

Workloads:

(a) the demo line (``configs/lines/demo.yaml``) for one service day of its traffic pattern,
    with the dispenses its lubricators' controllers generate (thesis pulses, onto the rail),
    its losses, ageing and wheel memory off (``lossless``): the replays below re-run the
    captured kernel calls alone with clean wheels, ageing acts between them
    (``twin.climate``), and ``_count_work`` models the kernel without off-contact losses;
(b) a synthetic 100 km double-track line, 30 % in curves of 250-1000 m radius (seeded), 60
    lubricators dosing 5 g per flange-contact wheel (seed 000), 600 passages of the seed's
    4-car EMU over both tracks;
(b), top of rail (issue 12): the tread kernel (``twin.tread_kernel.transport_tread``) on every
    rail pass of (b)'s run, every wheel of the consist on every segment (nominal: wheels ×
    segments per rail pass), 6 top-of-rail units per track at curve entries dosing the
    thesis' 2 × 1.4 cm³ every 3 trains per wheel passing, the rest of the line dry; and both
    interfaces counted together (flange kernel-only time + tread time). Its oracle:
    ``tests/naive.py`` ``naive_tread`` on a 2 km window around a unit, bit for bit;
oracle: ``tests/naive.py`` on a slice of (b) (3 passages over 5 or 10 km of one rail, the
    window whose flange-contact share is closest to the whole rail's, starting from the state
    of the run a quarter in), and ``transport_rail`` on exactly the same slice.

Timings, single-threaded wall clock after a JIT warm-up, best of ``--repeat``:

- *end to end*: the whole ``TwinModel.apply_passage`` loop with ``controller_dispenses``;
- *of which transport_rail calls*: the kernel calls inside that loop (a timed
  ``transport_rail`` handed to the model as its ``transport``);
- *kernel only*: ``twin.kernel.transport_rail`` replayed on the inputs captured from the loop
  (``RailContact`` arrays and runs, doses and rail deposits precomputed, and the zone edges
  whose wheel flux the model's zone balance adds up); the target applies to this figure;
- *raw*: the kernel itself (``transport_rail_into``, unchecked) on the same inputs, outputs
  allocated once (what is left without the public function's validation and allocation);
- *raw, exp saturation shortcut off* and *raw, no wheel recorded*: what the saturation
  shortcut saves, and what the two recorded wheels' full-length records cost.

Every replay's final rail state is checked bit for bit against the end-to-end model, and a
counting copy of the kernel's loop (``_count_work``) reports how many nominal updates are
flange-contact steps, how many of those evaluate ``exp`` and how many are dry.

Options: ``--passages N`` for (b), ``--repeat N``, ``--segment-length M`` (dx of (b), 1 m by
default), ``--profile`` (cProfile of (b)'s loop).
Exit status 0 when every target is met and every replay is bit-identical.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import math
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from schemas.line import LineConfig  # noqa: E402
from schemas.loading import load_consist, load_line  # noqa: E402
from schemas.lubricator import LubricatorPlacement, PerWheelController  # noqa: E402
from tests.naive import naive_transport, naive_tread  # noqa: E402
from twin.contact import RailContact  # noqa: E402
from twin.controllers import controller_dispenses  # noqa: E402
from twin.events import Passage  # noqa: E402
from twin.geometry import build_track_geometry  # noqa: E402
from twin.jit import jit  # noqa: E402
from twin.kernel import (  # noqa: E402
    DEFAULT_AREA_MM2,
    ContactRuns,
    KernelParameters,
    RailPassageOutput,
    _contact_step,
    record_rows,
    transport_rail,
    transport_rail_into,
)
from twin.line_model import LineModel  # noqa: E402
from twin.model import PassageResult, TwinModel  # noqa: E402
from twin.placement import place_lubricators  # noqa: E402
from twin.traffic import passages_for_day  # noqa: E402
from twin.tread import TreadContact  # noqa: E402
from twin.tread_kernel import (  # noqa: E402
    TreadKernelParameters,
    TreadPassageOutput,
    transport_tread,
)

TARGET_UPDATES_PER_S = 300e6
TARGET_ORACLE_RATIO = 100.0
SEED = 20240305
DEMO_DAY = dt.date(2024, 3, 5)
EMU_PATH = ROOT / "configs" / "consists" / "emu_4car_seed000.yaml"

RailKey = tuple[str, str]


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far (MiB; Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----- capturing the kernel calls of a TwinModel run -----------------------------------------


@dataclass
class KernelCall:
    """One ``transport_rail`` call of a passage, with what it needs to replay."""

    key: RailKey
    reverse: bool
    contact: RailContact
    deposit_seg: np.ndarray  # track segments of the rail deposit (chainage order)
    deposit_mg: np.ndarray
    dose_seg: np.ndarray  # travel order
    dose_mg: np.ndarray  # wheels × doses
    record_wheels: tuple[int, ...]
    boundaries: np.ndarray  # the rail's zone edges in travel order (the model's zone balance)

    @property
    def nominal(self) -> int:
        """Wheel-segment updates of this call: flange-contact wheels × segments."""
        return len(self.contact.flange_wheels) * self.contact.q_max_j.shape[1]


class TimedTransport:
    """``transport_rail`` timed call by call: the rail kernel handed to ``TwinModel``."""

    def __init__(self) -> None:
        self.kernel_s = 0.0

    def __call__(self, *args: Any, **kwargs: Any) -> RailPassageOutput:
        start = time.perf_counter()
        out = transport_rail(*args, **kwargs)
        self.kernel_s += time.perf_counter() - start
        return out


def kernel_calls(line: LineModel, result: PassageResult) -> list[KernelCall]:
    """The kernel calls a passage made, rebuilt from what ``apply_passage`` reported.

    The deposit and the wheel doses are the model's (track order), turned into travel order
    as the model does; a dose of 0 mg to a wheel is left out (adding 0 changes no bit).
    """
    passage = result.passage
    contact = line.contact(passage.track, passage.direction, passage.consist)
    n_seg = line.geometry[passage.track].n_segments
    calls = []
    for rail, rr in result.rails.items():
        rc = contact.rails[rail]
        travel = sorted({contact.travel_index(s, n_seg) for _, s, _ in rr.wheel_doses})
        column = {s: j for j, s in enumerate(travel)}
        dose_mg = np.zeros((rc.q_max_j.shape[0], len(travel)))
        for wheel, segment, mg in rr.wheel_doses:
            dose_mg[wheel, column[contact.travel_index(segment, n_seg)]] = mg
        deposit_seg = np.flatnonzero(rr.rail_deposit_mg)
        calls.append(KernelCall(
            (passage.track, rail), contact.reverse, rc, deposit_seg,
            rr.rail_deposit_mg[deposit_seg].copy(), np.asarray(travel, dtype=np.int64), dose_mg,
            tuple(dict.fromkeys(rr.recorded_wheels)),
            line.regions[(passage.track, rail)].travel_boundaries(contact.reverse),
        ))
    return calls


@dataclass
class EndToEnd:
    passages: int
    nominal: int
    loop_s: float
    kernel_s: float
    model: TwinModel
    calls: list[KernelCall]


def run_end_to_end(line: LineModel, passages: list[Passage], *, capture: bool) -> EndToEnd:
    """The apply_passage loop with controller dispenses, the kernel timed through the model's
    ``transport`` hook; ``capture``: also rebuild every kernel call (outside the timing)."""
    transport = TimedTransport()
    model = TwinModel(line, transport=transport)
    calls: list[KernelCall] = []
    start = time.perf_counter()
    for passage in passages:
        result = model.apply_passage(passage, controller_dispenses(model, passage))
        if capture:
            calls.extend(kernel_calls(line, result))
    loop_s = time.perf_counter() - start
    nominal = sum(
        len(rc.flange_wheels) * rc.q_max_j.shape[1]
        for p in passages
        for rc in line.contact(p.track, p.direction, p.consist).rails.values()
    )
    return EndToEnd(len(passages), nominal, loop_s, transport.kernel_s, model, calls)


# ----- replaying the captured calls -----------------------------------------------------------


def _fresh_state(line: LineModel) -> dict[RailKey, np.ndarray]:
    return {key: np.zeros(line.geometry[key[0]].n_segments) for key in line.rails}


def replay_public(
    line: LineModel, calls: list[KernelCall]
) -> tuple[float, dict[RailKey, np.ndarray]]:
    """``twin.kernel.transport_rail`` on the captured inputs; returns (kernel s, final state)."""
    params = KernelParameters.from_params(line.params.transport, line.dx_m)
    state = _fresh_state(line)
    elapsed = 0.0
    for call in calls:
        rail = state[call.key]
        rail[call.deposit_seg] += call.deposit_mg
        travel = np.ascontiguousarray(rail[::-1]) if call.reverse else rail
        rc = call.contact
        start = time.perf_counter()
        transport_rail(
            travel, rc.q_max_j, params, area_mm2=rc.area_mm2, runs=rc.runs,
            dose_seg=call.dose_seg, dose_mg=call.dose_mg, record_wheels=call.record_wheels,
            boundaries=call.boundaries,
        )
        elapsed += time.perf_counter() - start
        if call.reverse:
            rail[:] = travel[::-1]
    return elapsed, state


def replay_raw(
    line: LineModel, calls: list[KernelCall], *, saturation: float | None = None
) -> tuple[float, dict[RailKey, np.ndarray]]:
    """``twin.kernel.transport_rail_into`` on the captured inputs, outputs allocated once per shape.

    The per-segment outputs accumulate across calls here (they are not read); the rail state,
    the only thing carried from call to call, evolves exactly as in the model.
    ``saturation`` overrides the exp shortcut's threshold (``inf``: always evaluate exp,
    bit-identical results by construction of ``twin.friction.saturation_mg``).
    """
    params = KernelParameters.from_params(line.params.transport, line.dx_m)
    if saturation is not None:
        params = params._replace(friction=params.friction._replace(saturation_mg=saturation))
    state = _fresh_state(line)
    buffers: dict[tuple[int, int, int, int], RailPassageOutput] = {}
    rows_of: dict[tuple[int, tuple[int, ...]], np.ndarray] = {}
    masks: dict[int, np.ndarray] = {}  # no rain anywhere
    elapsed = 0.0
    for call in calls:
        rail = state[call.key]
        rail[call.deposit_seg] += call.deposit_mg
        travel = np.ascontiguousarray(rail[::-1]) if call.reverse else rail
        rc = call.contact
        n_wheels, n_seg = rc.q_max_j.shape
        n_rec = len(call.record_wheels)
        shape = (n_wheels, n_seg, n_rec, call.boundaries.shape[0])
        out = buffers.get(shape)
        if out is None:
            out = RailPassageOutput.empty(np.zeros(n_wheels), n_seg, n_rec, shape[3])
            buffers[shape] = out
        rows = rows_of.get((n_wheels, call.record_wheels))
        if rows is None:
            rows = record_rows(n_wheels, call.record_wheels)
            rows_of[(n_wheels, call.record_wheels)] = rows
        out.wheel_exit_mg[:] = 0.0
        start = time.perf_counter()
        dry_mask = masks.get(n_seg)
        if dry_mask is None:
            dry_mask = masks[n_seg] = np.zeros(n_seg, np.bool_)
        transport_rail_into(travel, rc.q_max_j, rc.area_mm2, rc.runs, call.dose_seg,
                            call.dose_mg, rows, out, params, dry_mask, call.boundaries)
        elapsed += time.perf_counter() - start
        if call.reverse:
            rail[:] = travel[::-1]
    return elapsed, state


def same_state(a: dict[RailKey, np.ndarray], b: dict[RailKey, np.ndarray]) -> bool:
    """Bit-for-bit equality of two sets of rail arrays."""
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def model_state(model: TwinModel) -> dict[RailKey, np.ndarray]:
    """The rail arrays of a model (read-only views)."""
    return {key: model.rail_mg(*key) for key in model.line.rails}


def lossless(config: LineConfig) -> LineConfig:
    """``config`` with the losses out of contact, ageing and weather off (docs/model.md), and
    without wheel memory: a replayed call starts its wheels clean, as the captured call must."""
    params = config.parameters
    return config.model_copy(update={"parameters": params.model_copy(update={
        "wheels": params.wheels.model_copy(update={"memory": False}),
        "transport": params.transport.model_copy(
            update={"off_contact_loss_per_m": 0.0, "rail_ageing_time_constant_h": None}
        ),
        "weather": params.weather.model_copy(
            update={"rain_washoff_per_mm": 0.0, "wet_mu_dry": None}
        ),
    })})


# ----- workload (b): a synthetic 100 km double-track line -------------------------------------


def synthetic_line_config(
    *,
    seed: int = SEED,
    length_m: float = 100_000.0,
    curve_share: float = 0.30,
    lubricators_total: int = 60,
    line_speed_kmh: float = 120.0,
    segment_length_m: float = 1.0,
) -> LineConfig:
    """A seeded 100 km double-track line, ``curve_share`` of it in curves of 250-1000 m.

    Curves: radius uniform in 250-1000 m, turning left or right at random; a speed limit
    from a permissible cant plus cant deficiency of 150 + 100 mm
    (``V = sqrt((h + I) R / 11.8)``, V km/h, R m, h and I mm, 1435 mm gauge); cant two
    thirds of the equilibrium cant at that speed (``11.8 V² / R``), 20-150 mm; transitions
    long enough for a cant ramp of 35 mm/s at that speed (30-150 m). Stations about every
    10 km on tangents. Lubricators: seed 000's placement rule on both tracks (T2 is
    ``reverse_of`` T1), thinned evenly to ``lubricators_total``, 5 g per flange-contact
    wheel (``PerWheelController``), each on its curve's outer rail.
    """
    rng = np.random.default_rng(seed)
    curve_budget = curve_share * length_m
    curves: list[dict[str, Any]] = []
    used = 0.0
    while used < curve_budget - 300.0:
        radius = float(rng.uniform(250.0, 1000.0))
        speed = min(line_speed_kmh, math.floor(math.sqrt(250.0 * radius / 11.8) / 5.0) * 5.0)
        cant = float(np.clip(round(2.0 / 3.0 * 11.8 * speed**2 / radius / 5.0) * 5.0, 20, 150))
        transition = float(
            np.clip(round(cant / 1000.0 * speed / 3.6 / 0.035 / 5.0) * 5.0, 30.0, 150.0)
        )
        circular = float(rng.uniform(150.0, 1200.0))
        total = min(2.0 * transition + circular, curve_budget - used)
        total = max(total, 2.0 * transition + 50.0)
        curves.append(
            {"radius_m": round(radius, 1), "turns": str(rng.choice(["left", "right"])),
             "cant_mm": cant, "transition_m": transition, "length": round(total),
             "speed_kmh": speed}
        )
        used += round(total)
    n = len(curves)
    tangent_total = length_m - used
    min_gap = 200.0
    gaps = min_gap + rng.dirichlet(np.ones(n + 1)) * (tangent_total - min_gap * (n + 1))
    track_curves, limits = [], []
    x = 0.0
    for k, curve in enumerate(curves):
        x += float(gaps[k])
        start = math.floor(x)
        end = start + curve["length"]
        track_curves.append(
            {"id": f"C{k + 1}", "start_m": float(start), "end_m": float(end),
             "radius_m": curve["radius_m"], "turns": curve["turns"],
             "cant_mm": curve["cant_mm"], "transition_m": curve["transition_m"]}
        )
        if curve["speed_kmh"] < line_speed_kmh:
            limits.append(
                {"start_m": float(start), "end_m": float(end), "speed_kmh": curve["speed_kmh"]}
            )
        x = float(end)
    # stations on tangents, about every 10 km
    stations = []
    tangent_mid = [
        (track_curves[k - 1]["end_m"] if k else 0.0, track_curves[k]["start_m"] if k < n
         else length_m)
        for k in range(n + 1)
    ]
    for km in range(0, int(length_m), 10_000):
        lo_hi = min(tangent_mid, key=lambda g: abs(0.5 * (g[0] + g[1]) - km - 100.0))
        chainage = min(max(0.5 * (lo_hi[0] + lo_hi[1]), 20.0), length_m - 20.0)
        if not stations or chainage > stations[-1]["chainage_m"] + 1000.0:
            stations.append({"name": f"S{len(stations) + 1}", "chainage_m": chainage,
                             "dwell_s": 30.0})
    if stations[-1]["chainage_m"] < length_m - 1000.0:
        stations.append({"name": f"S{len(stations) + 1}", "chainage_m": length_m - 20.0,
                         "dwell_s": 30.0})
    consist = load_consist(EMU_PATH)
    base = {
        "id": "synthetic100",
        "name": "Synthetic 100 km double-track line (benchmark)",
        "synthetic": "Everything: seeded random curves, cants, transitions and stations.",
        "segment_length_m": segment_length_m,
        "consists": [consist.model_dump()],
        "tracks": [
            {"id": "T1", "length_m": length_m, "line_speed_kmh": line_speed_kmh,
             "curves": track_curves, "speed_limits": limits, "stations": stations},
            {"id": "T2", "reverse_of": "T1"},
        ],
        "traffic": {
            "time_zone": "UTC",
            "periods": [{"start": "05:00", "end": "23:00", "headway_min": 5}],
            "runs": [{"track": "T1", "consists": [consist.id]},
                     {"track": "T2", "consists": [consist.id], "offset_min": 2}],
        },
    }
    bare = LineConfig.model_validate(base)
    rule = LubricatorPlacement(controller=PerWheelController(dose_g=5.0))
    per_track = lubricators_total // 2
    lubricators = []
    for track in ("T1", "T2"):
        placed = place_lubricators(build_track_geometry(bare, track), rule)
        pick = np.linspace(0, len(placed) - 1, min(per_track, len(placed))).round().astype(int)
        lubricators.extend(placed[int(i)] for i in pick)
    return LineConfig.model_validate(
        {**base, "lubricators": [lub.model_dump() for lub in lubricators]}
    )


def synthetic_passages(line: LineModel, count: int) -> list[Passage]:
    """``count`` EMU passages alternating between T1 and T2, each in its running direction."""
    consist = line.config.consists[0].id
    passages = []
    for k in range(count):
        track = ("T1", "T2")[k % 2]
        entry = 1_700_000_000_000_000_000 + k * 150_000_000_000
        exit_ns = entry + int(line.contact(track, "forward", consist).speed.run_time_s * 1e9)
        passages.append(
            Passage(f"bench/{k}", track, consist, f"train-{k}", entry, exit_ns, "forward")
        )
    return passages


# ----- oracle ---------------------------------------------------------------------------------


@dataclass
class OracleFigures:
    passages: int
    lo: int
    hi: int
    wheels: int
    contact_share: float
    nominal: int
    oracle_s: float
    kernel_s: float
    max_abs_diff: float


def representative_window(rc: RailContact, length: int) -> tuple[int, int]:
    """The ``length``-segment window (on a 500 m grid) whose flange-contact share of nominal
    updates is closest to the whole rail's."""
    wheels = list(rc.flange_wheels)
    per_seg = np.count_nonzero(rc.q_max_j[wheels] > 0.0, axis=0)
    n = per_seg.shape[0]
    target = per_seg.sum() / n
    cum = np.concatenate(([0], np.cumsum(per_seg)))
    starts = np.arange(0, max(n - length, 0) + 1, 500)
    shares = (cum[np.minimum(starts + length, n)] - cum[starts]) / length
    best = int(starts[np.argmin(np.abs(shares - target))])
    return best, min(best + length, n)


def oracle_slice(
    line: LineModel, calls: list[KernelCall], *, key: RailKey, first_call: int, passages: int,
    lo: int, hi: int,
) -> OracleFigures:
    """``naive_transport`` and ``transport_rail`` on the same slice: segments ``lo:hi``.

    The slice starts from the state the full run held before call ``first_call`` on ``key``
    (obtained by replaying), takes those calls' doses and deposits inside the slice, and
    runs ``passages`` consecutive calls on that rail; wheels enter the slice clean. The
    oracle gets plain lists (converted before timing) and the call's flange-contact wheels.
    """
    params = line.params.transport
    kernel_params = KernelParameters.from_params(params, line.dx_m)
    on_rail = [k for k, c in enumerate(calls) if c.key == key and not c.reverse]
    chosen = on_rail[first_call:first_call + passages]
    _, state = replay_raw(line, calls[: chosen[0]])
    start_state = state[key][lo:hi].copy()
    work = []
    for idx in chosen:
        call = calls[idx]
        inside = (call.dose_seg >= lo) & (call.dose_seg < hi)
        dep = (call.deposit_seg >= lo) & (call.deposit_seg < hi)
        work.append((
            call.contact, call.dose_seg[inside] - lo, call.dose_mg[:, inside],
            call.deposit_seg[dep] - lo, call.deposit_mg[dep],
        ))
    rail = start_state.tolist()
    prepared = []
    for rc, segs, mg, dseg, dmg in work:
        wheels = list(rc.flange_wheels)
        q = rc.q_max_j[wheels, lo:hi].tolist()
        area = rc.area_mm2[wheels, lo:hi].tolist()
        doses = {(row, int(s)): float(mg[w, j]) for row, w in enumerate(wheels)
                 for j, s in enumerate(segs)}
        prepared.append((q, area, doses, dseg.tolist(), dmg.tolist()))
    t0 = time.perf_counter()
    for q, area, doses, dseg, dmg in prepared:
        for s, m in zip(dseg, dmg, strict=True):
            rail[s] += m
        rail = naive_transport(
            rail, q, mu_lub=params.mu_lub, mu_dry=params.mu_dry, c_per_mg=params.c_per_mg,
            k_consume=params.k_consume_mg_per_j, s_wheel=params.s_wheel, dx_m=line.dx_m,
            doses=doses, area_mm2=area,
        ).rail_mg
    oracle_s = time.perf_counter() - t0
    kernel_inputs = []
    for rc, segs, mg, dseg, dmg in work:
        q = np.ascontiguousarray(rc.q_max_j[:, lo:hi])
        kernel_inputs.append((
            q, np.ascontiguousarray(rc.area_mm2[:, lo:hi]), ContactRuns.from_q_max(q),
            segs, np.ascontiguousarray(mg), dseg, dmg, (rc.flange_wheels[0], rc.flange_wheels[-1]),
        ))
    best = math.inf
    for _ in range(5):  # a slice is short: best of five
        fast = start_state.copy()
        t0 = time.perf_counter()
        for q, area, runs, segs, mg, dseg, dmg, rec in kernel_inputs:
            fast[dseg] += dmg
            transport_rail(fast, q, kernel_params, area_mm2=area, runs=runs,
                           dose_seg=segs, dose_mg=mg, record_wheels=rec)
        best = min(best, time.perf_counter() - t0)
    rc0 = work[0][0]
    wheels = list(rc0.flange_wheels)
    return OracleFigures(
        passages=len(work), lo=lo, hi=hi, wheels=len(wheels),
        contact_share=np.count_nonzero(rc0.q_max_j[wheels, lo:hi]) / (len(wheels) * (hi - lo)),
        nominal=sum(len(w[0].flange_wheels) for w in work) * (hi - lo),
        oracle_s=oracle_s, kernel_s=best,
        max_abs_diff=float(np.max(np.abs(np.asarray(rail) - fast))),
    )


# ----- where the kernel's time goes -----------------------------------------------------------


@jit
def _count_work(
    rail_mg: np.ndarray, q_max_j: np.ndarray, run_ptr: np.ndarray, run_lo: np.ndarray,
    run_hi: np.ndarray, dose_seg: np.ndarray, dose_mg: np.ndarray, record_row: np.ndarray,
    p: KernelParameters, counts: np.ndarray,
) -> None:
    """The product kernel's loop structure and state update, counting what it does.

    ``counts``: [contact steps, of which exp evaluated, of which dry (no lubricant),
    out-of-contact segments walked by recorded wheels]. The rail state evolves exactly as in
    ``twin.kernel._transport_rail`` (its own contact step, ``_contact_step``, in the same
    order).
    """
    n_wheels, n_seg = q_max_j.shape
    n_doses = dose_seg.shape[0]
    for w in range(n_wheels):
        carried = 0.0
        k = 0
        walk_all = record_row[w] >= 0
        r = run_ptr[w]
        for i in range(n_seg):
            if not walk_all:
                if r >= run_ptr[w + 1]:
                    break
                if i < run_lo[r]:
                    while k < n_doses and dose_seg[k] < run_lo[r]:
                        carried += dose_mg[w, k]
                        k += 1
                    continue
                if i >= run_hi[r]:
                    r += 1
                    if r >= run_ptr[w + 1] or i < run_lo[r]:
                        continue
            if k < n_doses and dose_seg[k] == i:
                carried += dose_mg[w, k]
                k += 1
            q = q_max_j[w, i]
            if q > 0.0:
                counts[0] += 1
                if carried + rail_mg[i] > 0.0:
                    # the law's argument is lubricant per metre (twin.kernel._contact_step)
                    if carried + rail_mg[i] * p.per_m < p.friction.saturation_mg:
                        counts[1] += 1
                else:
                    counts[2] += 1
                carried, rail_mg[i], _, _, _, _ = _contact_step(
                    carried, rail_mg[i], q, DEFAULT_AREA_MM2, p, False
                )
            else:
                counts[3] += 1


def work_profile(
    line: LineModel, calls: list[KernelCall]
) -> tuple[np.ndarray, dict[RailKey, np.ndarray]]:
    """Counts of ``_count_work`` over all captured calls, and the final state (to check)."""
    params = KernelParameters.from_params(line.params.transport, line.dx_m)
    state = _fresh_state(line)
    counts = np.zeros(4, dtype=np.int64)
    for call in calls:
        rail = state[call.key]
        rail[call.deposit_seg] += call.deposit_mg
        travel = np.ascontiguousarray(rail[::-1]) if call.reverse else rail
        rc = call.contact
        rows = record_rows(rc.q_max_j.shape[0], call.record_wheels)
        _count_work(
            travel, rc.q_max_j, rc.runs.ptr, rc.runs.lo, rc.runs.hi, call.dose_seg,
            call.dose_mg, rows, params, counts,
        )
        if call.reverse:
            rail[:] = travel[::-1]
    return counts, state


def contact_bytes(line: LineModel) -> int:
    """Bytes held by the cached contact arrays of a line (q_max, N, s, area per rail)."""
    seen: set[int] = set()
    total = 0
    for passage_contact in line.contact_cache.contacts():
        for rc in passage_contact.rails.values():
            for array in (rc.q_max_j, rc.normal_force_n, rc.creepage, rc.area_mm2):
                if id(array) not in seen:
                    seen.add(id(array))
                    total += array.nbytes
    return total


# ----- the top of rail (issue 12): the tread kernel on (b) -----------------------------------

TOR_UNITS_PER_TRACK = 6
TOR_MG_PER_RAIL_PASS = 467.0
"""Friction modifier per rail and train at a top-of-rail unit (mg): the thesis' 2 × 1.4 cm³
every 3 trains (seed 001 §5) = 0.93 cm³ per train over two rails, at an assumed 1 g/cm³."""


@dataclass
class TreadFigures:
    nominal: int
    calls: int
    public_s: float
    raw_s: float
    steps: int
    wet_segments: int
    units: int
    oracle_exact: bool
    oracle_nominal: int
    oracle_s: float


def tor_units(line: LineModel) -> dict[str, list[int]]:
    """Track segments of ``TOR_UNITS_PER_TRACK`` top-of-rail units per track: at the entry of
    curves spread evenly along it (a unit's product then covers a curve's first few hundred m)."""
    units = {}
    for track in line.geometry:
        curves = line.curves(track)
        pick = np.linspace(0, len(curves) - 1, min(TOR_UNITS_PER_TRACK, len(curves))).round()
        geo = line.geometry[track]
        units[track] = sorted(geo.segment_of(curves[int(k)].start_m + 5.0) for k in pick)
    return units


def _tread_inputs(
    line: LineModel, calls: list[KernelCall], units: dict[str, list[int]]
) -> list[tuple[RailKey, bool, TreadContact, np.ndarray, np.ndarray]]:
    """Per captured rail pass: (rail, reverse, tread contact, dose segments, dose mg)."""
    consist = line.config.consists[0].id
    out = []
    for call in calls:
        track, rail = call.key
        direction = "reverse" if call.reverse else "forward"
        contact = line.contact(track, direction, consist)
        tc = contact.tread[rail]
        n_seg = tc.q_tor_j.shape[1]
        segs = np.asarray(sorted(contact.travel_index(s, n_seg) for s in units[track]), np.int64)
        mg = np.full((tc.n_wheels, segs.shape[0]), TOR_MG_PER_RAIL_PASS / tc.n_wheels)
        out.append((call.key, call.reverse, tc, segs, mg))
    return out


def replay_tread(
    line: LineModel, calls: list[KernelCall], units: dict[str, list[int]], *, raw: bool
) -> tuple[float, int, dict[RailKey, np.ndarray]]:
    """The tread kernel on every rail pass of the captured calls, top-of-rail units dosing
    every wheel; returns (kernel s, steps evaluated, final top-of-rail state).

    ``raw``: the kernel function itself (``_transport_tread``) with outputs allocated once per
    shape; else ``transport_tread`` (validation and allocation included).
    """
    from twin.tread_kernel import _transport_tread

    params = TreadKernelParameters.from_params(line.params.top_of_rail, line.dx_m)
    state = _fresh_state(line)
    inputs = _tread_inputs(line, calls, units)
    no_bnd = np.zeros(0, np.int64)
    buffers: dict[tuple[int, int], TreadPassageOutput] = {}
    elapsed = 0.0
    steps = 0
    for key, reverse, tc, segs, mg in inputs:
        rail = state[key]
        travel = np.ascontiguousarray(rail[::-1]) if reverse else rail
        start = time.perf_counter()
        if raw:
            out = buffers.get(tc.q_tor_j.shape)
            if out is None:
                out = buffers[tc.q_tor_j.shape] = TreadPassageOutput.empty(
                    np.zeros(tc.n_wheels), tc.q_tor_j.shape[1]
                )
            out.wheel_exit_mg[:] = 0.0
            _transport_tread(travel, tc.q_tor_j, tc.q_sum_j, segs, mg, out, params, no_bnd)
        else:
            out = transport_tread(travel, tc.q_tor_j, params, dose_seg=segs, dose_mg=mg,
                                  q_sum_j=tc.q_sum_j)
        elapsed += time.perf_counter() - start
        steps += int(out.steps[0])
        if raw:
            out.steps[0] = 0
        if reverse:
            rail[:] = travel[::-1]
    return elapsed, steps, state


def tread_oracle(
    line: LineModel, calls: list[KernelCall], units: dict[str, list[int]], passages: int = 3
) -> tuple[bool, int, float]:
    """``naive_tread`` and ``transport_tread`` on a 2 km window around T1's first unit over
    ``passages`` passes of T1/right from a clean top of rail: (rail bit-identical, nominal,
    oracle s)."""
    p = line.params.top_of_rail
    kp = TreadKernelParameters.from_params(p, line.dx_m)
    inputs = [x for x in _tread_inputs(line, calls, units) if x[0] == ("T1", "right")]
    first = int(inputs[0][3][0])
    lo, hi = max(first - 500, 0), min(first + 1500, inputs[0][2].q_tor_j.shape[1])
    fast = np.zeros(hi - lo)
    slow = [0.0] * (hi - lo)
    nominal = 0
    oracle_s = 0.0
    for _, _, tc, segs, mg in inputs[:passages]:
        inside = (segs >= lo) & (segs < hi)
        q = np.ascontiguousarray(tc.q_tor_j[:, lo:hi])
        transport_tread(fast, q, kp, dose_seg=segs[inside] - lo, dose_mg=mg[:, inside])
        doses = {(w, int(sg - lo)): float(mg[w, j]) for w in range(tc.n_wheels)
                 for j, sg in enumerate(segs) if inside[j]}
        q_list = q.tolist()
        t0 = time.perf_counter()
        slow = naive_tread(
            slow, q_list, mu_fm=p.mu_fm, mu_dry=p.mu_dry, c_per_mg=p.c_per_mg,
            k_consume=p.k_consume_mg_per_j, s_wheel=p.s_wheel, dx_m=line.dx_m,
            residue_mg=kp.residue_mg, doses=doses,
        ).rail_mg
        oracle_s += time.perf_counter() - t0
        nominal += q.size
    return fast.tolist() == slow, nominal, oracle_s


def measure_tread(line: LineModel, calls: list[KernelCall], repeat: int) -> TreadFigures:
    """Time the tread kernel over (b)'s rail passes (best of ``repeat``) and check it against
    the oracle on a window."""
    units = tor_units(line)
    public_s = raw_s = math.inf
    for _ in range(repeat):
        elapsed, steps, state = replay_tread(line, calls, units, raw=False)
        public_s = min(public_s, elapsed)
        elapsed, raw_steps, raw_state = replay_tread(line, calls, units, raw=True)
        raw_s = min(raw_s, elapsed)
    if not (same_state(state, raw_state) and steps == raw_steps):
        raise AssertionError("tread replays disagree")
    nominal = sum(x[2].q_tor_j.size for x in _tread_inputs(line, calls, units))
    wet = sum(int(np.count_nonzero(a)) for a in state.values())
    exact, o_nominal, o_s = tread_oracle(line, calls, units)
    return TreadFigures(nominal, len(calls), public_s, raw_s, steps, wet,
                        sum(len(u) for u in units.values()), exact, o_nominal, o_s)


def print_tread(t: TreadFigures, flange: Workload) -> None:
    """The top-of-rail rows of (b), and both interfaces counted together."""
    print(f"\n(b) top of rail: every wheel on every segment, {t.units} top-of-rail units "
          f"({TOR_MG_PER_RAIL_PASS:.0f} mg per rail and train), the rest of the line dry; "
          f"{t.nominal / 1e6:.0f} M wheel-segment updates (wheels × segments per rail pass)")
    print(table_row("tread kernel: transport_tread", t.nominal, t.public_s, t.calls))
    print(table_row("raw: _transport_tread, outputs reused", t.nominal, t.raw_s, t.calls))
    print(f"  work: {t.steps / t.nominal:.3%} of nominal updates are steps with product "
          f"({t.steps / 1e6:.2f} M); segments holding product at the end: {t.wet_segments} "
          f"({t.wet_segments / 2 / t.units:.0f} per unit and rail)")
    both = flange.nominal + t.nominal
    print(table_row("both interfaces: transport_rail + transport_tread", both,
                    flange.public_s + t.public_s, flange.calls + t.calls))
    print(f"  oracle naive_tread on a 2 km window, 3 passes: {t.oracle_nominal / 1e3:.0f} k "
          f"updates in {t.oracle_s:.2f} s ({t.oracle_nominal / t.oracle_s / 1e6:.2f} M/s); "
          f"rail state bit-identical to the kernel: {t.oracle_exact}")


# ----- reporting ------------------------------------------------------------------------------


def fmt_rate(per_s: float) -> str:
    """Millions per second."""
    return f"{per_s / 1e6:9.1f} M/s"


def table_row(label: str, nominal: int, seconds: float, calls: int) -> str:
    """One row: seconds, updates/s, µs per rail pass."""
    return (f"  {label:<46} {seconds:8.3f} s {fmt_rate(nominal / seconds)} "
            f"{seconds / calls * 1e6:9.1f} µs/rail pass")


@dataclass
class Workload:
    nominal: int
    calls: int
    loop_s: float
    in_loop_kernel_s: float
    public_s: float
    raw_s: float
    raw_no_sat_s: float
    unrecorded_s: float
    counts: np.ndarray
    bit_identical: bool


def measure(
    line: LineModel, passages: list[Passage], repeat: int
) -> tuple[Workload, EndToEnd]:
    """Time one workload every way, count its work and check every replay's final state.

    End to end: one capturing run, then best of ``repeat`` plain runs. Kernel only, raw and
    raw without records: best of ``repeat`` replays. Raw without the exp shortcut: once.
    """
    first = run_end_to_end(line, passages, capture=True)
    timed = [run_end_to_end(line, passages, capture=False) for _ in range(repeat)]
    loop_s = min(r.loop_s for r in timed)
    kernel_s = min(r.kernel_s for r in timed)
    calls = first.calls
    reference = model_state(first.model)
    states = []
    unrecorded = [dataclasses.replace(call, record_wheels=()) for call in calls]
    public_s = raw_s = unrecorded_s = math.inf
    for _ in range(repeat):
        elapsed, public_state = replay_public(line, calls)
        public_s = min(public_s, elapsed)
        elapsed, raw_state = replay_raw(line, calls)
        raw_s = min(raw_s, elapsed)
        elapsed, unrecorded_state = replay_raw(line, unrecorded)
        unrecorded_s = min(unrecorded_s, elapsed)
    states += [public_state, raw_state, unrecorded_state]
    no_sat_s, no_sat_state = replay_raw(line, calls, saturation=math.inf)
    counts, count_state = work_profile(line, calls)
    states += [no_sat_state, count_state, *(model_state(r.model) for r in timed)]
    ok = all(same_state(state, reference) for state in states)
    return Workload(
        first.nominal, len(calls), loop_s, kernel_s, public_s, raw_s, no_sat_s, unrecorded_s,
        counts, ok,
    ), first


def print_workload(w: Workload) -> None:
    """The timing table of one workload."""
    print(table_row("end to end: apply_passage loop + dispenses", w.nominal, w.loop_s, w.calls))
    print(table_row("  of which transport_rail calls", w.nominal, w.in_loop_kernel_s, w.calls))
    print(table_row("kernel only: transport_rail on precomputed", w.nominal, w.public_s, w.calls))
    print(table_row("raw: transport_rail_into, outputs reused", w.nominal, w.raw_s, w.calls))
    print(table_row("raw, exp saturation shortcut off", w.nominal, w.raw_no_sat_s, w.calls))
    print(table_row("raw, no wheel recorded (records cost)", w.nominal, w.unrecorded_s, w.calls))
    contact, exp, dry, walked = (int(x) for x in w.counts)
    print(f"  work: {contact / w.nominal:.1%} of nominal updates are flange-contact steps "
          f"({exp / max(contact, 1):.1%} of them evaluate exp, {dry / max(contact, 1):.1%} dry); "
          f"recorded wheels also walk {walked / 1e6:.1f} M out-of-contact segments")
    print(f"  raw kernel {w.raw_s / max(contact, 1) * 1e9:.2f} ns per contact step (all costs "
          f"included); every replay's state bit-identical to the model: {w.bit_identical}")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke test (< 30 s): fewer passages")
    parser.add_argument("--passages", type=int, default=None, help="passages of (b) (600)")
    parser.add_argument("--repeat", type=int, default=None, help="repeats, best taken (3)")
    parser.add_argument(
        "--segment-length", type=float, default=1.0, metavar="M",
        help="segment length dx of (b) in metres (1.0, the seed's; other values run the "
        "integrated split of docs/transport.md); the targets are for 1.0",
    )
    parser.add_argument("--profile", action="store_true",
                        help="also cProfile the end-to-end loop of (b)")
    args = parser.parse_args(argv)
    n_b = args.passages or (60 if args.quick else 600)
    repeat = args.repeat or (1 if args.quick else 3)
    wall = time.perf_counter()
    print(f"lubtwin kernel benchmark ({'quick' if args.quick else 'full'}: {n_b} passages on (b), "
          f"best of {repeat}); single-threaded; peak RSS after imports {peak_rss_mib():.0f} MiB")

    t0 = time.perf_counter()
    demo = LineModel(lossless(load_line("demo")))
    day = passages_for_day(demo, DEMO_DAY)
    run_end_to_end(demo, day[:6], capture=False)
    warm_calls = run_end_to_end(demo, day[:2], capture=True).calls
    replay_raw(demo, warm_calls, saturation=math.inf)
    work_profile(demo, warm_calls)
    print(f"JIT warm-up (compile or load from cache) {time.perf_counter() - t0:.2f} s")

    # (a) demo line, one service day
    a, _ = measure(demo, day, repeat)
    rss_a = peak_rss_mib()
    demo_rails = demo.contact("T1", "forward", "metro_3car").rails
    demo_flange = {r: len(rc.flange_wheels) for r, rc in demo_rails.items()}
    print(f"\n(a) demo line {demo.id}: {len(day)} passages on {DEMO_DAY} (pulses controller, "
          f"{len(demo.lubricators)} lubricators), {a.calls} rail passes, flange wheels per rail "
          f"{demo_flange}, {a.nominal / 1e6:.1f} M wheel-segment updates")
    print_workload(a)

    # (b) synthetic 100 km double-track line
    t0 = time.perf_counter()
    if not 0.05 < args.segment_length <= 50.0:
        parser.error(f"--segment-length must be in (0.05, 50] m, got {args.segment_length}")
    config = synthetic_line_config(segment_length_m=args.segment_length)
    line = LineModel(config)
    consist = config.consists[0].id
    for track in ("T1", "T2"):
        line.contact(track, "forward", consist)
    passages = synthetic_passages(line, n_b)
    build_s = time.perf_counter() - t0
    rss_built = peak_rss_mib()
    geo = line.geometry["T1"]
    curved = float(np.count_nonzero(geo.curvature_1_m) * geo.dx_m)
    b, b_run = measure(line, passages, repeat)
    b_model = b_run.model
    rss_b = peak_rss_mib()
    b_rails = line.contact("T1", "forward", consist).rails
    flange = {r: len(rc.flange_wheels) for r, rc in b_rails.items()}
    print(f"\n(b) synthetic line: {geo.length_m / 1000:.0f} km × 2 tracks (T2 reverse_of T1), "
          f"{len(geo.curves)} curves of R 250-1000 m, {curved / geo.length_m:.1%} curved, "
          f"{len(line.lubricators)} lubricators at 5 g per flange wheel, {n_b} passages of "
          f"{consist}; flange wheels per rail {flange}; {b.nominal / 1e6:.0f} M wheel-segment "
          f"updates; built in {build_s:.2f} s")
    print_workload(b)
    print(f"  lubricant on the rails after the run: {b_model.total_on_rails_mg() / 1e6:.1f} kg")
    tread = measure_tread(line, b_run.calls, repeat)
    print_tread(tread, b)
    print(f"  memory: contact arrays {contact_bytes(line) / 2**20:.0f} MiB, rail state "
          f"{sum(a.nbytes for a in model_state(b_model).values()) / 2**20:.1f} MiB; peak RSS "
          f"{rss_built:.0f} MiB after building, {rss_b:.0f} MiB after the run")

    if args.profile:
        import cProfile
        import pstats

        profiler = cProfile.Profile()
        profiler.enable()
        run_end_to_end(line, passages, capture=False)
        profiler.disable()
        print("\ncProfile of the end-to-end loop of (b), by own time:")
        pstats.Stats(profiler, stream=sys.stdout).sort_stats("tottime").print_stats(15)

    # oracle on a representative slice of (b)
    key = ("T1", "right")
    rc_key = line.contact("T1", "forward", consist).rails["right"]
    lo, hi = representative_window(rc_key, 5_000 if args.quick else 10_000)
    oracle = oracle_slice(
        line, b_run.calls, key=key, first_call=max(n_b // 4 - 2, 0),
        passages=3, lo=lo, hi=hi,
    )
    oracle_rate = oracle.nominal / oracle.oracle_s
    slice_rate = oracle.nominal / oracle.kernel_s
    rail_share = np.count_nonzero(rc_key.q_max_j) / rc_key.q_max_j.size
    print(f"\noracle tests/naive.py: {oracle.passages} passages × segments {lo}..{hi} of T1/right "
          f"× {oracle.wheels} wheels = {oracle.nominal / 1e3:.0f} k updates; flange-contact "
          f"share {oracle.contact_share:.1%} (whole rail {rail_share:.1%})")
    print(f"  {'naive_transport':<46} {oracle.oracle_s:8.3f} s {fmt_rate(oracle_rate)}")
    print(f"  {'transport_rail, same slice (best of 5)':<46} {oracle.kernel_s:8.4f} s "
          f"{fmt_rate(slice_rate)}")
    print(f"  max |kernel - oracle| of the rail state: {oracle.max_abs_diff:.3g} mg")

    b_rate = b.nominal / b.public_s
    tread_rate = tread.nominal / tread.public_s
    both_rate = (b.nominal + tread.nominal) / (b.public_s + tread.public_s)
    checks = [
        ("(b) kernel only (transport_rail), updates/s", b_rate, TARGET_UPDATES_PER_S, "M/s"),
        ("(b) top of rail (transport_tread), updates/s", tread_rate, TARGET_UPDATES_PER_S,
         "M/s"),
        ("(b) both interfaces, updates/s", both_rate, TARGET_UPDATES_PER_S, "M/s"),
        ("(b) kernel only / oracle", b_rate / oracle_rate, TARGET_ORACLE_RATIO, "×"),
        ("kernel / oracle on the same slice", slice_rate / oracle_rate, TARGET_ORACLE_RATIO, "×"),
    ]
    print("\nsummary (wheel-segment updates per second, single core)")
    print(f"  {'(a) demo: end to end / kernel calls / kernel only':<52} "
          f"{a.nominal / a.loop_s / 1e6:7.1f} / {a.nominal / a.in_loop_kernel_s / 1e6:.1f} / "
          f"{a.nominal / a.public_s / 1e6:.1f} M/s")
    print(f"  {'(b) 100 km: end to end / kernel calls / kernel only':<52} "
          f"{b.nominal / b.loop_s / 1e6:7.1f} / {b.nominal / b.in_loop_kernel_s / 1e6:.1f} / "
          f"{b_rate / 1e6:.1f} M/s")
    print(f"  {'oracle (naive_transport)':<52} {oracle_rate / 1e6:7.2f} M/s")
    met_all = True
    for label, value, target, unit in checks:
        ok = value >= target
        met_all &= ok
        shown = value / 1e6 if unit == "M/s" else value
        wanted = target / 1e6 if unit == "M/s" else target
        print(f"  {label:<52} {shown:7.1f} {unit:<3} target >= {wanted:.0f} {unit:<3} "
              f"{'met' if ok else 'NOT MET'}")
    print(f"  peak RSS: {rss_a:.0f} MiB after (a), {rss_b:.0f} MiB after (b), "
          f"{peak_rss_mib():.0f} MiB at the end")
    exact = a.bit_identical and b.bit_identical and tread.oracle_exact
    print(f"  replays bit-identical to the model: (a) {a.bit_identical}, (b) {b.bit_identical}")
    print(f"total wall time {time.perf_counter() - wall:.1f} s; all targets met: {met_all}")
    return 0 if met_all and exact else 1


if __name__ == "__main__":
    raise SystemExit(main())
