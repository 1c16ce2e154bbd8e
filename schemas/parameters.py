"""The one parameter set of the physics (SPEC §1 and §2).

Runtime settings (endpoints, paths, ports) live elsewhere, in pydantic-settings.
"""

from typing import Literal, Self

from pydantic import Field, model_validator

from schemas.common import ConfigModel


class TransportParameters(ConfigModel):
    """Lubricant transport and friction law of seed 000 (SPEC §1).

    Friction law, seed 000 eq. (1) with the labels corrected as SPEC §1 explains:
    ``mu = mu_lub + (mu_dry - mu_lub) * exp(-c_per_mg * V)``, V the contact lubricant per
    metre (mg/m: the wheel's load plus the rail's per metre; the seed's mg in its 1 m segments,
    docs/transport.md).
    The seed prints A = 0.45, B = 0.5, C = 0.127, which would make mu range 0.5..0.45; its
    results (mu from 0.45 dry to 0.13 lubricated) only fit A = 0.127, B = 0.45, C = 0.5.
    """

    k_consume_mg_per_j: float = Field(
        0.003, ge=0.0, le=1.0,
        description="Lubricant removed per joule of frictional energy (mg/J); seed 000, MTM tests.",
    )
    s_wheel: float = Field(
        0.75, gt=0.0, lt=1.0,
        description="Share of the contact lubricant left on the wheel after 1 m of rolling (-); "
        "seed 000 (its 1 m segments); over a segment of dx metres the kernel applies it dx/1 m "
        "times (docs/transport.md).",
    )
    mu_dry: float = Field(
        0.45, gt=0.0, le=1.0, description="Friction coefficient of a dry flange contact (-).",
    )
    mu_lub: float = Field(
        0.127, ge=0.001, le=1.0,
        description="Friction coefficient of a fully lubricated flange contact (-).",
    )
    c_per_mg: float = Field(
        0.5, gt=0.0, le=100.0,
        description="Decay constant of the friction law on lubricant per metre (m/mg; 1/mg in "
        "the seed's 1 m segments); seed 000 eq. (1), corrected.",
    )

    off_contact_loss_per_m: float = Field(
        0.0, ge=0.0, le=0.1,
        description="Share of a wheel's lubricant lost per metre rolled out of flange contact "
        "(1/m; fling-off, migration to the tread): the wheel keeps exp(-rate dx) over a segment. "
        "0: off (the seed's model). Assumption, no measured figure: 0.002 1/m (half gone after "
        "about 350 m) fits the carry distances of metres to a few hundred metres reported for "
        "gauge-face grease (docs/model.md, Losses and weather).",
    )
    rail_ageing_time_constant_h: float | None = Field(
        None, gt=0.0, le=100_000.0,
        description="Time constant of the ageing of lubricant on the rail (h): between events "
        "a rail keeps exp(-dt / tau) of its lubricant. null: no ageing (the seed's model). "
        "Assumption, no measured figure: 24 h (docs/model.md, Losses and weather).",
    )

    @model_validator(mode="after")
    def _lubricated_below_dry(self) -> Self:
        if not self.mu_lub < self.mu_dry:
            raise ValueError(
                f"mu_lub ({self.mu_lub}) must be below mu_dry ({self.mu_dry}): "
                "lubricant lowers friction"
            )
        return self

    @property
    def mu_mid(self) -> float:
        """Midpoint of mu_lub and mu_dry: below it a segment counts as lubricated (SPEC §1)."""
        return 0.5 * (self.mu_lub + self.mu_dry)


class ContactParameters(ConfigModel):
    """Quasi-static flange-contact estimator of SPEC §2 (defaults from its table)."""

    gravity_m_s2: float = Field(9.81, gt=0.0, description="Gravitational acceleration (m/s²).")
    contact_spacing_m: float = Field(
        1.5, gt=0.5, le=2.5,
        description="Lateral distance between the contact points of a wheelset (m); "
        "≈ 1.5 m for 1435 mm gauge.",
    )
    tread_friction: float = Field(
        0.3, ge=0.0, le=1.0, description="Tread friction coefficient mu_t of the steering term (-).",
    )
    psi_saturation_rad: float = Field(
        0.003, gt=0.0, le=0.1,
        description="Angle of attack at which the tread creep force saturates (rad).",
    )
    flange_force_threshold_n: float = Field(
        5000.0, ge=0.0, le=200_000.0,
        description="Guiding force Y above which a wheel is in flange contact (N).",
    )
    flange_angle_deg: float = Field(
        70.0, gt=30.0, lt=90.0, description="Flange contact angle gamma_f (degrees).",
    )
    flange_radius_increase_m: float = Field(
        0.010, ge=0.0, le=0.05,
        description="Rolling-radius increase at the flange contact point dr (m).",
    )
    contact_area_mm2: float = Field(
        50.0, gt=0.0, le=1000.0,
        description="Flange contact area A for the wear index (mm²) with contact_area_model "
        "'constant', and where a wheel has no flange contact (there it does not count).",
    )
    contact_area_model: Literal["hertz", "constant"] = Field(
        "hertz",
        description="How the wear index' contact area is found: 'hertz' (elliptic Hertz "
        "contact from the flange normal force and the radii below, twin/hertz.py) or "
        "'constant' (contact_area_mm2 everywhere, the model before issue 11).",
    )
    rail_gauge_corner_radius_m: float = Field(
        0.013, ge=0.002, le=0.5,
        description="Transverse radius of the rail head's gauge corner at the flange contact "
        "(m); 13 mm, the gauge-corner radius of the 60E1 (UIC 60) profile, EN 13674-1.",
    )
    wheel_flange_profile_curvature_1_m: float = Field(
        0.0, ge=-60.0, le=200.0,
        description="Transverse curvature of the wheel profile at the flange contact (1/m; "
        "> 0 convex, < 0 concave). 0: the flank of the flange is straight in section "
        "(assumption for the S1002 / metro flank near a 70° contact angle).",
    )
    young_modulus_pa: float = Field(
        210e9, ge=50e9, le=400e9,
        description="Young's modulus of wheel and rail steel (Pa); 210 GPa.",
    )
    poisson_ratio: float = Field(
        0.3, ge=0.0, lt=0.5, description="Poisson's ratio of wheel and rail steel (-); 0.3.",
    )
    cant_deficiency_mm: float | None = Field(
        130.0, gt=0.0, le=300.0,
        description="Permitted cant deficiency (mm): the speed profile keeps "
        "v <= sqrt((cant + cant_deficiency) g R / contact_spacing) in curves. 130 mm: EN 13803 "
        "recommended limit for plain line (see docs/model.md). null: no curve-speed limit "
        "(the seed-000 scenario as written).",
    )

    @model_validator(mode="after")
    def _transverse_curvature_positive(self) -> Self:
        if not 1.0 / self.rail_gauge_corner_radius_m + self.wheel_flange_profile_curvature_1_m > 0.0:
            raise ValueError(
                f"wheel_flange_profile_curvature_1_m ({self.wheel_flange_profile_curvature_1_m} "
                f"1/m) must be above -1 / rail_gauge_corner_radius_m "
                f"({-1.0 / self.rail_gauge_corner_radius_m:.1f} 1/m): a concave flange root "
                "tighter than the gauge corner has no Hertz contact"
            )
        return self


class DragParameters(ConfigModel):
    """Aerodynamic drag of the energy decomposition (thesis eq. 16; SPEC §4)."""

    air_density_kg_m3: float = Field(1.09, gt=0.0, le=2.0, description="Air density rho (kg/m³).")
    drag_coefficient: float = Field(0.81, gt=0.0, le=5.0, description="Drag coefficient C_D (-).")
    thesis_form: bool = Field(
        False,
        description="Use the thesis' eq. 16 without the factor 1/2 (to reproduce its numbers).",
    )


class WeatherParameters(ConfigModel):
    """What weather events do to the rail (docs/model.md, Losses and weather)."""

    rain_washoff_per_mm: float = Field(
        0.0, ge=0.0, le=10.0,
        description="Share of the rail's lubricant washed off per mm of rain (1/mm): over a "
        "gap of dt at rain intensity r the rail keeps exp(-rate r dt). 0: rain washes nothing "
        "off. Assumption, no measured figure: 0.1 1/mm (10 mm of rain takes 63 %).",
    )
    wet_mu_dry: float | None = Field(
        None, gt=0.0, le=1.0,
        description="Friction coefficient of an unlubricated flange contact while it rains "
        "(-), in place of mu_dry. null: rain leaves mu_dry. 0.3: wet rail, British Rail rig "
        "data (a top-of-rail figure, used for the flange as an assumption; docs/model.md).",
    )


class WheelParameters(ConfigModel):
    """The fleet's wheels as state: lubricant a train carries between passages (docs/model.md).

    A train's wheels keep what they leave a track with and bring it into the train's next
    passage (same ``train_id``); off the line it decays exponentially,
    ``m(t) = m(t_exit) exp(-(t_entry - t_exit) / tau)``.
    """

    memory: bool = Field(
        True,
        description="Wheels keep their lubricant between a train's passages (by train id). "
        "false: every passage starts with clean wheels and what the wheels carry off a track "
        "leaves the line (the seed-000 scenario, and the model before issue 11).",
    )
    off_line_time_constant_h: float = Field(
        12.0, gt=0.0, le=10_000.0,
        description="Time constant tau (h) of the exponential loss of wheel lubricant "
        "between a train's passages (thrown off, wiped at switches and on tread contact, "
        "dried out). 12 h is an assumption (no measured value found): a metro train back "
        "within its ~1 h round trip keeps ~92 %, one parked overnight (~6 h) ~60 %.",
    )


class TopOfRailParameters(ConfigModel):
    """The top of rail: a friction-modifier layer in the tread contact (docs/model.md, Top of rail).

    Friction law, the flange law's form with the modifier's target in place of ``mu_lub``:
    ``mu = mu_fm + (mu_dry - mu_fm) * exp(-c_per_mg * V)``, V the top of rail's product per
    metre (mg/m: the wheel's load per 1 m of contact plus the rail's per metre). A friction
    modifier holds mu near its target ``mu_fm`` and never drives it lower (seed 001 §6.1).
    """

    mu_fm: float = Field(
        0.35, ge=0.01, le=1.0,
        description="Friction coefficient of a top of rail saturated with friction modifier "
        "(-); 0.35: seed 001 §6.1, the tribometer on Medellín curve 4 with HLK (close to the "
        "optimum 0.35 it cites).",
    )
    mu_dry: float = Field(
        0.53, gt=0.0, le=1.0,
        description="Friction coefficient of a dry top of rail (-); 0.53 = 0.35 / (1 - 0.339): "
        "seed 001 §6.1, HLK about 33.9 % below dry on curve 4.",
    )
    c_per_mg: float = Field(
        0.5, gt=0.0, le=100.0,
        description="Decay constant of the top-of-rail law on product per metre (m/mg). "
        "Assumption: the flange law's 0.5 (seed 000); calibrated on the demo day (issue 12).",
    )
    k_consume_mg_per_j: float = Field(
        0.003, ge=0.0, le=1.0,
        description="Friction modifier removed per joule of tread frictional energy (mg/J). "
        "Assumption: seed 000's grease figure (MTM tests); calibrated on the demo day.",
    )
    s_wheel: float = Field(
        0.75, gt=0.0, lt=1.0,
        description="Share of the tread contact's product left on the wheel after 1 m of "
        "rolling (-). Assumption: seed 000's flange split 0.75; over dx metres applied dx/1 m "
        "times (docs/transport.md).",
    )
    rolling_radius_difference_m: float = Field(
        0.002, ge=0.0, le=0.05,
        description="Rolling-radius difference between a wheelset's two treads in a curve (m): "
        "it takes up part of the longitudinal creep b kappa. Assumption: 2 lambda y with "
        "conicity lambda 0.15 and a lateral shift y of about 7 mm (flangeway clearance).",
    )
    longitudinal_creep_coefficient_n: float = Field(
        1.0e7, gt=1.0e5, le=1.0e9,
        description="Linear (Kalker) longitudinal creep coefficient f11 of the tread contact "
        "(N): traction or braking force T gives the creep T / f11. 1e7 N: f11 = G c^2 C11 with "
        "G = 80 GPa, c^2 = 6 mm x 5 mm, C11 = 4.5 (Kalker's tables; an assumed contact size).",
    )

    @model_validator(mode="after")
    def _modifier_below_dry(self) -> Self:
        if not self.mu_fm < self.mu_dry:
            raise ValueError(
                f"mu_fm ({self.mu_fm}) must be below mu_dry ({self.mu_dry}): a friction "
                "modifier lowers a dry top of rail's friction to its target"
            )
        return self


PerturbedName = Literal["k_consume_mg_per_j", "s_wheel", "c_per_mg", "mu_dry", "mu_lub"]
"""A gauge-face parameter the ensemble perturbs (``twin.ensemble.PERTURBED``)."""

MAX_ENSEMBLE_MEMBERS = 64
"""Most ensemble members a line may run (each is a full copy of the gauge-face rail state,
advanced by the kernel at every passage: the cost grows linearly, ``benchmarks/daemon.py``)."""


class EnsembleParameters(ConfigModel):
    """The assimilation ensemble (issue 13 item 4; ``twin.ensemble``, ``twin.enkf``).

    Each member runs the gauge face's transport with its own parameters: log-normal
    multipliers ``exp(sigma z)`` (``z`` standard normal) on ``k_consume_mg_per_j``,
    ``c_per_mg``, ``mu_dry`` and ``mu_lub``, and a normal shift of ``logit(s_wheel)`` (a
    multiplier could push the share past 1). Every spread is an assumption (no field figure
    yet), meant to be replaced by a calibration's standard deviations
    (``twin.ensemble.spreads_from_calibration``). Members are drawn from a numpy Generator
    seeded with ``seed`` and the line's geometry fingerprint, so a replay (also under another
    line name) or a recovery draws the same ones.
    """

    members: int = Field(
        0, ge=0, le=MAX_ENSEMBLE_MEMBERS,
        description="Ensemble members (0: no ensemble, no assimilation; the daemon runs 16 "
        "unless told, --ensemble-members).",
    )
    seed: int = Field(
        20_261_224, ge=0, lt=2**63,
        description="Seed of the members' draws, with the line's geometry fingerprint (-).",
    )
    k_consume_log_sigma: float = Field(
        0.5, ge=0.0, le=3.0,
        description="Log-normal spread of the consumption factor (-): seed 000 calls the MTM "
        "figure to be evaluated in track; assumption: a factor e^0.5 = 1.65 either way (1 sd).",
    )
    s_wheel_logit_sigma: float = Field(
        0.3, ge=0.0, le=3.0,
        description="Spread of logit(s_wheel) (-); the seed's 75/25 split is an assumption: "
        "1 sd moves 0.75 to 0.69..0.80.",
    )
    c_per_mg_log_sigma: float = Field(
        0.3, ge=0.0, le=3.0, description="Log-normal spread of the friction law's c (-); assumption.",
    )
    mu_dry_log_sigma: float = Field(
        0.05, ge=0.0, le=1.0,
        description="Log-normal spread of mu_dry (-); assumption (the seed's 0.45 is one test).",
    )
    mu_lub_log_sigma: float = Field(
        0.1, ge=0.0, le=1.0,
        description="Log-normal spread of mu_lub (-); assumption. A member whose mu_lub would "
        "reach its mu_dry is clipped to 0.9 mu_dry.",
    )
    state_log_sigma: float = Field(
        0.3, ge=0.0, le=3.0,
        description="Log-normal spread (per member and rail) of the members drawn around the "
        "deterministic state when a snapshot without an ensemble is opened (-); assumption.",
    )
    localisation_radius_m: float = Field(
        200.0, gt=0.0, le=100_000.0,
        description="Gaspari-Cohn localisation half-width c along the chainage (m): a reading "
        "moves nothing beyond 2c (Gaspari & Cohn 1999, QJRMS 125:723, eq. 4.10); assumption "
        "(a curve's length).",
    )
    parameter_gain: float = Field(
        0.2, ge=0.0, le=1.0,
        description="Damping of the members' parameter update by a reading (-): the parameters "
        "move by this share of the full Kalman step of the augmented state (Evensen 2009, IEEE "
        "Control Syst. 29(3):83); 0: parameters are never updated. Assumption: 0.2, so one reading "
        "moves them slowly and many readings are needed (twin.enkf.update_parameters).",
    )
    parameters_updated: list[PerturbedName] = Field(
        default_factory=lambda: list[PerturbedName](["k_consume_mg_per_j", "s_wheel"]), max_length=5,
        description="The perturbed parameters a reading updates (the others keep their draws). "
        "Default: the consumption factor and the split, the two issue 13 calls the least known; "
        "the friction law's c, mu_dry and mu_lub trade with the consumption along a valley a "
        "friction reading cannot resolve (docs/model.md section 9) and stay as drawn.",
    )
    parameter_relaxation: float = Field(
        0.5, ge=0.0, le=1.0,
        description="Relaxation of the parameters' spread to its value before the update (-; "
        "RTPS, Whitaker & Hamill 2012, MWR 140:3078, eq. 3: 0 none, 1 the spread never "
        "shrinks). Assumption.",
    )
    parameter_spread_floor: float = Field(
        0.2, ge=0.0, le=1.0,
        description="Least spread of a parameter's members as a share of its prior spread (-), "
        "so the spread never collapses and the parameters can follow a change. Assumption.",
    )
    parameter_bound_sd: float = Field(
        4.0, gt=0.0, le=10.0,
        description="How far a member's parameter may move from the line's value, in prior "
        "standard deviations (-); inside the parameter's own range too. Assumption.",
    )
    tor_members: bool = Field(
        True,
        description="Whether each member carries its own top of rail (twin.tor_members): the "
        "tread kernel at perturbed top-of-rail parameters, corrected by top-of-rail readings, "
        "its spread of adhesion mu published. It costs nothing on a line whose top of rail "
        "holds no product (benchmarks/daemon.py, docs/model.md section 10).",
    )
    tor_k_consume_log_sigma: float = Field(
        0.5, ge=0.0, le=3.0,
        description="Log-normal spread of the top of rail's consumption factor (-). Assumption: "
        "its 0.003 mg/J is itself seed 000's grease figure, as unknown as the flange's (0.5).",
    )
    tor_s_wheel_logit_sigma: float = Field(
        0.3, ge=0.0, le=3.0,
        description="Spread of logit of the tread's split s_wheel (-). Assumption: the flange's "
        "75/25 split taken over, with the flange's spread.",
    )
    tor_c_per_mg_log_sigma: float = Field(
        0.3, ge=0.0, le=3.0,
        description="Log-normal spread of the top-of-rail law's c (-). Assumption: the flange "
        "law's c taken over (TopOfRailParameters.c_per_mg), with the flange's spread.",
    )
    tor_mu_dry_log_sigma: float = Field(
        0.05, ge=0.0, le=1.0,
        description="Log-normal spread of the dry top of rail's mu (-). Assumption: 0.53 "
        "derives from one tribometer figure (seed 001 section 6.1); 5 %, as the flange's.",
    )
    tor_mu_fm_log_sigma: float = Field(
        0.1, ge=0.0, le=1.0,
        description="Log-normal spread of the friction modifier's mu_fm (-). Assumption: 0.35 "
        "is one tribometer reading on one curve (seed 001 section 6.1); 10 %, as mu_lub's. A "
        "member's mu_fm is kept at most 0.9 of its mu_dry.",
    )


class ModelParameters(ConfigModel):
    """Every physics parameter of the twin, in one typed place."""

    transport: TransportParameters = TransportParameters()
    contact: ContactParameters = ContactParameters()
    drag: DragParameters = DragParameters()
    wheels: WheelParameters = WheelParameters()
    weather: WeatherParameters = WeatherParameters()
    top_of_rail: TopOfRailParameters = TopOfRailParameters()
    ensemble: EnsembleParameters = EnsembleParameters()

    @model_validator(mode="after")
    def _wet_above_lubricated(self) -> Self:
        wet = self.weather.wet_mu_dry
        if wet is not None and not self.transport.mu_lub < wet:
            raise ValueError(
                f"weather.wet_mu_dry ({wet}) must be above transport.mu_lub "
                f"({self.transport.mu_lub}): a wet unlubricated contact is not lubricated"
            )
        return self
