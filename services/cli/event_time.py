"""The handler's event-time settings as a command gives them: options over the environment.

``lubtwin replay --offline`` and ``lubtwin state verify`` replay as the daemon would, so they
read its settings the way it does (``LUBTWIN_REORDER_WINDOW_S``, ..., bounds included) and
let ``--reorder-window``, ``--dispense-wait`` and ``--dedupe-horizon`` override them.
"""

import argparse

from pydantic import ValidationError

from services.core.handler import HandlerSettings
from services.daemon.settings import DaemonSettings
from services.daemon.startup import handler_settings

OPTIONS = {
    "reorder_window": "reorder_window_s",
    "dispense_wait": "dispense_wait_s",
    "dedupe_horizon": "dedupe_horizon_s",
}
"""argparse destination -> ``DaemonSettings`` field, for the options a command defines."""


def event_time_settings(args: argparse.Namespace) -> HandlerSettings:
    """The daemon's handler settings with the options ``args`` holds.

    ValueError names an option outside the daemon's bounds.
    """
    changes = {
        setting: getattr(args, option) for option, setting in OPTIONS.items()
        if getattr(args, option, None) is not None
    }
    try:
        settings = DaemonSettings(**changes)
    except ValidationError as exc:
        error = exc.errors()[0]
        field = str(error["loc"][0]) if error["loc"] else ""
        option = next((o for o, s in OPTIONS.items() if s == field), field)
        given = changes.get(field, error.get("input"))
        raise ValueError(f"--{option.replace('_', '-')} {given}: {error['msg']}") from None
    return handler_settings(settings)
