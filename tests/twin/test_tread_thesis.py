"""The thesis' energy decomposition (seed 001 eq. 13-17, Table 4) from its inputs, and beside
the twin's curve-4 friction power for dry, HLK and post-HLK top of rail (issue 12 item 4,
issue 13 item 1; docs/model.md §4 "Table 4 from its inputs" and §7).

The thesis measures on-board power over its run and attributes ``P_rest`` (eq. 17) to the
wheel/rail contact; the twin computes the contact's frictional power on curve 4 of the demo
line (Medellín line B's curve 4: R = 300 m, 150 mm cant, 60 km/h) from the contact estimator,
flange (dry: the unit is a top-of-rail unit) plus tread, at the tribometer's mu values.
"""

import numpy as np
import pytest

from schemas.loading import load_line
from schemas.parameters import DragParameters, TopOfRailParameters
from twin.contact import estimate_contact
from twin.energy import PowerDecomposition, decompose_power, drag_power_w
from twin.geometry import build_track_geometry

TABLE_4_KW = {  # seed 001 Table 4: P_tot, P_kin, P_pot, P_drag (kW)
    "dry": (812.57, 606.17, 60.76, 27.99),
    "post_hlk": (799.99, 584.64, 81.04, 27.66),
    "hlk": (793.51, 585.66, 82.00, 26.17),
}
MU_HLK = 0.35  # seed 001 §6.1, "close to ... 0.35"
TOR_MU = {"dry": MU_HLK / (1.0 - 0.339), "post_hlk": MU_HLK * 1.159, "hlk": MU_HLK}


def thesis_rest_kw() -> dict[str, float]:
    terms = np.array(list(TABLE_4_KW.values())) * 1e3
    rest = PowerDecomposition(terms[:, 0], terms[:, 1], terms[:, 2], terms[:, 3]).rest_w / 1e3
    return dict(zip(TABLE_4_KW, rest.tolist(), strict=True))


# The decomposition's inputs where the thesis gives them (seed 001 §5.3-§5.4):
THESIS_MASS_KG = (49.9 + 44.0 + 49.0) * 1000.0
"""§5.4.1: coaches A, R, B (t). Tare: the passenger load of the runs is not given."""
THESIS_FRONTAL_AREA_M2 = 3.2 * 3.8
"""§5.4.1 gives the car body's width × length × height, 3.2 × 22.8 × 3.8 m, and no A_f:
derived as width × height (assumption)."""
THESIS_CATENARY_V = 1500.0
"""§5.4.1: "the catenary electric tension is 1500V CC" (nominal)."""
THESIS_SECTION_GRADIENT = 13.48 / 765.4
"""§5.4.2: the modelled section, San Javier - Santa Lucía, 765.4 m long, 13.48 m between ends."""
THESIS_DRAG = DragParameters(thesis_form=True)
"""§5.3 legend: rho 1.09 kg/m³, C_D 0.81; eq. 16 as printed (no 1/2)."""
THESIS_MAX_SPEED_M_S = 80.0 / 3.6  # §5.4.1
GRAVITY = 9.81


def backed_out_inputs(drag: DragParameters = THESIS_DRAG) -> dict[str, dict[str, float]]:
    """Per run, the inputs the thesis does not give, backed out of Table 4's printed terms.

    - current (A): ``P_tot / V_cat`` (the recorder's current is only shown in Figures 55-58);
    - speed (m/s): the cube-mean speed ``<v³>^(1/3)`` from ``P_drag = k rho A_f C_D <v³>``
      (k = 1 as printed, 1/2 standard), the speed profile being only in Figures 55-58;
    - acceleration (m/s²): ``P_kin / (m v)``, at that speed;
    - gradient (-): ``P_pot / (m g v)``, at that speed (the section's 13.48 / 765.4 does not fit,
      ``test_table_4_potential_term_does_not_fit_the_modelled_section``).
    """
    k = (1.0 if drag.thesis_form else 0.5) * drag.air_density_kg_m3 * drag.drag_coefficient
    out = {}
    for run, (total, kinetic, potential, drag_kw) in TABLE_4_KW.items():
        speed = (drag_kw * 1e3 / (k * THESIS_FRONTAL_AREA_M2)) ** (1.0 / 3.0)
        out[run] = {
            "current_a": total * 1e3 / THESIS_CATENARY_V,
            "speed_m_s": speed,
            "acceleration_m_s2": kinetic * 1e3 / (THESIS_MASS_KG * speed),
            "gradient": potential * 1e3 / (THESIS_MASS_KG * GRAVITY * speed),
        }
    return out


def table_4_from_inputs(drag: DragParameters = THESIS_DRAG) -> dict[str, PowerDecomposition]:
    """``twin.energy.decompose_power`` on the given and the backed-out inputs of every run."""
    return {
        run: decompose_power(
            [x["current_a"]], [THESIS_CATENARY_V], [x["speed_m_s"]], [x["acceleration_m_s2"]],
            [x["gradient"]], THESIS_MASS_KG, THESIS_FRONTAL_AREA_M2, drag, GRAVITY,
        )
        for run, x in backed_out_inputs(drag).items()
    }


def test_table_4_from_its_inputs() -> None:
    """Table 4 through eq. 13-17 from mass 142.9 t, A_f 12.16 m², 1500 V, rho 1.09, C_D 0.81.

    Given by the thesis: mass (tare), voltage, rho, C_D; A_f derived from the body's width and
    height. Not given, backed out of the printed terms (``backed_out_inputs``): current, speed
    (cube-mean), acceleration, gradient. Every printed term comes back to 1e-9 relative and
    P_rest is 117.65 / 106.65 / 99.68 kW: the printed dry 117.66 is 0.01 kW above the
    difference of its own printed terms, within the 0.02 kW that rounding four terms to
    0.01 kW allows. The reductions from these are 9.35 % (as §6.4 quotes it; 9.3 at one
    decimal) and 15.27 % (15.3); from the printed P_rest column 9.36 % and 15.28 %, the
    printed 9.4 % and 15.3 %.
    """
    rest = {}
    for run, dec in table_4_from_inputs().items():
        terms = np.array([dec.total_w[0], dec.kinetic_w[0], dec.potential_w[0], dec.drag_w[0]])
        np.testing.assert_allclose(terms / 1e3, TABLE_4_KW[run], rtol=1e-9)
        rest[run] = float(dec.rest_w[0]) / 1e3
    assert rest["dry"] == pytest.approx(117.65, abs=1e-9)
    assert abs(rest["dry"] - 117.66) <= 4 * 0.005
    assert rest["post_hlk"] == pytest.approx(106.65, abs=1e-9)
    assert rest["hlk"] == pytest.approx(99.68, abs=1e-9)
    assert round(saving_pct(rest, "post_hlk"), 2) == 9.35
    assert round(saving_pct(rest, "hlk"), 1) == 15.3
    printed = {"dry": 117.66, "post_hlk": 106.65, "hlk": 99.68}
    assert round(saving_pct(printed, "post_hlk"), 1) == 9.4
    assert round(saving_pct(printed, "hlk"), 1) == 15.3
    # the backed-out current is within what the traction can draw: 8 × 205 kW at 1500 V
    currents = [x["current_a"] for x in backed_out_inputs().values()]
    np.testing.assert_allclose(currents, [541.713, 533.327, 529.007], atol=1e-3)
    assert max(currents) < 8 * 205e3 / THESIS_CATENARY_V


def test_table_4_drag_column_is_the_thesis_form_at_the_cube_mean_speed() -> None:
    """The printed P_drag (27.99 / 27.66 / 26.17 kW) fixes only ``k <v³>``.

    Eq. 13-17 are applied per recorder sample (the legend's time step) and averaged, so the
    column is ``k rho A_f C_D <v³>``, a cube-mean speed, not the mean speed cubed (``<v>³ <=
    <v³>``: the mean speed is lower, by an amount the thesis' profile would tell). With the
    thesis' eq. 16 as printed (k = 1) the cube-mean speed is 49.5 / 49.4 / 48.4 km/h; with the
    standard 1/2 it would be 62.4 / 62.2 / 61.0 km/h. Both are below the 80 km/h maximum, so
    the table alone cannot tell the forms apart; the thesis computed with its own eq. 16 (the
    article's eq. 4 is the same), which is the form that reproduces the column. At the same
    speed the standard form gives exactly half of it.
    """
    thesis = backed_out_inputs(THESIS_DRAG)
    standard = backed_out_inputs(DragParameters())
    kmh = {run: x["speed_m_s"] * 3.6 for run, x in thesis.items()}
    assert kmh == pytest.approx({"dry": 49.548, "post_hlk": 49.352, "hlk": 48.449}, abs=1e-3)
    kmh_standard = {run: x["speed_m_s"] * 3.6 for run, x in standard.items()}
    assert kmh_standard == pytest.approx(
        {"dry": 62.426, "post_hlk": 62.180, "hlk": 61.042}, abs=1e-3
    )
    for run, x in thesis.items():
        printed_w = TABLE_4_KW[run][3] * 1e3
        v = x["speed_m_s"]
        assert v < THESIS_MAX_SPEED_M_S and standard[run]["speed_m_s"] < THESIS_MAX_SPEED_M_S
        assert float(drag_power_w(v, THESIS_FRONTAL_AREA_M2, THESIS_DRAG)) == pytest.approx(
            printed_w, rel=1e-12
        )
        assert float(drag_power_w(v, THESIS_FRONTAL_AREA_M2, DragParameters())) == pytest.approx(
            0.5 * printed_w, rel=1e-12
        )
        # and by hand: 1.09 × 12.16 × 0.81 × v³ (W)
        assert 1.09 * 12.16 * 0.81 * v**3 == pytest.approx(printed_w, rel=1e-12)


def test_table_4_potential_term_does_not_fit_the_modelled_section() -> None:
    """With the modelled section's mean gradient (13.48 m over 765.4 m, 1.76 %) P_pot = 60.76 kW
    would need a mean speed of 2.46 m/s; then ``<v³> <= v_max² <v>`` caps the drag at 13.0 kW
    (k = 1) below the printed 27.99 kW, for any profile within 80 km/h. The measured window is
    not that section at its mean gradient: the effective gradient ``<v dh/dx> / v`` at the
    cube-mean speed is 0.31 / 0.42 / 0.43 % (backed out, not given)."""
    weight = THESIS_MASS_KG * GRAVITY * THESIS_SECTION_GRADIENT
    mean_speed = TABLE_4_KW["dry"][2] * 1e3 / weight
    assert mean_speed == pytest.approx(2.461, abs=1e-3)
    cap_w = 1.09 * 12.16 * 0.81 * THESIS_MAX_SPEED_M_S**2 * mean_speed
    assert cap_w == pytest.approx(13.04e3, rel=1e-3)
    assert cap_w < TABLE_4_KW["dry"][3] * 1e3
    gradients = {run: x["gradient"] * 100 for run, x in backed_out_inputs().items()}
    assert gradients == pytest.approx({"dry": 0.315, "post_hlk": 0.422, "hlk": 0.435}, abs=1e-3)


def test_table_4_shares_of_the_runs_energy() -> None:
    """§6.2: kinetic "circa 73.9 %", potential 9.3 %, drag 3.4 %, contact 13.5 % of the total.

    From the printed terms, summed over the three runs: 73.8 % (73.83; the printed 73.9 does
    not follow from the table), 9.3, 3.4 and 13.5 %.
    """
    sums = np.sum(np.array(list(TABLE_4_KW.values())), axis=0)
    shares = 100.0 * sums / sums[0]
    assert round(float(shares[1]), 1) == 73.8
    assert round(float(shares[2]), 1) == 9.3
    assert round(float(shares[3]), 1) == 3.4
    assert round(100.0 * float(sums[0] - sums[1:].sum()) / float(sums[0]), 1) == 13.5


def twin_curve4_kw() -> dict[str, float]:
    """Frictional power on demo C4 (T1, forward), flange dry + tread at each mu (kW)."""
    config = load_line("demo")
    geometry = build_track_geometry(config, "T1")
    contact = estimate_contact(geometry, config.consist("metro_3car"), config.parameters.contact,
                               top_of_rail=TopOfRailParameters())
    curve = next(c for c in geometry.curves if c.id == "C4")
    span = slice(curve.first_segment, curve.end_segment)
    run_s = float(np.sum(geometry.dx_m / contact.speed.speed_m_s[span]))
    tread_j = sum(float(tc.q_tor_j[:, span].sum()) for tc in contact.tread.values())
    flange_j = config.parameters.transport.mu_dry * sum(
        float(rc.q_max_j[:, span].sum()) for rc in contact.rails.values()
    )
    return {k: (mu * tread_j + flange_j) / run_s / 1e3 for k, mu in TOR_MU.items()}


def saving_pct(kw: dict[str, float], key: str) -> float:
    return 100.0 * (1.0 - kw[key] / kw["dry"])


def test_thesis_decomposition_gives_its_table_4_reductions() -> None:
    rest = thesis_rest_kw()
    assert rest["dry"] == pytest.approx(117.66, abs=0.01)
    assert rest["post_hlk"] == pytest.approx(106.65, abs=0.01)
    assert rest["hlk"] == pytest.approx(99.68, abs=0.01)
    assert saving_pct(rest, "post_hlk") == pytest.approx(9.4, abs=0.1)  # 9.35: printed 9.4
    assert saving_pct(rest, "hlk") == pytest.approx(15.3, abs=0.05)


def test_twin_curve4_saving_beside_the_thesis() -> None:
    """The twin's contact power on C4: dry 58.9, post-HLK 53.3, HLK 50.9 kW, savings 9.5 %
    and 13.6 % against the thesis' P_rest savings of 9.4 % and 15.3 %. In kW the twin's drop
    (5.6 / 8.0 kW) is about half the thesis' (11.0 / 18.0 kW): P_rest covers the whole
    measured run and every loss that scales with friction, the twin one curve's contact."""
    twin = twin_curve4_kw()
    thesis = thesis_rest_kw()
    assert twin["dry"] == pytest.approx(58.9, abs=0.2)
    assert saving_pct(twin, "hlk") == pytest.approx(13.6, abs=0.3)
    assert saving_pct(twin, "post_hlk") == pytest.approx(9.5, abs=0.3)
    # the same ordering and, in per cent, within 2 points of the measured reductions
    assert saving_pct(twin, "post_hlk") < saving_pct(twin, "hlk")
    for key in ("post_hlk", "hlk"):
        assert abs(saving_pct(twin, key) - saving_pct(thesis, key)) < 2.0
    drop_ratio = (twin["dry"] - twin["hlk"]) / (thesis["dry"] - thesis["hlk"])
    assert drop_ratio == pytest.approx(0.44, abs=0.03)
