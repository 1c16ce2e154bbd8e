"""The ensemble's top of rail: every member's own friction-modifier layer (issue 13 item 4).

Each member of ``twin.ensemble.Ensemble`` carries, beside its gauge-face rails, a top of rail
per rail (members x segments, mg), advanced by the same tread kernel as the deterministic
twin's (``twin.tread_kernel``) at its own top-of-rail parameters: log-normal multipliers
``exp(sigma z)`` on the consumption factor, the law's c, mu_dry and mu_fm and a normal shift
of logit(s_wheel) (``TOR_PERTURBED``; spreads ``EnsembleParameters.tor_*``, each an assumption
or cited there). As the gauge face's, the ensemble is one of rail states: every member sees the
deterministic twin's shots and the treads' incoming loads.

Draws: a numpy ``Generator`` seeded with the ensemble's seed and the line's geometry
fingerprint under the purpose ``tor-members`` (``twin.ensemble.line_entropy``), so a replay, a
roll-back, a recovery and ``--as-line`` draw the same members, and the gauge face's draws
(purpose ``members``) are the same bits as without a top of rail. The top-of-rail parameters do
not move with readings (no augmentation here: docs/model.md section 10).

Most lines have no top-of-rail unit: a rail none of whose members can hold product (``wet``
false) costs nothing per passage and its states are left out of pre-states and snapshots.
"""

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.parameters import EnsembleParameters, TopOfRailParameters
from twin.friction import FrictionLaw, friction_mu, tor_law
from twin.kernel import REFERENCE_LENGTH_M
from twin.quantiles import member_quantiles
from twin.tread_kernel import TreadKernelParameters, TreadPassageOutput, transport_tread_into

FloatArray = npt.NDArray[np.float64]
RailKey = tuple[str, str]

TOR_PERTURBED = ("k_consume_mg_per_j", "s_wheel", "c_per_mg", "mu_dry", "mu_fm")
"""The top-of-rail parameters a member perturbs, in the columns of ``TorMembers.normals``."""

TOR_PURPOSE = "tor-members"
"""The purpose of the top of rail's draw (``twin.ensemble.line_entropy``)."""


def tor_spreads(params: EnsembleParameters) -> FloatArray:
    """The prior spread of each ``TOR_PERTURBED`` parameter in its space (log, logit), (-)."""
    return np.array([
        params.tor_k_consume_log_sigma, params.tor_s_wheel_logit_sigma,
        params.tor_c_per_mg_log_sigma, params.tor_mu_dry_log_sigma, params.tor_mu_fm_log_sigma,
    ])


def member_tor(base: TopOfRailParameters, params: EnsembleParameters, z: FloatArray) -> TopOfRailParameters:
    """The top-of-rail parameters of one member with normals ``z`` (``TOR_PERTURBED`` order).

    Multipliers ``exp(sigma z)``; ``s_wheel`` moves in logit space; every value inside the
    schema's range (``TopOfRailParameters``), and mu_fm at most 0.9 mu_dry (the schema's rule
    that a modifier lowers friction).
    """
    sigma = tor_spreads(params)
    k = min(1.0, base.k_consume_mg_per_j * math.exp(sigma[0] * z[0]))
    logit = math.log(base.s_wheel / (1.0 - base.s_wheel)) + sigma[1] * z[1]
    s = min(0.999, max(0.001, 1.0 / (1.0 + math.exp(-logit))))
    c = min(100.0, base.c_per_mg * math.exp(sigma[2] * z[2]))
    mu_dry = min(1.0, base.mu_dry * math.exp(sigma[3] * z[3]))
    mu_fm = max(0.01, min(base.mu_fm * math.exp(sigma[4] * z[4]), 0.9 * mu_dry))
    return base.model_copy(update={
        "k_consume_mg_per_j": k, "s_wheel": s, "c_per_mg": c, "mu_dry": mu_dry, "mu_fm": mu_fm,
    })


@dataclass(frozen=True)
class TorMember:
    """One member's top-of-rail parameters, as the tread kernel and the law take them."""

    params: TopOfRailParameters
    kernel: TreadKernelParameters
    law: FrictionLaw


class TorMembers:
    """The members' top of rail of a line: parameters and states (members x segments, mg)."""

    def __init__(
        self, normals: FloatArray, rails: dict[RailKey, int], base: TopOfRailParameters,
        params: EnsembleParameters, dx_m: float,
    ) -> None:
        """Members of ``normals`` (members x 5) on clean top-of-rail ``rails`` (segments each)."""
        self.normals = np.array(normals, dtype=np.float64).reshape(-1, len(TOR_PERTURBED))
        self.members: list[TorMember] = []
        for z in self.normals:
            p = member_tor(base, params, z)
            self.members.append(TorMember(p, TreadKernelParameters.from_params(p, dx_m), tor_law(p)))
        self.per_m = REFERENCE_LENGTH_M / float(dx_m)  # as the twin's (KernelParameters.per_m)
        self.states: dict[RailKey, FloatArray] = {
            key: np.zeros((self.normals.shape[0], n)) for key, n in rails.items()
        }
        self.wet: set[RailKey] = set()  # rails where some member may hold product
        # each member's adhesion on a clean top of rail: its law at 0 mg (the same bits)
        self._dry = np.array([friction_mu(np.zeros(1), m.law)[0] for m in self.members])

    @property
    def size(self) -> int:
        """How many members."""
        return int(self.normals.shape[0])

    def settle_rows(self, track: str, rails: tuple[str, ...]) -> list[FloatArray]:
        """The member rows of ``track``'s wet top of rail, for ``settle_segments``."""
        return [row for rail in rails if (track, rail) in self.wet
                for row in self.states[(track, rail)]]

    def deposit(self, key: RailKey, added_mg: FloatArray) -> None:
        """A shot's product (mg per segment, track order) lands on every member's top of rail."""
        if added_mg.any():
            self.states[key] += added_mg
            self.wet.add(key)

    def advance(
        self, key: RailKey, q_tor_j: FloatArray, q_sum_j: FloatArray, *, reverse: bool,
        wheel_mg_in: FloatArray,
    ) -> None:
        """One rail's passage over every member's top of rail (its shots already on it).

        The deterministic call's contact and incoming tread loads, checked by it; the kernel
        is called directly (``transport_tread_into``). Nothing to do on a clean rail that no
        wheel brings product to.
        """
        carried = np.asarray(wheel_mg_in, dtype=np.float64)
        if key not in self.wet:
            if not carried.any():
                return
            self.wet.add(key)
        states = self.states[key]
        n_seg = states.shape[1]
        no_doses = np.zeros(0, np.int64)
        no_dose_mg = np.zeros((q_tor_j.shape[0], 0))
        no_edges = np.zeros(0, np.int64)
        out = TreadPassageOutput.empty(carried.copy(), n_seg, 0)  # scratch, not read
        for m, member in enumerate(self.members):
            out.wheel_exit_mg[:] = carried
            travel = np.ascontiguousarray(states[m, ::-1]) if reverse else states[m]
            transport_tread_into(travel, q_tor_j, q_sum_j, no_doses, no_dose_mg, out,
                                 member.kernel, no_edges)
            if reverse:
                states[m] = travel[::-1]

    def mu(self, key: RailKey) -> FloatArray:
        """Every member's adhesion field (members x segments): its law on its own product.

        The law is elementwise, so it is evaluated only on the segments where some member
        holds product; elsewhere each member's dry value (its law at 0 mg, the same bits).
        """
        out = np.repeat(self._dry[:, None], self.states[key].shape[1], axis=1)
        if key in self.wet:
            columns = self._product_columns(key)
            out[:, columns] = self._mu_at(key, columns)
        return out

    def spread(self, key: RailKey, quantiles: tuple[float, ...]) -> FloatArray:
        """``member_quantiles`` of ``mu(key)`` per segment (len(quantiles) x segments).

        Per column, so a column where every member is dry gives the dry values' quantiles:
        computed once and broadcast, the same bits as over the whole rail.
        """
        n = self.states[key].shape[1]
        out = np.repeat(member_quantiles(self._dry[:, None], quantiles), n, axis=1)
        if key in self.wet:
            columns = self._product_columns(key)
            if columns.size:
                out[:, columns] = member_quantiles(self._mu_at(key, columns), quantiles)
        return out

    def _mu_at(self, key: RailKey, columns: npt.NDArray[np.int64]) -> FloatArray:
        """Every member's adhesion mu at ``columns`` of ``key`` (members x columns)."""
        states = self.states[key][:, columns] * self.per_m
        out = np.empty_like(states)
        for m, member in enumerate(self.members):
            out[m] = friction_mu(states[m], member.law)
        return out

    def _product_columns(self, key: RailKey) -> npt.NDArray[np.int64]:
        """Segments of ``key`` where some member holds product (a value other than 0)."""
        return np.flatnonzero(np.any(self.states[key] != 0.0, axis=0))

    def held(self, track: str, rails: tuple[str, ...]) -> dict[str, tuple[int, FloatArray]]:
        """``track``'s members' top of rail where any holds product, for pre-states.

        Per rail ``(first, block)``: a copy of the segments ``first .. first + width`` from the
        first to the last that holds product (members x width); the rest is clean. A unit's
        product lies on some tens of metres: a pre-state keeps those, not the whole track.
        """
        out: dict[str, tuple[int, FloatArray]] = {}
        for rail in rails:
            key = (track, rail)
            if key not in self.wet:
                continue
            columns = self._product_columns(key)
            if columns.size:
                first, end = int(columns[0]), int(columns[-1]) + 1
                out[rail] = (first, self.states[key][:, first:end].copy())
        return out

    def restore(
        self, track: str, rails: tuple[str, ...], held: dict[str, tuple[int, FloatArray]]
    ) -> None:
        """Put ``track``'s members' top of rail back (``held``; a rail not in it: clean).

        A block that does not fit the rail (another member count, a segment range past its
        end) raises ``ValueError``: a state of another line.
        """
        for rail in rails:
            key = (track, rail)
            states = self.states[key]
            found = held.get(rail)
            if key in self.wet:
                states[:] = 0.0
                self.wet.discard(key)
            if found is None:
                continue
            first, block = found
            if (block.ndim != 2 or block.shape[0] != states.shape[0] or first < 0
                    or first + block.shape[1] > states.shape[1]):
                raise ValueError(
                    f"members' top of rail of {track}/{rail}: a block of shape {block.shape} at "
                    f"segment {first} does not fit {states.shape[0]} members x "
                    f"{states.shape[1]} segments"
                )
            states[:, first:first + block.shape[1]] = block
            self.wet.add(key)
