"""Errors of a what-if: what was wrong with the request, and where in it."""


Loc = tuple[str | int, ...]
"""Where in a request: keys and list indices, e.g. ``("overrides", "L3", "pulses")``."""


class WhatIfError(ValueError):
    """A what-if that cannot run as asked; the message says what was wrong and expected.

    ``loc`` names the part of the request at fault (e.g. ``("overrides", "L3", "pulses")``).
    """

    code = "invalid_whatif"

    def __init__(self, message: str, loc: Loc = ()) -> None:
        super().__init__(message)
        self.message = message
        self.loc = loc


class WhatIfTooLarge(WhatIfError):
    """The horizon holds more passages than one request may run."""

    code = "horizon_too_large"


class WhatIfTimeout(WhatIfError):
    """The what-if ran out of its time budget."""

    code = "whatif_timeout"

