"""The contact estimator as it was before it computed on curved segments only (frozen).

``twin.contact.estimate_contact`` computes the flange quantities on the curved segments and
packs the normal force and creepage from them, never making the dense masked arrays, and
``twin.tread.tread_contact`` computes a wheelset's treads in one compiled pass. These are
the whole-array NumPy versions they replaced, kept as the reference their every array is
held to, bit for bit (``tests/twin/test_contact_curved_only.py``).
"""

import math

import numpy as np
import numpy.typing as npt

from schemas.consist import Consist
from schemas.parameters import ContactParameters, TopOfRailParameters
from twin.contact import PassageContact, RailContact
from twin.geometry import RAILS, TrackGeometry
from twin.hertz import flange_contact_area_mm2, tread_contact_area_mm2
from twin.speed import SpeedProfile, speed_profile
from twin.tread import TreadContact, tread_wheelsets
from twin.wheels import guiding_wheelsets

FloatArray = npt.NDArray[np.float64]


def _runs(mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """``[first, end)`` of every run of True in ``mask`` (the outer rail's curves)."""
    edges = np.flatnonzero(np.diff(np.concatenate(([False], mask, [False])).astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _on_runs(values: FloatArray, runs: list[tuple[int, int]], fill: float) -> FloatArray:
    """``np.where(mask[np.newaxis, :], values, fill)`` for the mask's ``runs``.

    Slice copies instead of a broadcast choice over every element: the same bits.
    """
    out = np.full(values.shape, fill)
    for first, end in runs:
        out[:, first:end] = values[:, first:end]
    return out


def frozen_estimate_contact(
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
    cant = geometry.cant_m[::-1] if reverse else geometry.cant_m
    abs_kappa = np.abs(kappa)
    v = profile.speed_m_s
    a_q = v**2 * abs_kappa - params.gravity_m_s2 * cant / params.contact_spacing_m
    sin_gamma = math.sin(math.radians(params.flange_angle_deg))
    shape = (len(wheelsets), geometry.n_segments)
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
        outer = kappa > 0.0 if rail == "right" else kappa < 0.0
        runs = _runs(outer)
        rails[rail] = RailContact.build(
            _on_runs(q_max, runs, 0.0), _on_runs(normal, runs, 0.0), _on_runs(creep, runs, 0.0),
            _on_runs(area, runs, params.contact_area_mm2),
        )
    return PassageContact(
        track_id=geometry.track_id,
        reverse=reverse,
        consist_id=consist.id,
        speed=profile,
        wheelsets=wheelsets,
        rails=rails,
        tread=frozen_tread_contact(
            geometry, consist, profile, params,
            TopOfRailParameters() if top_of_rail is None else top_of_rail, reverse=reverse,
        ),
    )


def frozen_tread_contact(
    geometry: TrackGeometry,
    consist: Consist,
    speed: SpeedProfile,
    contact: ContactParameters,
    params: TopOfRailParameters,
    *,
    reverse: bool = False,
) -> dict[str, TreadContact]:
    """The tread contact of both rails (module docstring), keyed by rail."""
    wheelsets = tread_wheelsets(consist, reverse=reverse)
    kappa = geometry.curvature_1_m[::-1] if reverse else geometry.curvature_1_m
    abs_kappa = np.abs(kappa)
    v = np.asarray(speed.speed_m_s, dtype=np.float64)
    dx = geometry.dx_m
    accel = v * np.gradient(v, dx) if v.shape[0] > 1 else np.zeros_like(v)  # a = v dv/ds
    b = 0.5 * contact.contact_spacing_m
    shape = (len(wheelsets), geometry.n_segments)
    q = {rail: np.zeros(shape) for rail in RAILS}
    load = np.zeros(len(wheelsets))
    area = np.zeros(len(wheelsets))
    done: dict[tuple[float, float, float, bool], int] = {}  # a wheelset's inputs -> its row
    for row, ws in enumerate(wheelsets):
        same = done.setdefault((ws.axle_mass_kg, ws.wheel_radius_m, ws.semi_wheelbase_m,
                                ws.leading), row)
        if same != row:  # the same inputs give the same bits: a copy (cars of one type)
            load[row], area[row] = load[same], area[same]
            for rail in RAILS:
                q[rail][row] = q[rail][same]
            continue
        load[row] = 0.5 * ws.axle_mass_kg * contact.gravity_m_s2
        area[row] = float(tread_contact_area_mm2(load[row], contact, ws.wheel_radius_m))
        xi_c = np.maximum(
            0.0, b * abs_kappa - params.rolling_radius_difference_m / (2.0 * ws.wheel_radius_m)
        )
        xi_t = 0.5 * ws.axle_mass_kg * accel / params.longitudinal_creep_coefficient_n
        xi_y = ws.semi_wheelbase_m * abs_kappa if ws.leading else np.zeros_like(abs_kappa)
        for rail in RAILS:
            # kappa > 0 bends left: the right rail is outside (SPEC §1)
            outer = kappa > 0.0 if rail == "right" else kappa < 0.0
            xi_x = np.where(outer, xi_c, -xi_c) + xi_t
            q[rail][row] = load[row] * np.sqrt(xi_x**2 + xi_y**2) * dx
    return {rail: TreadContact.build(q[rail], load, area) for rail in RAILS}

