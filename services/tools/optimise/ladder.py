"""The settings the search may give one lubricator, as a ladder of rising grease per train.

Rung 0 is "off" where the targets allow it; every other rung is one setting, sorted by the
grease it fires per passing train (``pulses × pulse mass / every_n_trains``, or ``dose /
every_n_trains`` per flange wheel). Settings with the same rate keep the one that fires most
often (the smaller ``every_n_trains``: the same grease spread over more trains).
"""

from fractions import Fraction

from schemas.lubricator import Lubricator, PerWheelController, PulseController
from schemas.optimise import SettingsRange
from services.tools.optimise.problem import OptimiseError

MAX_COMBINATIONS = 5000
"""Most settings (pulses or doses x intervals) one lubricator's allowed range may give: a
bound on the work a range asks for (the defaults give 60)."""


def ladder(lubricator: Lubricator, allowed: SettingsRange) -> list[Lubricator]:
    """The lubricator at every allowed setting, by rising grease per train (rung 0 may be off).

    ``OptimiseError`` if the range is empty (a minimum above its maximum).
    """
    where = f"optimise settings of lubricator {lubricator.id}"
    if allowed.every_min > allowed.every_max:
        raise OptimiseError(
            f"{where}: every_min {allowed.every_min} is above every_max {allowed.every_max}"
        )
    controller = lubricator.controller
    rates: dict[Fraction, Lubricator] = {}
    everies = range(allowed.every_min, allowed.every_max + 1)
    if isinstance(controller, PulseController):
        amounts = allowed.pulses_max - allowed.pulses_min + 1
    else:
        amounts = int((allowed.dose_max_g - allowed.dose_min_g) / allowed.dose_step_g + 1e-9) + 1
    if max(0, amounts) * len(everies) > MAX_COMBINATIONS:
        raise OptimiseError(
            f"{where}: the allowed range gives {amounts * len(everies)} settings, more than "
            f"{MAX_COMBINATIONS}; narrow the pulses (or dose) and every-N-trains ranges"
        )
    if isinstance(controller, PulseController):
        if allowed.pulses_min > allowed.pulses_max:
            raise OptimiseError(
                f"{where}: pulses_min {allowed.pulses_min} is above pulses_max {allowed.pulses_max}"
            )
        for pulses in range(allowed.pulses_min, allowed.pulses_max + 1):
            for every in everies:
                rate = Fraction(pulses, every)
                if rate not in rates:  # ``everies`` rise: the first is the most frequent
                    rates[rate] = _with(lubricator, controller.model_copy(
                        update={"pulses": pulses, "every_n_trains": every}))
    else:
        assert isinstance(controller, PerWheelController)
        if allowed.dose_min_g > allowed.dose_max_g:
            raise OptimiseError(
                f"{where}: dose_min_g {allowed.dose_min_g:g} is above dose_max_g "
                f"{allowed.dose_max_g:g}"
            )
        steps = int((allowed.dose_max_g - allowed.dose_min_g) / allowed.dose_step_g + 1e-9)
        for k in range(steps + 1):
            dose = round(allowed.dose_min_g + k * allowed.dose_step_g, 9)
            for every in everies:
                rate = Fraction(dose).limit_denominator(10**9) / every
                if rate not in rates:
                    rates[rate] = _with(lubricator, controller.model_copy(
                        update={"dose_g": dose, "every_n_trains": every}))
    rungs = [rates[rate] for rate in sorted(rates)]
    if allowed.allow_off:
        rungs.insert(0, lubricator.model_copy(update={"enabled": False}))
    return rungs


def _with(lubricator: Lubricator, controller: PulseController | PerWheelController) -> Lubricator:
    """The lubricator switched on with ``controller`` (validated like a config)."""
    return Lubricator.model_validate(
        {**lubricator.model_dump(), "controller": controller.model_dump(), "enabled": True}
    )


def grease_per_train(lubricator: Lubricator) -> float:
    """Grease per passing train of a pulses rung (g), or per flange wheel of a per-wheel one."""
    if not lubricator.enabled:
        return 0.0
    controller = lubricator.controller
    if isinstance(controller, PulseController):
        return controller.shot_mass_g / controller.every_n_trains
    return controller.dose_g / controller.every_n_trains
