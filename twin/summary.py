"""Summaries of the twin state and of a passage: per lubricator zone, per curve, per rail.

Pure functions (no IO) over a ``TwinModel`` and the ``PassageResult`` it returned. Curves
and zones are the summary message's models (``schemas.summary.CurveSummary``,
``ZoneSummary``: plain floats, strings and bools, ``model_dump`` gives JSON-serialisable
dicts); the mass balance is a frozen dataclass (``RailBalance.to_dict``).

Definitions (SPEC §1, §3, §4):

- **published friction field** ``mu(rail_mg[i] / dx)`` (-): what a clean flange meets on the
  rail, the law on lubricant per metre (``TwinModel.mu_field``; seed 000 eq. (1) as corrected
  in SPEC §1; docs/transport.md);
- **lubricated length** (m): the number of segments of a span where the published field is
  below ``TransportParameters.mu_mid`` (midpoint of ``mu_lub`` and ``mu_dry``, 0.2885 by
  default), times ``dx`` (SPEC §1 "Lubricated length", §3 "Curves");
- **zone** of a lubricator on one rail (``LineModel.zones``): from its segment to the next
  lubricator's segment downstream on the same rail, or to the end of the track (SPEC §1);
  applied, consumed and remaining lubricant and friction energy are attributed to it;
- **energy saving** (J): ``dry_energy_j - energy_j``, the frictional energy a dry passage
  (``mu = mu_dry`` everywhere) would have dissipated minus what this one did (SPEC §4);
- **wear** (µg) from thesis eq. 22 per wheel and segment (``RailResult.wear_ug``), and the
  **mean wear index of a curve** (N/mm²)
  ``Iw_mean = sum_i E_i / sum_{(w, i) in flange contact} dx * A[w, i]``:
  the frictional energy of the curve's outer rail (J = N·m) over the contact-area-weighted
  length of all wheel-segments in flange contact (m·mm²). Because ``E = T * gamma * dx``
  per wheel and segment, this is the area-weighted mean of ``Iw = T * gamma / A`` over the
  flange contacts of the passage (thesis eq. 21-22; SPEC §4); with a constant area, as the
  built-in estimator has, it is the plain mean. Its regime is ``twin.wear.wear_regime``.
- **mass balance** of a rail (mg): ``initial on rail + dosed + brought by the wheels = on
  rail + left on the wheels leaving the track + consumed``, to floating-point rounding
  (SPEC §1);
- **grease balance** of the line (mg; ``GreaseBalance``, docs/model.md): ``opening +
  dispensed = consumed + on rails + on wheels + lost``, ``lost`` by cause (carried off the
  line with wheel memory off, expired on the wheels off the line, and whatever causes the
  model's ledgers hold), to float64 rounding;
- **over-lubrication** of a curve (g): lubricant on its outer rail beyond what keeps mu
  within 1 % of ``mu_lub`` (``over_lubrication_g``);
- **top of rail of a curve** (issue 12): ``tor_mu_mean``/``tor_mu_min`` the published
  adhesion field (``TwinModel.adhesion_field``) over the curve's segments of both rails (a
  tread runs on each; the mean of the two rails' means, the lower minimum);
  ``tor_energy_kj`` the treads' frictional energy of the passage on both rails there,
  ``tor_saving_pct = 100 (dry - energy) / dry`` against the same passage on a dry top of rail
  (0 without a passage or without tread energy);
- **wear of the treads of a curve** (issue 12): per segment ``i`` of each rail the treads'
  wear index ``Iw_i = E_i / (dx sum_w A_w)`` (N/mm²; ``E_i`` the treads' energy there,
  ``A_w`` each wheel's Hertz tread area, ``TreadContact.area_mm2``: the area-weighted mean
  over the wheels, as the flange's curve index is) and eq. 22 (``twin.wear``; the same law:
  the tread and the rail crown are the same R8T / UIC60 900A pair as flange and gauge face)
  ``wear_i = rate(Iw_i) dx sum_w A_w`` (µg), summed over the curve's segments of both rails
  (``tor_wear_ug``; ``tor_dry_wear_ug`` for a dry top of rail). Exact per wheel in the mild
  regime, where ``rate dx A = 5.3 E`` does not depend on how the energy splits between
  wheels; above it, the mean over the wheels stands for each (assumption: no tread reaches
  10.4 N/mm² on the bundled lines, dry curve 4's leading wheel about 1.6).
  ``tor_wear_index_n_mm2`` is ``sum E / (n dx sum_w A_w)`` over the curve's ``n`` segments
  of both rails, ``tor_wear_regime`` its regime;
- **grease balance per interface** (``INTERFACES``): the gauge face's (flange grease, the
  ledgers ``TwinModel.ledgers``) and the top of rail's (``TwinModel.tor_ledgers``), each
  closing on its own: nothing moves between the two.
"""

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.parameters import TransportParameters
from schemas.summary import CurveSummary, ZoneSummary
from twin.contact import PassageContact
from twin.geometry import RAILS, CurveSpan
from twin.id_cache import IdCache
from twin.line_model import Zone
from twin.model import (
    LOST_CARRIED_OFF,
    LOST_EXPIRED,
    Ledger,
    PassageResult,
    RailResult,
    TorPassageResult,
    TorRailResult,
    TwinModel,
)
from twin.wear import WearRegime, wear_rate_array, wear_regime

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


# ----- span primitives (arrays in track chainage order) -----------------------------------


def lubricated_mask(mu_field: FloatArray, params: TransportParameters) -> BoolArray:
    """Segments whose published friction is below ``mu_mid`` (SPEC §1 "Lubricated length")."""
    return np.asarray(mu_field < params.mu_mid)


def lubricated_length_m(
    mu_field: FloatArray, params: TransportParameters, dx_m: float,
    first_segment: int = 0, end_segment: int | None = None,
) -> float:
    """Lubricated length (m) of segments ``[first_segment, end_segment)`` of a rail."""
    span = mu_field[first_segment:end_segment]
    return float(np.count_nonzero(lubricated_mask(span, params))) * dx_m


def span_sum(values: FloatArray | None, first: int, end: int) -> float:
    """Sum of ``values[first:end]``; 0 when there is no passage (``values is None``)."""
    return 0.0 if values is None else float(values[first:end].sum())


def friction_span(
    mu_field: FloatArray, first: int, end: int, mu_dry: float
) -> tuple[float, float, float]:
    """(min, mean, max) of the published friction over ``[first, end)`` (-); ``mu_dry`` if empty."""
    mu = mu_field[first:end]
    if not mu.size:
        return mu_dry, mu_dry, mu_dry
    return float(mu.min()), float(mu.mean()), float(mu.max())


def _track_order(values: npt.NDArray[Any], reverse: bool) -> npt.NDArray[Any]:
    """Columns of a travel-order array (``RailContact``) in track chainage order."""
    return values[..., ::-1] if reverse else values


def regime_name(wear_index_n_mm2: float) -> str:
    """Name of the wear regime of thesis eq. 22 (``none``/``mild``/``severe``/``catastrophic``)."""
    return WearRegime(int(wear_regime(wear_index_n_mm2))).name.lower()


# ----- zones ---------------------------------------------------------------------------


def zone_summary(
    model: TwinModel, zone: Zone, mu_field: FloatArray, rail_result: RailResult | None = None
) -> ZoneSummary:
    """Figures of one zone; ``mu_field`` is the rail's published field (``model.mu_field``).

    Without ``rail_result`` (state only) the passage quantities are zero.
    """
    line = model.line
    lo, hi = zone.first_segment, zone.end_segment
    lubricator = line.lubricators[zone.lubricator]
    energy = span_sum(None if rail_result is None else rail_result.energy_j, lo, hi)
    dry = span_sum(None if rail_result is None else rail_result.dry_energy_j, lo, hi)
    reservoir_kg = model.reservoir_g[zone.lubricator] / 1000.0
    return ZoneSummary(
        lubricator=zone.lubricator,
        track=zone.track,
        rail=zone.rail,
        start_m=lo * line.dx_m,
        end_m=hi * line.dx_m,
        applied_mg=0.0 if rail_result is None else float(
            rail_result.dosed_by.get(zone.lubricator, 0.0)
        ),
        consumed_mg=span_sum(None if rail_result is None else rail_result.consumed_mg, lo, hi),
        on_rail_mg=span_sum(model.rail_mg(zone.track, zone.rail), lo, hi),
        lubricated_length_m=lubricated_length_m(mu_field, line.params.transport, line.dx_m, lo, hi),
        energy_j=energy,
        dry_energy_j=dry,
        energy_saving_j=dry - energy,
        reservoir_kg=reservoir_kg,
        low_level=bool(reservoir_kg < lubricator.reservoir.low_level_kg),
    )


def zone_summaries(
    model: TwinModel, track: str, result: PassageResult | None = None
) -> list[ZoneSummary]:
    """Every lubricator zone of a track, left rail then right, in chainage order."""
    _check_track(track, result)
    summaries: list[ZoneSummary] = []
    for (zone_track, rail), zones in model.line.zones.items():
        if zone_track != track:
            continue
        mu = model.mu_field(track, rail)
        rail_result = None if result is None else result.rails[rail]
        summaries.extend(zone_summary(model, zone, mu, rail_result) for zone in zones)
    return summaries


# ----- curves --------------------------------------------------------------------------


def contact_area_length_mm2_m(
    contact: PassageContact, rail: str, first_segment: int, end_segment: int, dx_m: float
) -> tuple[float, float]:
    """(sum of ``dx * A`` over wheel-segments in flange contact (m·mm²), contact length (m)).

    Over track segments ``[first_segment, end_segment)`` of ``rail``; the contact length
    counts segments where at least one wheel is in flange contact.
    """
    rail_contact = contact.rails[rail]
    in_contact = _track_order(rail_contact.q_max_j > 0.0, contact.reverse)[
        :, first_segment:end_segment
    ]
    area = _track_order(rail_contact.area_mm2, contact.reverse)[:, first_segment:end_segment]
    weighted = float(np.sum(np.where(in_contact, area, 0.0))) * dx_m
    length = float(np.count_nonzero(np.any(in_contact, axis=0))) * dx_m
    return weighted, length


def mean_wear_index_n_mm2(energy_j: float, area_length_mm2_m: float) -> float:
    """``Iw_mean = sum E / sum dx A`` (N/mm²; J / (m·mm²) = N/mm²); 0 without flange contact."""
    return energy_j / area_length_mm2_m if area_length_mm2_m > 0.0 else 0.0


def tread_wear(
    energy_j: FloatArray, area_sum_mm2: float, dx_m: float
) -> tuple[float, float]:
    """(wear in µg, mean wear index in N/mm²) of the treads over segments' energies (J).

    ``Iw_i = E_i / (dx sum_w A_w)``, ``wear = sum_i rate(Iw_i) dx sum_w A_w`` (thesis eq. 22;
    module docs); (0, 0) without segments or without a tread area.
    """
    if area_sum_mm2 <= 0.0 or not energy_j.size:
        return 0.0, 0.0
    area_length = dx_m * area_sum_mm2  # m·mm²
    wear = float(np.sum(wear_rate_array(energy_j / area_length))) * area_length
    return wear, float(energy_j.sum()) / (energy_j.size * area_length)


def curve_summary(
    model: TwinModel,
    track: str,
    curve: CurveSpan,
    mu_field: FloatArray,
    rail_result: RailResult | None = None,
    contact: PassageContact | None = None,
    tor_fields: dict[str, FloatArray] | None = None,
    tor_result: TorPassageResult | None = None,
) -> CurveSummary:
    """Figures of one curve over its outer rail; ``mu_field`` is that rail's published field.

    ``rail_result`` is the outer rail's part of the passage and ``contact`` the passage's
    contact conditions (``model.passage_contact``); without them the passage quantities and
    the wear index are zero.
    """
    line = model.line
    lo, hi = curve.first_segment, curve.end_segment
    mu_min, mu_mean, mu_max = friction_span(mu_field, lo, hi, line.params.transport.mu_dry)
    rr = rail_result

    def passage_sum(name: str) -> float:
        return 0.0 if rr is None else span_sum(getattr(rr, name), lo, hi)

    energy, dry = passage_sum("energy_j"), passage_sum("dry_energy_j")
    wear, dry_wear = passage_sum("wear_ug"), passage_sum("dry_wear_ug")
    area_length, contact_m = (
        (0.0, 0.0) if contact is None
        else contact_area_length_mm2_m(contact, curve.outer_rail, lo, hi, line.dx_m)
    )
    iw = mean_wear_index_n_mm2(energy, area_length)
    iw_dry = mean_wear_index_n_mm2(dry, area_length)
    tor = tor_fields or {rail: model.adhesion_field(track, rail) for rail in RAILS}
    tor_spans = [friction_span(tor[rail], lo, hi, float(tor[rail][0])) for rail in RAILS]
    tor_energy = tor_dry = 0.0
    tor_wear = {"energy_j": 0.0, "dry_energy_j": 0.0}
    tor_index = dict(tor_wear)
    if tor_result is not None:
        for rail in RAILS:
            tor_energy += span_sum(tor_result.rails[rail].energy_j, lo, hi)
            tor_dry += span_sum(tor_result.rails[rail].dry_energy_j, lo, hi)
        if contact is not None and contact.tread:
            for name in tor_wear:
                energies = np.concatenate(
                    [getattr(tor_result.rails[rail], name)[lo:hi] for rail in RAILS]
                )
                # one consist: both rails' wheels have the same loads, hence areas
                tor_wear[name], tor_index[name] = tread_wear(
                    energies, contact.tread[RAILS[0]].area_sum_mm2, line.dx_m
                )
    return CurveSummary(
        curve=curve.id,
        track=track,
        outer_rail=curve.outer_rail,
        radius_m=float(curve.radius_m),
        start_m=float(curve.start_m),
        end_m=float(curve.end_m),
        mu_min=mu_min,
        mu_mean=mu_mean,
        mu_max=mu_max,
        lubricated_length_m=lubricated_length_m(mu_field, line.params.transport, line.dx_m, lo, hi),
        on_rail_mg=span_sum(model.rail_mg(track, curve.outer_rail), lo, hi),
        over_lubrication_g=over_lubrication_g(
            model.rail_mg(track, curve.outer_rail), line.params.transport, line.dx_m, lo, hi
        ),
        energy_j=energy,
        dry_energy_j=dry,
        energy_saving_j=dry - energy,
        wear_ug=wear,
        dry_wear_ug=dry_wear,
        wear_saving_ug=dry_wear - wear,
        flange_contact_length_m=contact_m,
        wear_index_n_mm2=iw,
        wear_regime=regime_name(iw),
        dry_wear_index_n_mm2=iw_dry,
        dry_wear_regime=regime_name(iw_dry),
        tor_mu_mean=float(np.mean([span[1] for span in tor_spans])),
        tor_mu_min=min(span[0] for span in tor_spans),
        tor_energy_kj=tor_energy / 1000.0,
        tor_saving_pct=100.0 * (tor_dry - tor_energy) / tor_dry if tor_dry > 0.0 else 0.0,
        tor_wear_ug=tor_wear["energy_j"],
        tor_dry_wear_ug=tor_wear["dry_energy_j"],
        tor_wear_index_n_mm2=tor_index["energy_j"],
        tor_wear_regime=regime_name(tor_index["energy_j"]),
        tor_dry_wear_index_n_mm2=tor_index["dry_energy_j"],
        tor_dry_wear_regime=regime_name(tor_index["dry_energy_j"]),
    )


_DRY_TOR: IdCache[PassageContact, dict[float, TorPassageResult]] = IdCache()
"""``dry_top_of_rail`` per contact, by the top of rail's mu_dry."""


def dry_top_of_rail(model: TwinModel, contact: PassageContact) -> TorPassageResult:
    """The top of rail of a passage the model skipped (nothing on rails or treads): dry.

    Every tread dissipates ``mu_dry q_tor`` (``TreadContact.dry_energy_j``), nothing moves.
    The same for every passage of a contact: made once, its arrays read-only (a replay asks
    for it at every passage of a line without top-of-rail units).
    """
    mu_dry = model.line.params.top_of_rail.mu_dry
    per_mu = _DRY_TOR.get(contact, lambda _: {})
    found = per_mu.get(mu_dry)
    if found is None:
        rails = {}
        for rail in RAILS:
            dry = _track_order(contact.tread[rail].dry_energy_j(mu_dry), contact.reverse)
            zeros = np.zeros_like(dry)
            dry.flags.writeable = zeros.flags.writeable = False
            rails[rail] = TorRailResult(dry, dry, zeros, zeros)
        found = per_mu[mu_dry] = TorPassageResult(rails, {})
    return found


def curve_summaries(
    model: TwinModel, track: str, result: PassageResult | None = None
) -> list[CurveSummary]:
    """Every curve of a track in chainage order, over its outer rail."""
    _check_track(track, result)
    contact = None if result is None else model.passage_contact(result.passage)
    fields: dict[str, FloatArray] = {}
    tor = {rail: model.adhesion_field(track, rail) for rail in RAILS}
    tor_result = None if result is None else result.top_of_rail
    if result is not None and tor_result is None and contact is not None and contact.tread:
        tor_result = dry_top_of_rail(model, contact)  # skipped: a dry passage's figures
    summaries = []
    for curve in model.line.curves(track):
        rail = curve.outer_rail
        if rail not in fields:
            fields[rail] = model.mu_field(track, rail)
        rail_result = None if result is None else result.rails[rail]
        summaries.append(curve_summary(
            model, track, curve, fields[rail], rail_result, contact, tor, tor_result
        ))
    return summaries


# ----- mass balance --------------------------------------------------------------------


@dataclass(frozen=True)
class RailBalance:
    """Mass balance of one rail over one passage or a run of passages (mg; SPEC §1).

    ``initial_on_rail_mg + dosed_mg + brought_by_wheels_mg = on_rail_mg + left_on_wheels_mg
    + consumed_mg + lost_mg`` (``lost_mg``: out of flange contact, aged and washed off;
    ``twin.climate``).
    """

    track: str
    rail: str
    initial_on_rail_mg: float  # on the rail before the first passage counted (mg)
    dosed_mg: float  # wheel doses plus rail deposits (mg)
    on_rail_mg: float  # on the rail after the last passage counted (mg)
    left_on_wheels_mg: float  # carried off the track's end by the wheels (mg)
    consumed_mg: float  # consumed by friction (mg)
    brought_by_wheels_mg: float = 0.0  # the wheels brought from the train's last passage (mg)
    lost_mg: float = 0.0  # lost out of flange contact, aged and washed off (mg)

    @property
    def residual_mg(self) -> float:
        """What the balance fails to account for (mg): zero up to rounding."""
        return (self.initial_on_rail_mg + self.dosed_mg + self.brought_by_wheels_mg) - (
            self.on_rail_mg + self.left_on_wheels_mg + self.consumed_mg + self.lost_mg
        )

    def then(self, later: "RailBalance") -> "RailBalance":
        """Chain ``later`` (same rail) onto this balance: one balance over both."""
        if (later.track, later.rail) != (self.track, self.rail):
            raise ValueError(
                f"cannot chain the balance of {later.track}/{later.rail} onto "
                f"{self.track}/{self.rail}: balances must be of the same rail"
            )
        return RailBalance(
            track=self.track,
            rail=self.rail,
            initial_on_rail_mg=self.initial_on_rail_mg,
            dosed_mg=self.dosed_mg + later.dosed_mg,
            on_rail_mg=later.on_rail_mg,
            left_on_wheels_mg=self.left_on_wheels_mg + later.left_on_wheels_mg,
            consumed_mg=self.consumed_mg + later.consumed_mg,
            brought_by_wheels_mg=self.brought_by_wheels_mg + later.brought_by_wheels_mg,
            lost_mg=self.lost_mg + later.lost_mg,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict of the fields and the residual."""
        return {**asdict(self), "residual_mg": self.residual_mg}


def rail_balance(
    rail_result: RailResult, on_rail_before_mg: float, on_rail_after_mg: float
) -> RailBalance:
    """Mass balance of one rail over one passage, from the totals on the rail around it (mg)."""
    return RailBalance(
        track=rail_result.track,
        rail=rail_result.rail,
        initial_on_rail_mg=float(on_rail_before_mg),
        dosed_mg=rail_result.dosed_mg,
        on_rail_mg=float(on_rail_after_mg),
        left_on_wheels_mg=float(rail_result.wheel_exit_mg),
        consumed_mg=float(rail_result.consumed_mg.sum()),
        brought_by_wheels_mg=float(rail_result.wheel_in_mg),
        lost_mg=float(rail_result.lost_mg),
    )


# ----- the whole grease balance -------------------------------------------------------------


@dataclass(frozen=True)
class GreaseBalance:
    """Where the grease went (mg): ``opening + dispensed = consumed + on rails + on wheels + lost``.

    ``opening_mg``: on the rails and wheels when the balance starts (the state's ledgers
    began, or an earlier balance: ``since``); ``lost_mg`` by cause, every cause the model's
    ledgers hold plus the off-line decay of the wheels up to the balance's time.
    """

    opening_mg: float
    dispensed_mg: float
    consumed_mg: float
    on_rails_mg: float
    on_wheels_mg: float
    lost_mg: dict[str, float]

    @property
    def lost_total_mg(self) -> float:
        """Every cause of ``lost_mg`` together (mg)."""
        return float(sum(self.lost_mg.values()))

    @property
    def residual_mg(self) -> float:
        """What the balance fails to account for (mg): zero up to float64 rounding."""
        return (self.opening_mg + self.dispensed_mg) - (
            self.consumed_mg + self.on_rails_mg + self.on_wheels_mg + self.lost_total_mg
        )

    def since(self, earlier: "GreaseBalance", *, wheels_net: bool = False) -> "GreaseBalance":
        """The balance between ``earlier`` and this one: opening with what it held.

        ``wheels_net``: ``on_wheels_mg`` is a net flow (a track's, ``track_balance``), not
        what the wheels hold: it is differenced and not part of the opening.
        """
        causes = list(dict.fromkeys([*earlier.lost_mg, *self.lost_mg]))
        return GreaseBalance(
            opening_mg=earlier.on_rails_mg + (0.0 if wheels_net else earlier.on_wheels_mg),
            dispensed_mg=self.dispensed_mg - earlier.dispensed_mg,
            consumed_mg=self.consumed_mg - earlier.consumed_mg,
            on_rails_mg=self.on_rails_mg,
            on_wheels_mg=self.on_wheels_mg - (earlier.on_wheels_mg if wheels_net else 0.0),
            lost_mg={
                c: self.lost_mg.get(c, 0.0) - earlier.lost_mg.get(c, 0.0) for c in causes
            },
        )

    def plus(self, other: "GreaseBalance") -> "GreaseBalance":
        """The balance of two disjoint parts (tracks) together."""
        causes = list(dict.fromkeys([*self.lost_mg, *other.lost_mg]))
        return GreaseBalance(
            self.opening_mg + other.opening_mg, self.dispensed_mg + other.dispensed_mg,
            self.consumed_mg + other.consumed_mg, self.on_rails_mg + other.on_rails_mg,
            self.on_wheels_mg + other.on_wheels_mg,
            {c: self.lost_mg.get(c, 0.0) + other.lost_mg.get(c, 0.0) for c in causes},
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable figures in grams (g), with the residual (g)."""
        return {
            "opening_g": self.opening_mg / 1000.0,
            "dispensed_g": self.dispensed_mg / 1000.0,
            "consumed_g": self.consumed_mg / 1000.0,
            "on_rails_g": self.on_rails_mg / 1000.0,
            "on_wheels_g": self.on_wheels_mg / 1000.0,
            "lost_g": {cause: mg / 1000.0 for cause, mg in self.lost_mg.items()},
            "lost_total_g": self.lost_total_mg / 1000.0,
            "residual_g": self.residual_mg / 1000.0,
        }


INTERFACES = ("gauge_face", "top_of_rail")
"""The two interfaces of a rail (issue 12): the gauge face (flange grease) and the top of rail."""


def _check_interface(interface: str) -> bool:
    """True for the top of rail; ``ValueError`` naming the interfaces for anything else."""
    if interface not in INTERFACES:
        raise ValueError(f"interface {interface!r}: expected one of {list(INTERFACES)}")
    return interface == "top_of_rail"


def grease_balance(
    model: TwinModel, at_ns: int | None = None, interface: str = "gauge_face"
) -> GreaseBalance:
    """The line's grease balance since the state's ledgers began, at event time ``at_ns``.

    The wheels' lubricant is decayed to ``at_ns`` (default: as each train left the line) and
    the decay since counts as expired on the wheels. ``interface``: the gauge face's grease
    or the top of rail's product (``INTERFACES``), each its own balance.
    """
    if _check_interface(interface):
        return _tor_balance(model, at_ns)
    ledgers = list(model.ledgers.values())
    on_wheels, pending = model.on_wheels_mg(at_ns)
    lost = model.lost_mg()
    if pending:
        lost[LOST_EXPIRED] = lost.get(LOST_EXPIRED, 0.0) + pending
    return _ledgers_balance(ledgers, model.total_on_rails_mg(), on_wheels, lost)


def _tor_balance(model: TwinModel, at_ns: int | None) -> GreaseBalance:
    ledgers = list(model.tor_ledgers.values())
    on_wheels, pending = model.on_wheels_mg(at_ns, top_of_rail=True)
    lost: dict[str, float] = {}
    for ledger in ledgers:
        for cause, mass in ledger.lost_mg.items():
            lost[cause] = lost.get(cause, 0.0) + mass
    expired = model.tor_wheels_forgotten_mg + pending
    if expired:
        lost[LOST_EXPIRED] = lost.get(LOST_EXPIRED, 0.0) + expired
    return _ledgers_balance(ledgers, model.total_tor_mg(), on_wheels, lost)


def _ledgers_balance(
    ledgers: list[Ledger], on_rails_mg: float, on_wheels_mg: float, lost_mg: dict[str, float]
) -> GreaseBalance:
    """The balance of tracks' ledgers of one interface with what lies on rails and wheels."""
    return GreaseBalance(
        opening_mg=float(sum(ledger.opening_mg for ledger in ledgers)),
        dispensed_mg=float(sum(ledger.dispensed_mg for ledger in ledgers)),
        consumed_mg=float(sum(ledger.consumed_mg for ledger in ledgers)),
        on_rails_mg=on_rails_mg,
        on_wheels_mg=on_wheels_mg,
        lost_mg=lost_mg,
    )


def track_balance(model: TwinModel, track: str, interface: str = "gauge_face") -> GreaseBalance:
    """One track's grease balance since its ledger began (mg), of one interface.

    ``on_wheels_mg`` is the net the wheels took off the track into the fleet (carried off
    its end less brought in from the trains' last passages): opening + dispensed = consumed
    + on its rails + that net + lost on it.
    """
    tor = _check_interface(interface)
    ledger = (model.tor_ledgers if tor else model.ledgers)[track]
    arrays = model.tor_mg if tor else {k: model.rail_mg(*k) for k in model.line.rails}
    return GreaseBalance(
        opening_mg=ledger.opening_mg,
        dispensed_mg=ledger.dispensed_mg,
        consumed_mg=ledger.consumed_mg,
        on_rails_mg=float(sum(
            float(arrays[(t, r)].sum()) for t, r in model.line.rails if t == track
        )),
        on_wheels_mg=ledger.to_wheels_mg - ledger.from_wheels_mg,
        lost_mg=dict(ledger.lost_mg),
    )


# ----- the grease balance per zone ------------------------------------------------------------

WHEEL_CAUSES = (LOST_CARRIED_OFF, LOST_EXPIRED)
"""Lost causes of the fleet's wheels (off the line); every other cause is a zone's."""


@dataclass(frozen=True)
class ZoneBalance:
    """Where the grease of one zone went (mg; ``twin.model.ZoneLedger``, docs/model.md).

    ``opening + dispensed + carried_in = consumed + on_rail + lost + carried_out``.
    ``lubricator`` is ``""`` for a rail's upstream stretch (``twin.line_model.UPSTREAM``);
    the fleet's part (``wheel_balance``) has ``track == rail == lubricator == ""``: its
    ``carried_in`` is what the wheels took off the tracks' ends, ``carried_out`` what they
    brought onto them, ``on_rail`` what they hold.
    """

    track: str
    rail: str
    lubricator: str
    start_m: float
    end_m: float
    opening_mg: float
    dispensed_mg: float
    carried_in_mg: float
    consumed_mg: float
    on_rail_mg: float
    lost_mg: dict[str, float]
    carried_out_mg: float

    @property
    def lost_total_mg(self) -> float:
        """Every cause of ``lost_mg`` together (mg)."""
        return float(sum(self.lost_mg.values()))

    @property
    def residual_mg(self) -> float:
        """What the zone's balance fails to account for (mg): zero up to float64 rounding."""
        return (self.opening_mg + self.dispensed_mg + self.carried_in_mg) - (
            self.consumed_mg + self.on_rail_mg + self.lost_total_mg + self.carried_out_mg
        )

    def since(self, earlier: "ZoneBalance") -> "ZoneBalance":
        """The zone's balance between ``earlier`` (same zone) and this one."""
        if (earlier.track, earlier.rail, earlier.lubricator) != (
            self.track, self.rail, self.lubricator
        ):
            raise ValueError(
                f"cannot difference zone {earlier.track}/{earlier.rail}/{earlier.lubricator} "
                f"from {self.track}/{self.rail}/{self.lubricator}: balances of one zone only"
            )
        causes = list(dict.fromkeys([*earlier.lost_mg, *self.lost_mg]))
        return ZoneBalance(
            self.track, self.rail, self.lubricator, self.start_m, self.end_m,
            opening_mg=earlier.on_rail_mg,
            dispensed_mg=self.dispensed_mg - earlier.dispensed_mg,
            carried_in_mg=self.carried_in_mg - earlier.carried_in_mg,
            consumed_mg=self.consumed_mg - earlier.consumed_mg,
            on_rail_mg=self.on_rail_mg,
            lost_mg={c: self.lost_mg.get(c, 0.0) - earlier.lost_mg.get(c, 0.0) for c in causes},
            carried_out_mg=self.carried_out_mg - earlier.carried_out_mg,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable figures in grams (g), with the residual (g)."""
        return {
            "track": self.track,
            "rail": self.rail,
            "lubricator": self.lubricator or None,
            "start_m": self.start_m,
            "end_m": self.end_m,
            "opening_g": self.opening_mg / 1000.0,
            "dispensed_g": self.dispensed_mg / 1000.0,
            "carried_in_g": self.carried_in_mg / 1000.0,
            "consumed_g": self.consumed_mg / 1000.0,
            "on_rail_g": self.on_rail_mg / 1000.0,
            "lost_g": {cause: mg / 1000.0 for cause, mg in self.lost_mg.items()},
            "lost_total_g": self.lost_total_mg / 1000.0,
            "carried_out_g": self.carried_out_mg / 1000.0,
            "residual_g": self.residual_mg / 1000.0,
        }


def zone_balances(
    model: TwinModel, track: str | None = None, interface: str = "gauge_face"
) -> list[ZoneBalance]:
    """Every zone's balance since its ledger began (of ``track``, default every track).

    Per rail the upstream stretch, then the lubricators' zones in chainage order
    (``LineModel.regions``), left rail then right. ``interface="top_of_rail"``: the top of
    rail's zones, cut at its units (``LineModel.tor_regions``; a unit on both rails has a
    zone on each).
    """
    line = model.line
    tor = _check_interface(interface)
    balances = []
    for (zone_track, rail), regions in (line.tor_regions if tor else line.regions).items():
        if track is not None and zone_track != track:
            continue
        ledgers = (model.tor_ledgers if tor else model.ledgers)[zone_track].zones
        on = model.tor_mg[(zone_track, rail)] if tor else model.rail_mg(zone_track, rail)
        on_rail = regions.sums(np.asarray(on)).tolist()
        for zone, mg in zip(regions.zones, on_rail, strict=True):
            ledger = ledgers[zone.key]
            balances.append(ZoneBalance(
                zone_track, rail, zone.lubricator,
                zone.first_segment * line.dx_m, zone.end_segment * line.dx_m,
                opening_mg=ledger.opening_mg,
                dispensed_mg=ledger.dispensed_mg,
                carried_in_mg=ledger.carried_in_mg,
                consumed_mg=ledger.consumed_mg,
                on_rail_mg=mg,
                lost_mg=dict(ledger.lost_mg),
                carried_out_mg=ledger.carried_out_mg,
            ))
    return balances


def wheel_balance(
    model: TwinModel, at_ns: int | None = None, interface: str = "gauge_face"
) -> ZoneBalance:
    """The fleet's wheels as one more part of the line (mg; ``ZoneBalance``).

    In: what the running wheels took off every track's end; out: what they brought onto the
    tracks' starts; held: on the wheels at ``at_ns`` (``grease_balance``); lost: carried off
    the line and expired off the line (``WHEEL_CAUSES``). The flanges', or the treads' with
    ``interface="top_of_rail"``.
    """
    tor = _check_interface(interface)
    on_wheels, pending = model.on_wheels_mg(at_ns, top_of_rail=tor)
    lost = _tor_balance(model, at_ns).lost_mg if tor else model.lost_mg()
    if pending and not tor:  # _tor_balance counted it
        lost[LOST_EXPIRED] = lost.get(LOST_EXPIRED, 0.0) + pending
    ledgers = (model.tor_ledgers if tor else model.ledgers).values()
    return ZoneBalance(
        "", "", "", 0.0, 0.0,
        opening_mg=0.0,
        dispensed_mg=0.0,
        carried_in_mg=float(sum(ledger.wheels_out_mg for ledger in ledgers)),
        consumed_mg=0.0,
        on_rail_mg=on_wheels,
        lost_mg={c: lost[c] for c in WHEEL_CAUSES if c in lost},
        carried_out_mg=float(sum(ledger.wheels_in_mg for ledger in ledgers)),
    )


def parts_total(zones: list[ZoneBalance], wheels: ZoneBalance) -> GreaseBalance:
    """The line's balance as the sum of its parts: every zone and the fleet's wheels.

    Term by term it equals ``grease_balance`` to rounding; the carried terms cancel (what
    one part carries out another carries in) and are not part of the line's balance.
    """
    lost: dict[str, float] = {}
    for part in [*zones, wheels]:
        for cause, mg in part.lost_mg.items():
            lost[cause] = lost.get(cause, 0.0) + mg
    return GreaseBalance(
        opening_mg=float(sum(z.opening_mg for z in zones)) + wheels.opening_mg,
        dispensed_mg=float(sum(z.dispensed_mg for z in zones)),
        consumed_mg=float(sum(z.consumed_mg for z in zones)),
        on_rails_mg=float(sum(z.on_rail_mg for z in zones)),
        on_wheels_mg=wheels.on_rail_mg,
        lost_mg=lost,
    )


OVER_LUBRICATION_MARGIN = 0.01
"""Over-lubrication starts where mu is within this share of ``mu_lub`` (1 %, a definition)."""


def saturation_mg_per_m(params: TransportParameters, margin: float = OVER_LUBRICATION_MARGIN) -> float:
    """Lubricant per metre (mg/m) at which the friction law gives ``mu_lub (1 + margin)``.

    From ``mu_lub + (mu_dry - mu_lub) exp(-c v) = mu_lub (1 + margin)``:
    ``v* = ln((mu_dry - mu_lub) / (margin mu_lub)) / c`` (11.1 mg/m with the seed's law).
    """
    return math.log((params.mu_dry - params.mu_lub) / (margin * params.mu_lub)) / params.c_per_mg


def over_lubrication_g(
    rail_mg: FloatArray, params: TransportParameters, dx_m: float, first: int, end: int
) -> float:
    """Grease on ``[first, end)`` of a rail beyond ``v* dx`` per segment (g): waste.

    More than ``v*`` per metre lowers mu by less than 1 % of ``mu_lub`` more: it does not
    lubricate, it waits to be consumed, carried off or lost.
    """
    limit_mg = saturation_mg_per_m(params) * dx_m
    excess = np.maximum(rail_mg[first:end] - limit_mg, 0.0)
    return float(excess.sum()) / 1000.0


def _check_track(track: str, result: PassageResult | None) -> None:
    if result is not None and result.passage.track != track:
        raise ValueError(
            f"passage {result.passage.event_id} ran on track {result.passage.track}, "
            f"not on the track {track} being summarised"
        )
