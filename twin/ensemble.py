"""The assimilation ensemble: members of perturbed parameters, each with its own rail state.

Issue 13 item 4. A member is the gauge face's transport (``twin.kernel``) at its own
parameters (``EnsembleParameters``: log-normal multipliers on the consumption factor, the
friction law's c, mu_dry and mu_lub, a normal shift of logit(s_wheel)) over its own copy of
every rail's lubricant. The ensemble is one of *rail states*: every member sees the
deterministic twin's doses, deposits, weather and the wheels' incoming loads (what the
deterministic wheels carry in), so the spread says how uncertain the rails are given the
traffic and grease the twin knows, not how uncertain the fleet's wheels are. Each member
also carries its own top of rail (``twin.tor_members``: the tread kernel at perturbed
top-of-rail parameters, a draw of its own), whose spread of adhesion mu is published beside
the gauge face's (``tor_spread``); ``EnsembleParameters.tor_members`` switches it off.

Parameters are part of each track's state: ``track_normals[track]`` (members x 5) start at
the line's draw and a reading on the track updates them (``twin.assimilation``, state-parameter
augmentation), so a track's roll-back and re-apply, its pre-states and the snapshot carry them
(``TrackState.member_normals``) and a late event gives the bits of in-order arrival. The
estimate a track's members give (``parameter_estimate``) is published, and the deterministic
twin of the track runs at the config's values moved by the members' mean shift
(``corrected_transport``; docs/model.md section 10).

Draws come from a numpy ``Generator`` seeded with the ensemble's seed and the line's
identity, its geometry fingerprint (``twin.model.geometry_hash``: tracks, segments,
lubricators) rather than its id, so a replay, a roll-back, a recovery and a day replayed
under another name (``--as-line``) draw the same members. ``normals`` (members x 5) is what
a snapshot stores; the members' parameters are rebuilt from it and the line's parameters.

The members advance with the same kernel the deterministic rail uses, inside
``TwinModel`` (``advance``, ``deposit``, ``settle``), so the timeline's checkpoints and
roll-backs carry them (``TrackState.members``) and the snapshot holds them exactly.
"""

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from schemas.line import LineConfig
from schemas.parameters import EnsembleParameters, ModelParameters, TransportParameters
from twin.climate import TrackClimate, settle_segments
from twin.contact import RailContact
from twin.friction import FrictionLaw, friction_mu
from twin.kernel import KernelParameters, RailPassageOutput, transport_rail_into
from twin.quantiles import member_quantiles as member_quantiles
from twin.tor_members import TOR_PERTURBED, TOR_PURPOSE, TorMembers

FloatArray = npt.NDArray[np.float64]
RailKey = tuple[str, str]

PERTURBED = ("k_consume_mg_per_j", "s_wheel", "c_per_mg", "mu_dry", "mu_lub")
"""The gauge face's parameters a member perturbs, in the columns of ``Ensemble.normals``."""

QUANTILES = (0.1, 0.5, 0.9)
"""The spread published per segment: p10, p50, p90 of the members' mu (``numpy.quantile``,
its default linear interpolation between order statistics)."""


DAEMON_ENSEMBLE_MEMBERS = 0
"""Members the daemon runs on a line whose config sets none (``--ensemble-members``).

0: assimilation is opt-in. With 16 members the daemon's passage -> mu p99 on this 2-core
machine was 114 ms and its throughput 45 passages/s (0 members: 20.8 ms, 106/s;
``benchmarks/daemon.py``), and the fleet and standby paths are not yet tested with members:
turn it on per line (``parameters.ensemble.members``) or with ``--ensemble-members 16``."""


def with_members(config: LineConfig, members: int | None) -> LineConfig:
    """``config`` running ``members`` ensemble members (the daemon's setting).

    None: the config's own ``parameters.ensemble.members`` where it sets one, else
    ``DAEMON_ENSEMBLE_MEMBERS``.
    """
    ensemble = config.parameters.ensemble
    if members is None:
        if "members" in ensemble.model_fields_set:
            return config
        members = DAEMON_ENSEMBLE_MEMBERS
    if members == ensemble.members:
        return config
    raw = config.model_dump()
    raw["parameters"]["ensemble"]["members"] = members
    return LineConfig.model_validate(raw)


def line_entropy(identity: str, seed: int, purpose: str) -> list[int]:
    """Seed material of a draw: the ensemble seed and a hash of the line's identity and purpose."""
    digest = hashlib.sha256(f"{identity}\0{purpose}".encode()).digest()
    return [int(seed), int.from_bytes(digest[:8], "little")]


def draw_normals(identity: str, params: EnsembleParameters) -> FloatArray:
    """Standard normals (members x 5) of a line's members, one column per ``PERTURBED``.

    ``identity``: the line's geometry fingerprint (``twin.model.geometry_hash``).
    """
    rng = np.random.default_rng(line_entropy(identity, params.seed, "members"))
    return rng.standard_normal((params.members, len(PERTURBED)))


def draw_tor_normals(identity: str, params: EnsembleParameters) -> FloatArray:
    """Standard normals (members x 5) of a line's members' top of rail (``TOR_PERTURBED``).

    A draw of its own (purpose ``tor-members``): the gauge face's (``draw_normals``) are the
    same bits with or without it.
    """
    rng = np.random.default_rng(line_entropy(identity, params.seed, TOR_PURPOSE))
    return rng.standard_normal((params.members, len(TOR_PERTURBED)))


def member_transport(
    base: TransportParameters, params: EnsembleParameters, z: FloatArray
) -> TransportParameters:
    """The transport parameters of one member with normals ``z`` (``PERTURBED`` order).

    Multipliers ``exp(sigma z)``; ``s_wheel`` moves in logit space (stays in 0..1); every
    value is kept inside the parameter's valid range, and mu_lub below 0.9 mu_dry.
    """
    k = min(1.0, base.k_consume_mg_per_j * math.exp(params.k_consume_log_sigma * z[0]))
    logit = math.log(base.s_wheel / (1.0 - base.s_wheel)) + params.s_wheel_logit_sigma * z[1]
    s = min(0.999, max(0.001, 1.0 / (1.0 + math.exp(-logit))))
    c = min(100.0, base.c_per_mg * math.exp(params.c_per_mg_log_sigma * z[2]))
    mu_dry = min(1.0, base.mu_dry * math.exp(params.mu_dry_log_sigma * z[3]))
    mu_lub = base.mu_lub * math.exp(params.mu_lub_log_sigma * z[4])
    mu_lub = max(0.001, min(mu_lub, 0.9 * mu_dry))
    return base.model_copy(update={
        "k_consume_mg_per_j": k, "s_wheel": s, "c_per_mg": c, "mu_dry": mu_dry, "mu_lub": mu_lub,
    })


_TRANSPORT_RANGE = {
    # each perturbed parameter's own range (schemas.parameters.TransportParameters), the
    # bounds ``member_transport`` keeps a member in
    "k_consume_mg_per_j": (1e-9, 1.0), "s_wheel": (0.001, 0.999), "c_per_mg": (1e-9, 100.0),
    "mu_dry": (1e-9, 1.0), "mu_lub": (0.001, 1.0),
}


def _to_space(name: str, value: float) -> float:
    """A parameter in the space its members are normal in: log, or logit for ``s_wheel``."""
    return math.log(value / (1.0 - value)) if name == "s_wheel" else math.log(value)


def _from_space(name: str, x: float) -> float:
    """Inverse of ``_to_space``."""
    return 1.0 / (1.0 + math.exp(-x)) if name == "s_wheel" else math.exp(x)


def spreads(params: EnsembleParameters) -> FloatArray:
    """The prior spread of each ``PERTURBED`` parameter in its space (log or logit), (-)."""
    return np.array([
        params.k_consume_log_sigma, params.s_wheel_logit_sigma, params.c_per_mg_log_sigma,
        params.mu_dry_log_sigma, params.mu_lub_log_sigma,
    ])


def normal_bounds(base: TransportParameters, params: EnsembleParameters) -> tuple[FloatArray, FloatArray]:
    """The least and most normal ``z`` of each ``PERTURBED`` parameter a member may take.

    Within ``parameter_bound_sd`` prior sd of the line's value and inside the parameter's own
    range (``_TRANSPORT_RANGE``); a parameter without spread: 0 (it cannot move).
    """
    bound = params.parameter_bound_sd
    low, high = np.zeros(len(PERTURBED)), np.zeros(len(PERTURBED))
    for j, (name, sigma) in enumerate(zip(PERTURBED, spreads(params), strict=True)):
        if sigma <= 0.0:
            continue
        at = _to_space(name, float(getattr(base, name)))
        lo, hi = _TRANSPORT_RANGE[name]
        low[j] = max(-bound, (_to_space(name, lo) - at) / sigma)
        high[j] = min(bound, (_to_space(name, hi) - at) / sigma)
    return low, high


@dataclass(frozen=True)
class ParameterEstimate:
    """One parameter as a track's members give it: the value at their mean normal, its std.

    ``value = T^-1(T(base) + sigma mean(z))`` (T: log, logit for ``s_wheel``), ``std`` by the
    delta method (``value sigma std(z)``; ``s (1 - s) sigma std(z)``), ``[low, high]`` the
    value at ``mean(z) -/+ 1.96 std(z)`` (calibrate's interval, ``services.tools.calibrate``).
    """

    name: str
    value: float
    std: float
    low: float
    high: float
    prior: float  # the line's configured value

    def to_json(self) -> dict[str, float]:
        """The ``{"value", "std", "low", "high", "prior"}`` of calibrate's document."""
        return {
            "value": self.value, "std": self.std, "low": self.low, "high": self.high,
            "prior": self.prior,
        }


def estimate_parameters(
    base: TransportParameters, params: EnsembleParameters, normals: FloatArray
) -> dict[str, ParameterEstimate]:
    """The estimate of every perturbed parameter (with a spread) from members ``normals``."""
    out: dict[str, ParameterEstimate] = {}
    if normals.shape[0] < 2:
        return out
    mean = normals.mean(axis=0)
    std = normals.std(axis=0, ddof=1)
    for j, (name, sigma) in enumerate(zip(PERTURBED, spreads(params), strict=True)):
        if sigma <= 0.0:
            continue
        prior = float(getattr(base, name))
        at = _to_space(name, prior)
        value = _from_space(name, at + sigma * mean[j])
        slope = value * (1.0 - value) if name == "s_wheel" else value
        width = 1.96 * sigma * std[j]
        out[name] = ParameterEstimate(
            name, value, slope * sigma * float(std[j]),
            _from_space(name, at + sigma * mean[j] - width),
            _from_space(name, at + sigma * mean[j] + width), prior,
        )
    return out


def fuse_tracks(
    base: TransportParameters, params: EnsembleParameters, prior: FloatArray,
    tracks: dict[str, FloatArray],
) -> dict[str, ParameterEstimate]:
    """The line's estimate from its tracks' members (each track's parameters are its own).

    Per parameter in its normal space: the tracks' Gaussian posteriors (mean and sd of their
    members' ``z``) fused as independent evidence over the common prior (the line's draw,
    ``prior``): precision ``1/s0^2 + sum_t max(0, 1/s_t^2 - 1/s0^2)``, mean ``(m0/s0^2 + sum_t
    (m_t/s_t^2 - m0/s0^2)) / precision`` over the tracks that gained precision (the product
    of the posteriors divided by the prior counted once too often). Assumption: the tracks'
    readings are independent given the parameters; a track with no gain adds nothing.
    """
    if prior.shape[0] < 2 or not tracks:
        return {}
    m0, s0 = prior.mean(axis=0), prior.std(axis=0, ddof=1)
    precision = np.where(s0 > 0.0, 1.0 / np.where(s0 > 0.0, s0, 1.0) ** 2, 0.0)
    weighted = m0 * precision
    total_p, total_w = precision.copy(), weighted.copy()
    for z in tracks.values():
        m, s = z.mean(axis=0), z.std(axis=0, ddof=1)
        p = np.where(s > 0.0, 1.0 / np.where(s > 0.0, s, 1.0) ** 2, 0.0)
        gained = p > precision
        total_p += np.where(gained, p - precision, 0.0)
        total_w += np.where(gained, m * p - weighted, 0.0)
    mean = np.divide(total_w, total_p, out=m0.copy(), where=total_p > 0.0)
    sd = np.divide(1.0, np.sqrt(total_p), out=np.zeros_like(m0), where=total_p > 0.0)
    # members of exactly that mean and sd: two rows suffice for estimate_parameters
    return estimate_parameters(base, params, np.stack([mean - sd / math.sqrt(2.0),
                                                       mean + sd / math.sqrt(2.0)]))


def parameters_fragment(estimates: dict[str, ParameterEstimate]) -> dict[str, object]:
    """The estimates as a line config's ``parameters:`` block (calibrate's ``parameters.yaml``)."""
    return {"parameters": {"transport": {n: e.value for n, e in estimates.items()}}}


def spreads_from_calibration(path: Path, params: EnsembleParameters) -> EnsembleParameters:
    """The ensemble's spreads from a calibration (``lubtwin calibrate``'s ``calibration.json``).

    For each perturbed gauge-face parameter the calibration reports (``parameters.<name>``
    or ``parameters.transport.<name>`` with ``value`` and ``std``), the log spread becomes
    ``std / value`` (the first-order log-normal width; for ``s_wheel`` the logit's,
    ``std / (s (1 - s))``). Parameters it does not report keep their spread.
    """
    data = json.loads(Path(path).read_text())
    found = data.get("parameters", {})
    update: dict[str, float] = {}
    for name, field in (
        ("k_consume_mg_per_j", "k_consume_log_sigma"), ("c_per_mg", "c_per_mg_log_sigma"),
        ("mu_dry", "mu_dry_log_sigma"), ("mu_lub", "mu_lub_log_sigma"),
        ("s_wheel", "s_wheel_logit_sigma"),
    ):
        entry = found.get(name, found.get(f"transport.{name}"))
        if not isinstance(entry, dict) or "value" not in entry or "std" not in entry:
            continue
        value, std = float(entry["value"]), float(entry["std"])
        if not (math.isfinite(value) and math.isfinite(std) and value > 0.0 and std >= 0.0):
            continue
        width = std / (value * (1.0 - value)) if name == "s_wheel" else std / value
        update[field] = min(3.0, width)
    return params.model_copy(update=update)


@dataclass(frozen=True)
class Member:
    """One member's parameters, as the kernel and the friction field take them."""

    transport: TransportParameters
    kernel: KernelParameters
    law: FrictionLaw


class Ensemble:
    """The members of a line: their parameters and their rails (members x segments, mg)."""

    def __init__(
        self, identity: str, rails: dict[RailKey, int], model_params: ModelParameters,
        dx_m: float, normals: FloatArray | None = None,
    ) -> None:
        """Members drawn for ``identity`` (or given by ``normals``), clean rails.

        ``rails``: segments per rail. The members' parameters are ``model_params``' gauge
        face perturbed (``member_transport``).
        """
        self.params = model_params.ensemble
        self.identity = identity
        self.normals = (
            draw_normals(identity, self.params) if normals is None
            else np.array(normals, dtype=np.float64).reshape(-1, len(PERTURBED))
        )
        self.model_params = model_params
        self._dx_m = dx_m
        self.members: list[Member] = self._build(self.normals)  # the line's draw (the prior)
        # each track's members' normals and parameters: the line's until a reading moves them
        self.track_normals: dict[str, FloatArray] = {}
        self._track_members: dict[str, list[Member]] = {}
        for track in dict.fromkeys(t for t, _ in rails):
            self.track_normals[track] = self.normals.copy()
            self._track_members[track] = self.members
        self.bounds = normal_bounds(model_params.transport, self.params)
        self._deterministic: dict[str, KernelParameters] = {}  # per moved track (cache)
        self._states: dict[RailKey, FloatArray] = {
            key: np.zeros((self.size, n)) for key, n in rails.items()
        }
        # the members' work waits here until someone reads them (``flush``): a daemon
        # publishes the deterministic field first, then the spread (docs/model.md, section 10)
        self._pending: list[Callable[[], None]] = []
        # each member's top of rail (twin.tor_members), or None where switched off
        self.tor: TorMembers | None = None
        if self.params.tor_members:
            self.tor = TorMembers(
                draw_tor_normals(identity, self.params), rails, model_params.top_of_rail,
                self.params, dx_m,
            )

    def _build(self, normals: FloatArray) -> list[Member]:
        """The members of ``normals`` (one row each)."""
        wet = self.model_params.weather.wet_mu_dry
        out = []
        for z in normals:
            transport = member_transport(self.model_params.transport, self.params, z)
            out.append(Member(
                transport, KernelParameters.from_params(transport, self._dx_m, wet),
                FrictionLaw.from_params(transport),
            ))
        return out

    def members_of(self, track: str) -> list[Member]:
        """The members of ``track`` at their current parameters."""
        return self._track_members[track]

    def set_track_normals(self, track: str, normals: FloatArray) -> None:
        """Give ``track``'s members the parameters of ``normals`` (members x 5).

        The waiting work is done first: it ran at the parameters it was queued under.
        """
        self.flush()
        z = np.array(normals, dtype=np.float64).reshape(self.normals.shape)
        self.track_normals[track] = z
        self._track_members[track] = (
            self.members if np.array_equal(z, self.normals) else self._build(z)
        )
        self._deterministic.pop(track, None)

    def corrected_transport(self, track: str) -> TransportParameters:
        """The deterministic twin's parameters on ``track``: the config's, corrected.

        Each updated parameter (``parameters_updated``) moved by the shift of its members'
        mean normal since the line's draw: ``T^-1(T(config) + sigma (mean z_track - mean
        z_line))`` (T: log, logit for ``s_wheel``), inside the parameter's range. Before any
        update (the line's draw) exactly the config's.
        """
        base = self.model_params.transport
        z = self.track_normals[track]
        if np.array_equal(z, self.normals):
            return base
        shift = z.mean(axis=0) - self.normals.mean(axis=0)
        update: dict[str, float] = {}
        for j, (name, sigma) in enumerate(zip(PERTURBED, spreads(self.params), strict=True)):
            if name not in self.params.parameters_updated or sigma <= 0.0:
                continue
            lo, hi = _TRANSPORT_RANGE[name]
            value = _from_space(name, _to_space(name, float(getattr(base, name))) + sigma * shift[j])
            update[name] = min(hi, max(lo, value))
        if "mu_lub" in update or "mu_dry" in update:  # lubricant lowers friction (the schema's rule)
            mu_dry = update.get("mu_dry", base.mu_dry)
            update["mu_lub"] = min(update.get("mu_lub", base.mu_lub), 0.9 * mu_dry)
        return base.model_copy(update=update)

    def deterministic_kernel(self, track: str, line_kernel: KernelParameters) -> KernelParameters:
        """The kernel of the deterministic twin on ``track`` (``line_kernel`` before any update)."""
        if np.array_equal(self.track_normals[track], self.normals):
            return line_kernel
        found = self._deterministic.get(track)
        if found is None:
            found = KernelParameters.from_params(
                self.corrected_transport(track), self._dx_m, self.model_params.weather.wet_mu_dry
            )
            self._deterministic[track] = found
        return found

    def parameter_estimate(self, track: str) -> dict[str, ParameterEstimate]:
        """What ``track``'s members say of each perturbed parameter (``estimate_parameters``)."""
        return estimate_parameters(self.model_params.transport, self.params, self.track_normals[track])

    def line_estimate(self) -> dict[str, ParameterEstimate]:
        """The line's estimate, its tracks' fused (``fuse_tracks``)."""
        return fuse_tracks(self.model_params.transport, self.params, self.normals, self.track_normals)

    @property
    def rail_mg(self) -> dict[RailKey, FloatArray]:
        """Every rail's members (members x segments, mg), brought up to date first."""
        self.flush()
        return self._states

    def flush(self) -> None:
        """Do the members' waiting work, in the order it came (the same bits as at once)."""
        pending, self._pending = self._pending, []
        for work in pending:
            work()

    @property
    def behind(self) -> int:
        """How many changes of the members wait for ``flush``."""
        return len(self._pending)

    @property
    def size(self) -> int:
        """How many members."""
        return int(self.normals.shape[0])

    # ----- following the deterministic twin -------------------------------------------------
    def settle(self, track: str, rails: tuple[str, ...], climate: TrackClimate, time_ns: int) -> None:
        """Age and wash every member's rails of ``track`` as the twin's (``climate`` before)."""

        def work() -> None:
            rows = [row for rail in rails for row in self._states[(track, rail)]]
            if self.tor is not None:  # the top of rail ages and washes as the twin's (model.py)
                rows += self.tor.settle_rows(track, rails)
            settle_segments(rows, climate, time_ns, self.model_params)

        self._pending.append(work)

    def deposit(self, track: str, rail: str, added_mg: FloatArray) -> None:
        """A deposit (mg per segment, track order) lands on every member's rail."""
        added = added_mg.copy()

        def work() -> None:
            self._states[(track, rail)] += added

        self._pending.append(work)

    def advance(
        self,
        track: str,
        rail: str,
        contact: RailContact,
        *,
        reverse: bool,
        dose_seg: list[int],
        dose_mg: FloatArray,
        wheel_mg_in: FloatArray | None,
        wet: npt.NDArray[np.bool_] | None,
    ) -> None:
        """Run one rail's passage over every member (its deposit already on the rails).

        The inputs are the deterministic call's, already checked by it: the kernel is
        called directly (``transport_rail_into``), each member with its own parameters.
        The work waits for ``flush``, with copies of the inputs.
        """
        doses = np.array(dose_mg, dtype=np.float64)
        loads = None if wheel_mg_in is None else np.array(wheel_mg_in, np.float64)
        rain = None if wet is None else np.array(wet, np.bool_)
        segments = list(dose_seg)
        self._pending.append(lambda: self._advance(
            track, rail, contact, reverse, segments, doses, loads, rain
        ))

    def _advance(
        self, track: str, rail: str, contact: RailContact, reverse: bool, dose_seg: list[int],
        dose_mg: FloatArray, wheel_mg_in: FloatArray | None, wet: npt.NDArray[np.bool_] | None,
    ) -> None:
        states = self._states[(track, rail)]
        q = contact.q_max_j
        n_wheels, n_seg = q.shape
        area = np.ascontiguousarray(contact.area_mm2, np.float64)
        segs = np.asarray(dose_seg, dtype=np.int64).reshape(-1)
        doses = np.ascontiguousarray(dose_mg, dtype=np.float64)
        carried = np.zeros(n_wheels) if wheel_mg_in is None else np.asarray(wheel_mg_in, np.float64)
        no_record = np.full(n_wheels, -1, dtype=np.int64)
        wet_mask = np.zeros(n_seg, np.bool_) if wet is None else np.ascontiguousarray(wet, np.bool_)
        no_edges = np.zeros(0, np.int64)
        out = RailPassageOutput.empty(carried.copy(), n_seg, 0, 0)  # scratch, not read
        for m, member in enumerate(self.members_of(track)):
            out.wheel_exit_mg[:] = carried
            travel = np.ascontiguousarray(states[m, ::-1]) if reverse else states[m]
            transport_rail_into(travel, q, area, contact.runs, segs, doses, no_record, out,
                                member.kernel, wet_mask, no_edges)
            if reverse:
                states[m] = travel[::-1]

    def tor_deposit(self, track: str, rail: str, added_mg: FloatArray) -> None:
        """A top-of-rail shot (mg per segment, track order) lands on every member's top of rail."""
        if self.tor is None or not added_mg.any():
            return
        tor, added = self.tor, added_mg.copy()
        self._pending.append(lambda: tor.deposit((track, rail), added))

    def tor_advance(
        self, track: str, rail: str, q_tor_j: FloatArray, q_sum_j: FloatArray, *, reverse: bool,
        wheel_mg_in: FloatArray,
    ) -> None:
        """One rail's passage over every member's top of rail (``TorMembers.advance``), queued.

        ``q_tor_j``/``q_sum_j``: the passage type's tread contact (cached, not changed);
        ``wheel_mg_in``: the deterministic treads' loads in (copied).
        """
        if self.tor is None:
            return
        tor, loads = self.tor, np.array(wheel_mg_in, dtype=np.float64)
        self._pending.append(lambda: tor.advance(
            (track, rail), q_tor_j, q_sum_j, reverse=reverse, wheel_mg_in=loads
        ))

    @property
    def tor_mg(self) -> dict[RailKey, FloatArray]:
        """Every rail's members' top of rail (members x segments, mg), up to date; {}: off."""
        self.flush()
        return {} if self.tor is None else self.tor.states

    def tor_mu(self, track: str, rail: str) -> FloatArray:
        """Every member's adhesion mu (members x segments): its top-of-rail law on its product."""
        self.flush()
        assert self.tor is not None
        return self.tor.mu((track, rail))

    def tor_spread(self, track: str, rail: str) -> FloatArray | None:
        """p10, p50, p90 of the members' adhesion mu per segment (3 x segments); None: off."""
        if self.tor is None:
            return None
        self.flush()
        return self.tor.spread((track, rail), QUANTILES)

    def track_tor(
        self, track: str, rails: tuple[str, ...]
    ) -> dict[str, tuple[int, FloatArray]] | None:
        """A track's members' top of rail where it holds product (``TorMembers.held``); None: off."""
        self.flush()
        return None if self.tor is None else self.tor.held(track, rails)

    def restore_tor(
        self, track: str, rails: tuple[str, ...], held: dict[str, tuple[int, FloatArray]] | None,
        tor_mg: dict[str, FloatArray],
    ) -> None:
        """Put a track's members' top of rail back; ``held`` None: drawn around ``tor_mg``.

        None is a state without them (format 6 and older, or written with them off): the
        members start around the deterministic top of rail (``draw_tor_around``).
        """
        self.flush()
        if self.tor is None:
            return
        if held is None:
            self.tor.restore(track, rails, {})
            self.draw_tor_around({(track, r): a for r, a in tor_mg.items()})
        else:
            self.tor.restore(track, rails, held)

    def draw_tor_around(self, tor_mg: dict[RailKey, FloatArray]) -> None:
        """Members' top of rail around a deterministic one: ``tor_mg`` times ``exp(sigma z)``.

        As ``draw_around`` (``state_log_sigma``), a draw of its own (purpose ``tor-around``).
        """
        self.flush()
        if self.tor is None:
            return
        rng = np.random.default_rng(line_entropy(self.identity, self.params.seed, "tor-around"))
        z = rng.standard_normal((self.size, len(tor_mg)))
        for j, (key, det) in enumerate(tor_mg.items()):
            states = self.tor.states[key]
            states[:] = det[None, :] * np.exp(self.params.state_log_sigma * z[:, j])[:, None]
            if states.any():
                self.tor.wet.add(key)
            else:
                self.tor.wet.discard(key)

    # ----- reading ----------------------------------------------------------------------------
    def mu(
        self, track: str, rail: str, wet: npt.NDArray[np.bool_] | None = None
    ) -> FloatArray:
        """Every member's published friction field (members x segments): its law on its rail.

        ``wet``: where it rains (``TwinModel.wet``): there each member's wet law, as the
        twin's own field (``TwinModel.mu_field``).
        """
        states = self.rail_mg[(track, rail)]
        if not self.members:
            return np.zeros((0, states.shape[1]))
        per_m = self.members[0].kernel.per_m
        out = np.empty_like(states)
        for m, member in enumerate(self.members_of(track)):
            per_metre = states[m] * per_m
            out[m] = friction_mu(per_metre, member.kernel.friction)
            if wet is not None:
                out[m, wet] = friction_mu(per_metre[wet], member.kernel.friction_wet)
        return out

    def spread(
        self, track: str, rail: str, wet: npt.NDArray[np.bool_] | None = None
    ) -> FloatArray:
        """p10, p50, p90 of the members' mu per segment (3 x segments; ``QUANTILES``)."""
        return member_quantiles(self.mu(track, rail, wet), QUANTILES)

    # ----- state ------------------------------------------------------------------------------
    def track_members(self, track: str, rails: tuple[str, ...]) -> dict[str, FloatArray]:
        """Copies of a track's member rails (for its roll-back pre-states)."""
        return {rail: self.rail_mg[(track, rail)].copy() for rail in rails}

    def restore_track(
        self, track: str, members: dict[str, FloatArray], normals: FloatArray | None = None
    ) -> None:
        """Put a track's member rails and parameters back (``normals`` None: the line's).

        None is a pre-state of format 5, before parameters were updated: the line's draw.
        """
        states = self.rail_mg  # the waiting work first: it may be another track's
        for rail, array in members.items():
            states[(track, rail)][:] = array
        self.restore_normals(track, normals)

    def restore_normals(self, track: str, normals: FloatArray | None) -> None:
        """Put a track's members' parameters back (None, or another shape: the line's draw)."""
        if normals is None or normals.shape != self.normals.shape:
            normals = self.normals
        self.set_track_normals(track, normals)

    def draw_around(self, rail_mg: dict[RailKey, FloatArray]) -> None:
        """Members around a deterministic state: each rail times ``exp(sigma z)`` per member.

        For a state that had no ensemble (an older snapshot, or one written with the
        ensemble off); ``state_log_sigma`` is the spread, the draw seeded like the members'.
        """
        rng = np.random.default_rng(line_entropy(self.identity, self.params.seed, "around"))
        z = rng.standard_normal((self.size, len(rail_mg)))
        states = self.rail_mg
        for j, (key, det) in enumerate(rail_mg.items()):
            states[key][:] = det[None, :] * np.exp(self.params.state_log_sigma * z[:, j])[:, None]
