"""Changes of a lubricator's settings (SPEC §5 "What-if", commands, override files).

A ``schemas.lubricator.LubricatorChange`` names only what changes; ``apply_change`` gives the
lubricator with it applied, the one rule the what-if API, the live PATCH and a replay's
override file share.
"""

from typing import Any

from pydantic import ValidationError

from schemas.lubricator import Lubricator, LubricatorChange, PerWheelController, PulseController
from twin.model import TwinError

Loc = tuple[str | int, ...]


class SettingsChangeError(TwinError):
    """A change that does not fit the lubricator; the message says what and what is expected.

    ``loc`` names the part of the request at fault (e.g. ``("overrides", "L3", "pulses")``).
    """

    def __init__(self, message: str, loc: Loc = ()) -> None:
        super().__init__(message)
        self.message = message
        self.loc = loc


def dose_g(lubricator: Lubricator) -> float:
    """A lubricator's dose (g): per flange wheel (``per_wheel``) or per shot (``pulses``)."""
    controller = lubricator.controller
    if isinstance(controller, PerWheelController):
        return controller.dose_g
    return controller.shot_mass_g


def apply_change(lubricator: Lubricator, change: LubricatorChange, loc: Loc = ()) -> Lubricator:
    """The lubricator with ``change`` applied (see ``LubricatorChange``).

    ``SettingsChangeError`` if a field does not fit the controller, naming it under ``loc``.
    """
    controller = change.controller if change.controller is not None else lubricator.controller
    updates: dict[str, Any] = {}
    if change.every_n_trains is not None:
        updates["every_n_trains"] = change.every_n_trains
    if change.pulses is not None:
        if not isinstance(controller, PulseController):
            raise SettingsChangeError(
                f"lubricator {lubricator.id} has a {controller.type} controller: pulses apply to "
                "a pulses controller (give controller to change its type, or dose_g)",
                (*loc, "pulses"),
            )
        updates["pulses"] = change.pulses
    if change.dose_g is not None:
        if isinstance(controller, PerWheelController):
            updates["dose_g"] = change.dose_g
        else:
            pulses = updates.get("pulses", controller.pulses)
            updates["pulse_volume_cm3"] = change.dose_g / (pulses * controller.grease_density_g_cm3)
    if updates:
        try:
            controller = type(controller).model_validate({**controller.model_dump(), **updates})
        except ValidationError as exc:
            problem = exc.errors()[0]
            name = str(problem["loc"][0]) if problem["loc"] else "controller"
            field_name = "dose_g" if name == "pulse_volume_cm3" else name
            detail = (
                f"a shot of {change.dose_g} g needs a pulse volume of "
                f"{updates['pulse_volume_cm3']:.3g} cm³: {problem['msg']}"
                if name == "pulse_volume_cm3" else problem["msg"]
            )
            raise SettingsChangeError(
                f"lubricator {lubricator.id}: {field_name}: {detail}", (*loc, field_name)
            ) from None
    changes: dict[str, Any] = {"controller": controller}
    if change.enabled is not None:
        changes["enabled"] = change.enabled
    return lubricator.model_copy(update=changes)
