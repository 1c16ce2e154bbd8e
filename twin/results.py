"""Results of a run of passages: per track, per curve and per line (SPEC §3, §4).

One accumulator for every offline driver — the simulator, an offline replay, a what-if
horizon: ``RunResults`` adds up what each applied passage did (``PassageResult``) and the
grease each lubricator fired; ``curve_run``, ``curve_end`` and ``run_totals`` turn the sums
into the figures the tools report. The arithmetic of one passage's figures
(``twin.summary``) is the same: spans are summed as ``float(values[lo:hi].sum())``, the
mean wear index is ``sum E / sum dx A`` (``mean_wear_index_n_mm2``).

Units: energies J, lubricant on rails mg, grease g, wear µg, lengths m, contact area
m·mm², friction coefficients dimensionless.
"""

import weakref
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from schemas.parameters import TransportParameters
from twin.climate import LOSS_CAUSES
from twin.contact import PassageContact
from twin.geometry import RAILS, CurveSpan
from twin.id_cache import IdCache
from twin.jit import jit
from twin.line_model import LineModel
from twin.model import PassageResult, TorPassageResult, TwinModel
from twin.summary import (
    INTERFACES,
    RailBalance,
    contact_area_length_mm2_m,
    dry_top_of_rail,
    friction_span,
    lubricated_length_m,
    lubricated_mask,
    mean_wear_index_n_mm2,
    over_lubrication_g,
    regime_name,
    span_sum,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass
class TrackResults:
    """Sums over the passages of one track; arrays per rail in track chainage order.

    Beside the sums, two records of the friction field after each passage, each kept by
    the driver that reports it: ``timeline`` (exit time ns, lubricated length m per curve;
    ``add_lengths``) and per-segment sums of the published field (``mu_sum``,
    ``lubricated_count``; ``add_published_field``). ``balance``: the cumulative mass
    balance per rail, for drivers that chain one (``add_balance``). ``tor_energy_j``,
    ``tor_dry_energy_j``, ``tor_consumed_mg``: the top of rail's (every tread, J; product
    consumed, mg), per rail, from ``PassageResult.top_of_rail`` or, where the kernel skipped a
    dry top of rail, ``twin.summary.dry_top_of_rail`` (``passage_top_of_rail``).
    """

    track: str
    energy_j: dict[str, FloatArray]
    dry_energy_j: dict[str, FloatArray]
    consumed_mg: dict[str, FloatArray]
    wear_ug: dict[str, FloatArray]
    area_length_mm2_m: dict[str, float]  # per curve: sum of dx*A over flange contacts
    passages: int = 0
    timeline: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    mu_sum: dict[str, FloatArray] = field(default_factory=dict)
    lubricated_count: dict[str, FloatArray] = field(default_factory=dict)
    balance: dict[str, RailBalance] = field(default_factory=dict)
    tor_energy_j: dict[str, FloatArray] = field(default_factory=dict)
    tor_dry_energy_j: dict[str, FloatArray] = field(default_factory=dict)
    tor_consumed_mg: dict[str, FloatArray] = field(default_factory=dict)

    @classmethod
    def empty(cls, line: LineModel, track: str) -> "TrackResults":
        """Zeroed sums of one track."""
        n = line.geometry[track].n_segments

        def zeros() -> dict[str, FloatArray]:
            return {rail: np.zeros(n) for rail in RAILS}

        return cls(
            track, zeros(), zeros(), zeros(), zeros(),
            {curve.id: 0.0 for curve in line.curves(track)},
            mu_sum=zeros(), lubricated_count=zeros(),
            tor_energy_j=zeros(), tor_dry_energy_j=zeros(), tor_consumed_mg=zeros(),
        )

    def add_passage(
        self, result: PassageResult, curve_areas: Mapping[str, float] | None = None,
        top_of_rail: TorPassageResult | None = None,
    ) -> None:
        """Add a passage's energies, consumption and wear, and its curves' contact areas.

        ``top_of_rail``: the passage's top of rail (``passage_top_of_rail``: the kernel's, or
        the dry figures of a skipped track); None adds nothing to the top of rail's sums.
        """
        self.passages += 1
        for rail, rail_result in result.rails.items():
            support = _support(rail_result.dry_energy_j)
            if support is None:
                self.energy_j[rail] += rail_result.energy_j
                self.dry_energy_j[rail] += rail_result.dry_energy_j
                self.consumed_mg[rail] += rail_result.consumed_mg
                self.wear_ug[rail] += rail_result.wear_ug
                continue
            # the gauge face's four are +0.0 off its flange contact (the kernel writes only
            # contact steps), and a sum of non-negative terms plus +0.0 keeps its bits: added
            # where a flange touches only, the same sums (tests/twin/test_offline_speedups.py)
            lo, hi = support
            _add_on_spans(self.energy_j[rail], rail_result.energy_j, lo, hi)
            _add_on_spans(self.dry_energy_j[rail], rail_result.dry_energy_j, lo, hi)
            _add_on_spans(self.consumed_mg[rail], rail_result.consumed_mg, lo, hi)
            _add_on_spans(self.wear_ug[rail], rail_result.wear_ug, lo, hi)
        if top_of_rail is not None:
            for rail, tor in top_of_rail.rails.items():
                for total, values in ((self.tor_energy_j[rail], tor.energy_j),
                                      (self.tor_dry_energy_j[rail], tor.dry_energy_j),
                                      (self.tor_consumed_mg[rail], tor.consumed_mg)):
                    support = _support(values)  # a dry top of rail's shared arrays
                    if support is None:
                        total += values
                    else:
                        _add_on_spans(total, values, *support)
        for curve_id, area in (curve_areas or {}).items():
            self.area_length_mm2_m[curve_id] += area

    def add_lengths(
        self, line: LineModel, exit_time_ns: int, fields: Mapping[str, FloatArray] | TwinModel
    ) -> None:
        """Record each curve's lubricated length (m) in ``fields`` (per rail) at a time.

        ``fields`` a model: its published field now, counted on the curves' segments only
        (``TwinModel.count_below``: every curve of a rail in one compiled pass), not made.
        """
        params = line.params.transport
        lengths = {}
        for rail, (ids, first, end) in _curve_spans(line, self.track).items():
            if isinstance(fields, TwinModel):
                counts = fields.count_below(self.track, rail, first, end, params.mu_mid).tolist()
            else:
                below = lubricated_mask(np.asarray(fields[rail]), params)
                counts = [int(np.count_nonzero(below[a:b]))
                          for a, b in zip(first.tolist(), end.tolist(), strict=True)]
            for curve_id, count in zip(ids, counts, strict=True):
                lengths[curve_id] = float(count) * line.dx_m
        self.timeline.append(
            (exit_time_ns, {curve.id: lengths[curve.id] for curve in line.curves(self.track)})
        )

    def add_published_field(self, rail: str, mu: npt.NDArray[np.floating], mu_mid: float) -> None:
        """Add a rail's published field after a passage (any float dtype) to the sums."""
        self.mu_sum[rail] += mu
        self.lubricated_count[rail] += mu < mu_mid

    def add_balance(self, balance: RailBalance) -> RailBalance:
        """Chain a passage's mass balance onto its rail's; the cumulative balance."""
        before = self.balance.get(balance.rail)
        self.balance[balance.rail] = balance if before is None else before.then(balance)
        return self.balance[balance.rail]

    def mean_length_m(self, curve_id: str) -> float:
        """A curve's lubricated length averaged over ``timeline`` (m); 0 without passages."""
        lengths = [lengths[curve_id] for _, lengths in self.timeline]
        return float(np.mean(lengths)) if lengths else 0.0

    def published_means(self, rail: str, lo: int, hi: int, dx_m: float) -> tuple[float, float]:
        """(mean published mu (-), mean lubricated length (m)) of ``[lo, hi)`` over the passages.

        From ``add_published_field``; only defined after at least one passage.
        """
        mu_mean = float(self.mu_sum[rail][lo:hi].mean()) / self.passages
        length_mean = float(self.lubricated_count[rail][lo:hi].sum()) * dx_m / self.passages
        return mu_mean, length_mean


@dataclass
class RunResults:
    """A run's sums: per track (``TrackResults``) and the grease each lubricator fired.

    ``grease_g``/``shots`` per lubricator, in the order they were first counted (or
    ``lubricators``' order, when given: those start at zero). Sums of them follow that order.
    ``lost_mg``: lubricant that left the line during the run, per cause (mg): the causes of
    ``twin.climate.LOSS_CAUSES`` (``off_contact``, ``aged``, ``washed``), always there, then
    every other cause the model's ledgers book (wheels carried off or expired, ``twin.model``).
    """

    tracks: dict[str, TrackResults]
    grease_g: dict[str, float] = field(default_factory=dict)
    shots: dict[str, int] = field(default_factory=dict)
    lost_mg: dict[str, float] = field(default_factory=lambda: dict.fromkeys(LOSS_CAUSES, 0.0))

    @classmethod
    def empty(
        cls, line: LineModel, tracks: Iterable[str] | None = None, lubricators: Iterable[str] = ()
    ) -> "RunResults":
        """Zeroed sums of ``tracks`` (default every track of the line)."""
        chosen = line.geometry if tracks is None else tracks
        seeded = list(lubricators)
        return cls(
            {track: TrackResults.empty(line, track) for track in chosen},
            dict.fromkeys(seeded, 0.0), dict.fromkeys(seeded, 0),
        )

    def add_dispense(self, lubricator: str, mass_g: float) -> None:
        """Count one shot of ``mass_g`` grams by ``lubricator``."""
        self.grease_g[lubricator] = self.grease_g.get(lubricator, 0.0) + mass_g
        self.shots[lubricator] = self.shots.get(lubricator, 0) + 1

    def add_losses(self, lost_mg: Mapping[str, float]) -> None:
        """Add lubricant lost per cause (mg), e.g. a ``PassageResult.lost_mg``."""
        for cause, mg in lost_mg.items():
            self.lost_mg[cause] = self.lost_mg.get(cause, 0.0) + mg

    def add_losses_between(
        self, before: Mapping[str, float], after: Mapping[str, float]
    ) -> None:
        """Add what a model lost per cause between two readings of ``TwinModel.losses_mg``.

        For drivers whose passages may be rolled back and re-applied.
        """
        self.add_losses({cause: after[cause] - before.get(cause, 0.0) for cause in after})

    def grease_of(self, lubricators: Iterable[str]) -> float:
        """Grease fired by ``lubricators`` together (g)."""
        return float(sum(self.grease_g.get(lub, 0.0) for lub in lubricators))

    def by_interface(
        self, interfaces: Mapping[str, str], interface: str
    ) -> tuple[float, int]:
        """(product fired (g), shots) of the lubricators of one ``interface``.

        ``interfaces``: lubricator id -> interface (``lubricator_interfaces``); a lubricator
        it does not know raises ``KeyError`` naming it (its product would go uncounted).
        """
        if interface not in INTERFACES:
            raise ValueError(f"interface {interface!r}: expected one of {list(INTERFACES)}")
        grease, shots = 0.0, 0
        for lub, mass in self.grease_g.items():
            if lub not in interfaces:
                raise KeyError(f"lubricator {lub!r} fired but its interface is not known")
            if interfaces[lub] == interface:
                grease += mass
                shots += self.shots.get(lub, 0)
        return float(grease), shots


def passage_top_of_rail(model: TwinModel, result: PassageResult) -> TorPassageResult | None:
    """A passage's top of rail for the sums: the kernel's, or dry where it skipped the track.

    The kernel skips a track with no product on its rails or treads (``PassageResult
    .top_of_rail`` None); every tread then dissipates ``mu_dry q_tor``
    (``twin.summary.dry_top_of_rail``). None only without a tread contact.
    """
    if result.top_of_rail is not None:
        return result.top_of_rail
    contact = model.passage_contact(result.passage)
    return dry_top_of_rail(model, contact) if contact.tread else None


def lubricator_interfaces(line: LineModel) -> dict[str, str]:
    """Lubricator id -> the interface it puts its product on (``twin.summary.INTERFACES``).

    A flange greaser the gauge face, a ``top_of_rail`` unit the top of rail (issue 12).
    """
    return {
        lub.id: "top_of_rail" if lub.kind == "top_of_rail" else "gauge_face"
        for lub in line.lubricators.values()
    }


class CurveAreas:
    """Per curve of a track, ``sum dx*A`` over a passage's flange contacts (m·mm²), cached.

    Contacts are cached by the line model (per track, direction, consist and speed bin), so
    the areas of a contact are computed once while it stays cached; an entry holds its
    contact weakly and goes when the contact dies (evicted from the line's bounded cache,
    ``twin.contact_cache``), before the id it is keyed by can be reused.
    """

    def __init__(self, line: LineModel) -> None:
        self.line = line
        self._areas: IdCache[PassageContact, dict[str, float]] = IdCache()

    def of(self, contact: PassageContact, track: str) -> dict[str, float]:
        """The areas of every curve of ``track`` under ``contact``."""
        return self._areas.get(contact, lambda c: {
            curve.id: contact_area_length_mm2_m(
                c, curve.outer_rail, curve.first_segment, curve.end_segment, self.line.dx_m,
            )[0]
            for curve in self.line.curves(track)
        })


def curve_lubricators(line: LineModel) -> dict[tuple[str, str], list[str]]:
    """(track, curve) -> the lubricators standing in the curve, sorted."""
    segment = line.lubricator_segment
    return {
        (track, curve.id): sorted(
            lub.id for lub in line.lubricators.values()
            if lub.track == track and curve.first_segment <= segment(lub) < curve.end_segment
        )
        for track in line.geometry
        for curve in line.curves(track)
    }


# ----- figures ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CurveEnd:
    """A curve's outer rail in a state: published friction (-), lubricated length (m), grease (g).

    ``over_lubrication_g``: grease beyond what keeps mu within 1 % of ``mu_lub`` (g; waste,
    ``twin.summary.over_lubrication_g``).
    """

    mu_min: float
    mu_mean: float
    mu_max: float
    lubricated_length_m: float
    on_rail_g: float
    over_lubrication_g: float


def curve_end(
    curve: CurveSpan, mu_field: FloatArray, rail_mg: FloatArray, params: TransportParameters,
    dx_m: float,
) -> CurveEnd:
    """Figures of ``curve`` from its outer rail's published field and lubricant (mg)."""
    lo, hi = curve.first_segment, curve.end_segment
    mu_min, mu_mean, mu_max = friction_span(mu_field, lo, hi, params.mu_dry)
    return CurveEnd(
        mu_min=mu_min,
        mu_mean=mu_mean,
        mu_max=mu_max,
        lubricated_length_m=lubricated_length_m(mu_field, params, dx_m, lo, hi),
        on_rail_g=span_sum(rail_mg, lo, hi) / 1000.0,
        over_lubrication_g=over_lubrication_g(rail_mg, params, dx_m, lo, hi),
    )


@dataclass(frozen=True)
class CurveRun:
    """A curve's outer rail over a run: sums and the run's mean wear index (N/mm²).

    Grease of the flange greasers standing in the curve (gauge face) and the top-of-rail
    units' product (``tor_grease_g``) and consumed grease (g), friction energy and the saving
    against dry (J), wear (µg). ``tor_energy_j``/``tor_dry_energy_j``/``tor_energy_saving_j``:
    the top of rail's over the curve, both rails (J; dry: every tread at ``mu_dry``).
    """

    passages: int
    grease_g: float
    tor_grease_g: float
    consumed_g: float
    energy_j: float
    dry_energy_j: float
    energy_saving_j: float
    wear_ug: float
    wear_index_n_mm2: float
    wear_regime: str
    dry_wear_index_n_mm2: float
    dry_wear_regime: str
    tor_energy_j: float
    tor_dry_energy_j: float
    tor_energy_saving_j: float


def curve_run(
    results: RunResults, track: str, curve: CurveSpan, lubricators: Sequence[str],
    interfaces: Mapping[str, str],
) -> CurveRun:
    """Figures of ``curve`` over the run; ``lubricators`` those standing in it.

    ``interfaces``: lubricator id -> interface (``lubricator_interfaces``), to split their
    product between the gauge face and the top of rail.
    """
    sums = results.tracks[track]
    for lub in lubricators:
        if lub not in interfaces:
            raise KeyError(f"lubricator {lub!r} stands in curve {curve.id} but its interface "
                           "is not known")
    flange = [lub for lub in lubricators if interfaces[lub] == "gauge_face"]
    tor = [lub for lub in lubricators if interfaces[lub] == "top_of_rail"]
    lo, hi, rail = curve.first_segment, curve.end_segment, curve.outer_rail
    energy = span_sum(sums.energy_j[rail], lo, hi)
    dry = span_sum(sums.dry_energy_j[rail], lo, hi)
    area = sums.area_length_mm2_m.get(curve.id, 0.0)
    iw = mean_wear_index_n_mm2(energy, area)
    iw_dry = mean_wear_index_n_mm2(dry, area)
    tor_energy = sum(span_sum(sums.tor_energy_j[r], lo, hi) for r in RAILS)
    tor_dry = sum(span_sum(sums.tor_dry_energy_j[r], lo, hi) for r in RAILS)
    return CurveRun(
        passages=sums.passages,
        grease_g=results.grease_of(flange),
        tor_grease_g=results.grease_of(tor),
        consumed_g=span_sum(sums.consumed_mg[rail], lo, hi) / 1000.0,
        energy_j=energy,
        dry_energy_j=dry,
        energy_saving_j=dry - energy,
        wear_ug=span_sum(sums.wear_ug[rail], lo, hi),
        wear_index_n_mm2=iw,
        wear_regime=regime_name(iw),
        dry_wear_index_n_mm2=iw_dry,
        dry_wear_regime=regime_name(iw_dry),
        tor_energy_j=tor_energy,
        tor_dry_energy_j=tor_dry,
        tor_energy_saving_j=tor_dry - tor_energy,
    )


@dataclass(frozen=True)
class RunTotals:
    """Every track of one or more runs: grease (g) and shots, consumed (g), energies (J).

    ``grease_g``/``shots``: the flange greasers' (gauge face); ``tor_grease_g``/``tor_shots``:
    the top-of-rail units' product. ``tor_consumed_g`` and ``tor_energy_j``,
    ``tor_dry_energy_j``, ``tor_energy_saving_j``: the top of rail's (g, J), every track and rail.
    """

    grease_g: float
    shots: int
    tor_grease_g: float
    tor_shots: int
    consumed_g: float
    energy_j: float
    dry_energy_j: float
    energy_saving_j: float
    tor_consumed_g: float
    tor_energy_j: float
    tor_dry_energy_j: float
    tor_energy_saving_j: float


def run_totals(runs: Sequence[RunResults], interfaces: Mapping[str, str]) -> RunTotals:
    """Totals over ``runs`` (each of its own tracks), tracks and rails in their order.

    ``interfaces``: lubricator id -> interface (``lubricator_interfaces``).
    """
    tracks = [t for run in runs for t in run.tracks.values()]
    energy = sum(float(a.sum()) for t in tracks for a in t.energy_j.values())
    dry = sum(float(a.sum()) for t in tracks for a in t.dry_energy_j.values())
    consumed = sum(float(a.sum()) for t in tracks for a in t.consumed_mg.values())
    tor_energy = sum(float(a.sum()) for t in tracks for a in t.tor_energy_j.values())
    tor_dry = sum(float(a.sum()) for t in tracks for a in t.tor_dry_energy_j.values())
    tor_consumed = sum(float(a.sum()) for t in tracks for a in t.tor_consumed_mg.values())
    flange = [run.by_interface(interfaces, "gauge_face") for run in runs]
    tor = [run.by_interface(interfaces, "top_of_rail") for run in runs]
    return RunTotals(
        grease_g=float(sum(g for g, _ in flange)),
        shots=int(sum(n for _, n in flange)),
        tor_grease_g=float(sum(g for g, _ in tor)),
        tor_shots=int(sum(n for _, n in tor)),
        consumed_g=consumed / 1000.0,
        energy_j=energy,
        dry_energy_j=dry,
        energy_saving_j=dry - energy,
        tor_consumed_g=tor_consumed / 1000.0,
        tor_energy_j=tor_energy,
        tor_dry_energy_j=tor_dry,
        tor_energy_saving_j=tor_dry - tor_energy,
    )


CurveSpans = dict[str, tuple[list[str], IntArray, IntArray]]
"""Per outer rail of a track: its curves' ids, first segments and end segments."""

_CURVE_SPANS: "weakref.WeakKeyDictionary[LineModel, dict[str, CurveSpans]]" = (
    weakref.WeakKeyDictionary()
)


def _curve_spans(line: LineModel, track: str) -> CurveSpans:
    """The curves of a track per outer rail, as spans of segments (``add_lengths``), kept."""
    per_track = _CURVE_SPANS.setdefault(line, {})
    found = per_track.get(track)
    if found is None:
        spans: dict[str, tuple[list[str], list[int], list[int]]] = {}
        for curve in line.curves(track):
            ids, first, end = spans.setdefault(curve.outer_rail, ([], [], []))
            ids.append(curve.id)
            first.append(curve.first_segment)
            end.append(curve.end_segment)
        found = per_track[track] = {
            rail: (ids, np.asarray(first, dtype=np.int64), np.asarray(end, dtype=np.int64))
            for rail, (ids, first, end) in spans.items()
        }
    return found


_SUPPORTS: IdCache[FloatArray, tuple[IntArray, IntArray] | None] = IdCache()
"""``_support`` per read-only array."""


def _support(values: FloatArray) -> tuple[IntArray, IntArray] | None:
    """``[lo, hi)`` runs of a read-only array's non-zero elements, where they are sparse.

    None if the array is writeable, or if the runs cover more than half of it (a whole-array
    add is then the cheaper, with the same bits). Read-only arrays are those a contact
    shares with all its passages, made once: the model's dry energy of a rail (``mu_dry
    q_max`` summed over the wheels, positive exactly where some wheel's flange touches,
    ``TwinModel._advance``) and a dry top of rail's (``twin.summary.dry_top_of_rail``). A
    writeable one may change: the caller adds it whole.
    """
    return None if values.flags.writeable else _SUPPORTS.get(values, _sparse_runs)


def _sparse_runs(values: FloatArray) -> tuple[IntArray, IntArray] | None:
    edges = np.flatnonzero(np.diff(np.concatenate(([0], values != 0.0, [0])).astype(np.int8)))
    lo, hi = edges[0::2].astype(np.int64), edges[1::2].astype(np.int64)
    return (lo, hi) if 2 * int(np.sum(hi - lo)) <= values.shape[0] else None


@jit
def _add_on_spans(total: FloatArray, values: FloatArray, lo: IntArray, hi: IntArray) -> None:
    """``total[i] += values[i]`` for every ``i`` in the runs ``[lo[k], hi[k])``."""
    for k in range(lo.shape[0]):
        for i in range(lo[k], hi[k]):
            total[i] += values[i]
