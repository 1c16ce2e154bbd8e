import numpy as np

from schemas.parameters import DragParameters
from twin.energy import decompose_power, drag_power_w


def test_drag_standard_form_has_the_half_and_thesis_form_does_not() -> None:
    params = DragParameters()
    standard = drag_power_w(20.0, 10.0, params)
    thesis = drag_power_w(20.0, 10.0, params.model_copy(update={"thesis_form": True}))
    assert np.isclose(standard, 0.5 * 1.09 * 0.81 * 10.0 * 20.0**3)
    assert np.isclose(thesis, 2.0 * standard)


def test_rest_is_what_remains_after_kinetic_potential_and_drag() -> None:
    params = DragParameters()
    mass = 142_900.0  # thesis 3-car metro, kg
    v = np.array([10.0, 15.0, 16.0])
    a = np.array([0.5, 0.1, 0.0])
    grad = np.array([0.0, 0.01, -0.02])
    current = np.array([1200.0, 900.0, 300.0])
    out = decompose_power(current, 1500.0, v, a, grad, mass, 10.5, params)
    expected = current * 1500.0 - mass * v * a - mass * 9.81 * v * grad - drag_power_w(v, 10.5, params)
    np.testing.assert_allclose(out.rest_w, expected)
    # coasting on the level at constant speed: all catenary power is drag plus rest
    flat = decompose_power([0.0], 1500.0, [15.0], [0.0], [0.0], mass, 10.5, params)
    assert flat.rest_w[0] < 0.0
