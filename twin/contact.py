"""Contact conditions of the flange contact: ``q_max`` per wheel and segment (SPEC §2).

``q_max[w, i]`` (J) is the frictional energy wheel ``w`` dissipates in its flange contact over
segment ``i`` at mu = 1: flange normal force × creepage × dx. That is frictional power
(force × slip velocity; thesis seed 001 eq. 19-20, ``P = (T_x g_x + T_y g_y + M phi) V``)
times the time ``dx / v`` in the segment, so the speed cancels. Seed 000's eq. (2), printed
``q = F·s/v``, does not match its own words ("product of friction force, slip, and velocity");
its units settle it as above.

The built-in estimator is the quasi-static force balance of SPEC §2, per guiding wheelset:

- uncompensated lateral acceleration ``a_q = v² |kappa| - g h / e`` (m/s²);
- angle of attack ``psi = a |kappa|`` (rad, ``a`` semi-wheelbase);
- lateral force from the car body ``H = m_share a_q`` (N, ``m_share`` car mass / wheelsets);
- guiding force ``Y = max(0, H + mu_t W min(1, psi / psi_sat))`` (N, ``W`` axle load);
- flange contact on the outer rail where ``Y >= Y_min``;
- flange normal force ``N_f = Y / sin(gamma_f)`` (N);
- flange creepage ``s_f = sqrt((dr / r0)² + psi²)`` (-);
- ``q_max = N_f s_f dx`` (J);
- contact area for the wear index: a Hertz estimate from ``N_f`` and the wheel / rail radii
  at the flange contact (``twin.hertz``), or the constant ``contact_area_mm2``
  (``ContactParameters.contact_area_model``).

The speed profile keeps the permitted cant deficiency (``ContactParameters.cant_deficiency_mm``,
``twin.speed``).

With a 12.5 t axle load at 60 km/h in a 300 m curve with 150 mm cant this gives N_f ≈ 38 kN
and q_max ≈ 0.9 kJ per metre (SPEC §2's sanity range), over a Hertz contact area of about
20 mm².
Users with multibody results load them instead: ``twin.contact_file``.
"""

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from schemas.consist import Consist
from schemas.parameters import ContactParameters, TopOfRailParameters, TransportParameters
from twin.geometry import RAILS, TrackGeometry
from twin.hertz import flange_contact_area_mm2
from twin.kernel import ContactRuns, check_contact
from twin.speed import SpeedProfile, speed_profile
from twin.tread import TreadContact, tread_contact
from twin.wear import wear_rate_array
from twin.wheels import GuidingWheelset, guiding_wheelsets

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PackedArray:
    """A float64 array kept as a bit per value that is not +0.0, then those values, in order.

    Exact (every bit of every value, -0.0 and NaN included, comes back), and small for the
    contact's flange forces, which are zero off the outer rail's curves (85-90 % of a
    generated line's columns): a daemon caches a contact per passage type and speed bin, and
    the forces are read only to export a contact file, never by the model (issue 18's memory
    per km of track).
    """

    shape: tuple[int, ...]
    bits: npt.NDArray[np.uint8]
    values: FloatArray

    @classmethod
    def pack(cls, array: npt.ArrayLike) -> "PackedArray":
        """Pack ``array`` (as float64)."""
        dense = np.ascontiguousarray(array, dtype=np.float64)
        kept = dense.view(np.uint64) != 0  # +0.0 is the only all-zero float64
        return cls(dense.shape, np.packbits(kept.ravel()), dense[kept])

    @classmethod
    def on_columns(cls, rows: int, n_columns: int, columns: npt.NDArray[np.int64],
                   values: FloatArray) -> "PackedArray":
        """``pack`` of a ``rows × n_columns`` array that is +0.0 but on ``columns``.

        ``values`` (``rows × len(columns)``) are its values there, ``columns`` increasing: the
        same bits and values as packing the dense array, without making it.
        """
        kept = values.view(np.uint64) != 0
        dense = np.zeros((rows, n_columns), dtype=np.bool_)
        dense[:, columns] = kept
        return cls((rows, n_columns), np.packbits(dense.ravel()), values[kept])

    def unpack(self) -> FloatArray:
        """The array again, a new one on each call."""
        size = int(np.prod(self.shape, dtype=np.int64))
        kept = np.unpackbits(self.bits, count=size).astype(bool)
        dense = np.zeros(size)
        dense[kept] = self.values
        return dense.reshape(self.shape)


@dataclass(frozen=True)
class RailContact:
    """Contact conditions of one rail for one passage type, arrays wheels × segments.

    Columns are in travel order (column 0 is the first segment the train meets). The flange
    normal force and creepage are kept packed (``PackedArray``): ``normal_force_n`` and
    ``creepage`` unpack them on each read.
    """

    q_max_j: FloatArray
    packed_normal_force_n: PackedArray
    packed_creepage: PackedArray
    area_mm2: FloatArray
    runs: ContactRuns
    flange_wheels: tuple[int, ...]  # rows with flange contact somewhere on the rail

    @property
    def normal_force_n(self) -> FloatArray:
        """Flange normal force per wheel and segment (N), unpacked (a new array)."""
        return self.packed_normal_force_n.unpack()

    @property
    def creepage(self) -> FloatArray:
        """Flange creepage per wheel and segment (-), unpacked (a new array)."""
        return self.packed_creepage.unpack()

    @classmethod
    def build(
        cls, q_max_j: FloatArray, normal_force_n: FloatArray | PackedArray,
        creepage: FloatArray | PackedArray, area_mm2: FloatArray,
    ) -> "RailContact":
        """Assemble, deriving the contact runs and the flange-contact wheels.

        The normal force and creepage come dense or already packed (``PackedArray``).
        """
        q = np.ascontiguousarray(q_max_j, dtype=np.float64)
        check_contact(q, area_mm2)
        flange = tuple(int(w) for w in np.flatnonzero(np.any(q > 0.0, axis=1)))

        def packed(values: FloatArray | PackedArray) -> PackedArray:
            return values if isinstance(values, PackedArray) else PackedArray.pack(values)

        return cls(q, packed(normal_force_n), packed(creepage), area_mm2,
                   ContactRuns.from_q_max(q), flange)

    def dry_energy_j(self, params: TransportParameters) -> FloatArray:
        """Frictional energy per segment of a dry passage, summed over wheels (J)."""
        return np.asarray(np.sum(params.mu_dry * self.q_max_j, axis=0), dtype=np.float64)

    def dry_wear_ug(self, params: TransportParameters, dx_m: float) -> FloatArray:
        """Wear per segment of a dry passage, summed over wheels (µg), thesis eq. 22."""
        # where the flange touches only (elsewhere 0): the same elementwise bits as the rate
        # of the whole wheels x segments array, masked (tests/twin/test_offline_speedups.py)
        touch = self.q_max_j > 0.0
        area = self.area_mm2[touch]
        wear = np.zeros(self.q_max_j.shape)
        wear[touch] = wear_rate_array(params.mu_dry * self.q_max_j[touch] / (dx_m * area)) * dx_m * area
        return np.asarray(np.sum(wear, axis=0), dtype=np.float64)


@dataclass(frozen=True)
class PassageContact:
    """Everything about a passage type that does not depend on lubricant."""

    track_id: str
    reverse: bool
    consist_id: str
    speed: SpeedProfile
    wheelsets: tuple[GuidingWheelset, ...]
    rails: dict[str, RailContact]
    tread: dict[str, TreadContact] = field(default_factory=dict)
    """The tread contact of every wheel per rail (``twin.tread``): ``q_tor_j`` at mu = 1.
    Empty for a passage type loaded from a contact file that has none."""

    def travel_index(self, segment: int, n_segments: int) -> int:
        """Column in travel order of track segment ``segment``."""
        return n_segments - 1 - segment if self.reverse else segment


def _runs(mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """``[first, end)`` of every run of True in ``mask`` (the outer rail's curves)."""
    edges = np.flatnonzero(np.diff(np.concatenate(([False], mask, [False])).astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _outer_rail_contact(
    n_segments: int, columns: npt.NDArray[np.int64], q_max: FloatArray, normal: FloatArray,
    creep: FloatArray, area: FloatArray, fill_area_mm2: float,
) -> RailContact:
    """A rail's contact from its values on its outer-curve segments ``columns`` (increasing).

    Elsewhere ``q_max`` is 0 (no flange contact), the normal force and creepage +0.0 and the
    area ``fill_area_mm2`` (it does not count there: ``twin.hertz``); slice copies over the
    runs of ``columns``.
    """
    rows = q_max.shape[0]
    dense_q = np.zeros((rows, n_segments))
    dense_area = np.full((rows, n_segments), fill_area_mm2)
    mask = np.zeros(n_segments, dtype=np.bool_)
    mask[columns] = True
    start = 0
    for first, end in _runs(mask):  # the runs of columns: contiguous in both index spaces
        stop = start + end - first
        dense_q[:, first:end] = q_max[:, start:stop]
        dense_area[:, first:end] = area[:, start:stop]
        start = stop
    return RailContact.build(
        dense_q, PackedArray.on_columns(rows, n_segments, columns, normal),
        PackedArray.on_columns(rows, n_segments, columns, creep), dense_area,
    )


def estimate_contact(
    geometry: TrackGeometry,
    consist: Consist,
    params: ContactParameters,
    *,
    reverse: bool = False,
    speed_scale: float = 1.0,
    top_of_rail: TopOfRailParameters | None = None,
) -> PassageContact:
    """Quasi-static estimate of the flange and tread contact of a passage type (SPEC §2).

    The flange contact of every guiding wheelset (below), and the tread contact of every
    wheelset (``twin.tread``; ``top_of_rail`` its parameters, the defaults when not given).
    """
    profile = speed_profile(geometry, consist, params, reverse=reverse, scale=speed_scale)
    wheelsets = tuple(guiding_wheelsets(consist, reverse=reverse))
    kappa = geometry.curvature_1_m[::-1] if reverse else geometry.curvature_1_m
    # A flange touches only on the outer rail of a curve (kappa > 0: the right rail, SPEC
    # §1), so every flange quantity is computed on the curved segments only, each value by
    # the same elementwise operations as over the whole track (tests/twin/
    # test_contact_curved_only.py holds every array to the dense computation, bit for bit):
    # 15-40 % of a generated line's segments, and no dense masked temporaries.
    curved = np.flatnonzero(kappa != 0.0)
    kappa_curved = kappa[curved]
    abs_kappa = np.abs(kappa_curved)
    cant = (geometry.cant_m[::-1] if reverse else geometry.cant_m)[curved]
    v = profile.speed_m_s[curved]
    a_q = v**2 * abs_kappa - params.gravity_m_s2 * cant / params.contact_spacing_m
    sin_gamma = math.sin(math.radians(params.flange_angle_deg))
    shape = (len(wheelsets), curved.shape[0])
    normal = np.zeros(shape)
    creep = np.zeros(shape)
    area = np.zeros(shape)
    done: dict[tuple[float, float, float], int] = {}  # a wheelset's inputs -> its row
    for row, ws in enumerate(wheelsets):
        same = done.setdefault((ws.semi_wheelbase_m, ws.axle_mass_kg, ws.wheel_radius_m), row)
        if same != row:  # the same inputs give the same bits: a copy (cars of one type)
            normal[row], creep[row], area[row] = normal[same], creep[same], area[same]
            continue
        psi = ws.semi_wheelbase_m * abs_kappa
        axle_load_n = ws.axle_mass_kg * params.gravity_m_s2
        steering = params.tread_friction * axle_load_n * np.minimum(1.0, psi / params.psi_saturation_rad)
        guiding = np.maximum(0.0, ws.axle_mass_kg * a_q + steering)
        contact = (guiding >= params.flange_force_threshold_n) & (abs_kappa > 0.0)
        normal[row] = np.where(contact, guiding / sin_gamma, 0.0)
        creep[row] = np.where(
            contact, np.sqrt((params.flange_radius_increase_m / ws.wheel_radius_m) ** 2 + psi**2), 0.0
        )
        area[row] = flange_contact_area_mm2(normal[row], params, ws.wheel_radius_m)
    q_max = normal * creep * geometry.dx_m
    rails = {}
    for rail in RAILS:
        # kappa > 0 bends left: the right rail is outside and takes the flange (SPEC §1).
        outer = kappa_curved > 0.0 if rail == "right" else kappa_curved < 0.0
        rails[rail] = _outer_rail_contact(
            geometry.n_segments, curved[outer], q_max[:, outer], normal[:, outer],
            creep[:, outer], area[:, outer], params.contact_area_mm2,
        )
    return PassageContact(
        track_id=geometry.track_id,
        reverse=reverse,
        consist_id=consist.id,
        speed=profile,
        wheelsets=wheelsets,
        rails=rails,
        tread=tread_contact(
            geometry, consist, profile, params,
            TopOfRailParameters() if top_of_rail is None else top_of_rail, reverse=reverse,
        ),
    )
