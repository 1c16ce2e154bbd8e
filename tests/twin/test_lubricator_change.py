"""Changes of a lubricator's settings: the one rule of what-if overrides, PATCH and override files."""

import pytest

from schemas.api import LubricatorOverride
from schemas.loading import load_line
from schemas.lubricator import PerWheelController, PulseController
from twin.line_model import LineModel
from twin.lubricator_change import SettingsChangeError, apply_change, dose_g


def test_settings_changes_fit_the_controller() -> None:
    pulses = LineModel(load_line("demo")).lubricators["T1-C4-1"]
    assert isinstance(pulses.controller, PulseController)
    shot = apply_change(pulses, LubricatorOverride(dose_g=3.0))
    assert isinstance(shot.controller, PulseController)
    assert shot.controller.shot_mass_g == pytest.approx(3.0)
    assert shot.controller.pulses == pulses.controller.pulses
    changed = apply_change(pulses, LubricatorOverride(pulses=4, every_n_trains=2, enabled=False))
    assert isinstance(changed.controller, PulseController)
    assert (changed.controller.pulses, changed.controller.every_n_trains) == (4, 2)
    assert changed.enabled is False and pulses.enabled is True
    with pytest.raises(SettingsChangeError, match="pulse volume") as info:
        apply_change(pulses, LubricatorOverride(dose_g=100.0, pulses=1), ("overrides", "x"))
    assert info.value.loc == ("overrides", "x", "dose_g")
    wheel = LineModel(load_line("seed000")).lubricators
    per_wheel = next(iter(wheel.values()))
    assert isinstance(per_wheel.controller, PerWheelController)
    dosed = apply_change(per_wheel, LubricatorOverride(dose_g=3.0))
    assert isinstance(dosed.controller, PerWheelController) and dosed.controller.dose_g == 3.0
    with pytest.raises(SettingsChangeError, match="per_wheel controller") as info:
        apply_change(per_wheel, LubricatorOverride(pulses=2))
    assert info.value.loc == ("pulses",)
    swapped = apply_change(per_wheel, LubricatorOverride(
        controller=PulseController(pulses=1, every_n_trains=2), pulses=3))
    assert isinstance(swapped.controller, PulseController) and swapped.controller.pulses == 3


def test_dose_is_per_wheel_or_per_shot() -> None:
    pulses = LineModel(load_line("demo")).lubricators["T1-C4-1"]
    assert isinstance(pulses.controller, PulseController)
    c = pulses.controller
    assert dose_g(pulses) == c.pulses * c.pulse_volume_cm3 * c.grease_density_g_cm3
    per_wheel = pulses.model_copy(update={"controller": PerWheelController(dose_g=2.5)})
    assert dose_g(per_wheel) == 2.5


def test_pulses_become_grams_by_the_controller() -> None:
    controller = PulseController(pulses=2, pulse_volume_cm3=1.5, grease_density_g_cm3=0.8)
    assert controller.mass_g(3) == pytest.approx(3 * 1.5 * 0.8)
    assert controller.shot_mass_g == pytest.approx(2.4)
    assert controller.mass_g(controller.pulses) == controller.shot_mass_g
