"""What the dosing optimiser is asked (``OptimiseProblem``) and how it fails (its errors)."""

from dataclasses import dataclass

from schemas.line import LineConfig
from schemas.optimise import OptimiseTargets
from services.core.handler import HandlerSettings
from services.tools.whatif.runs import StateCopy
from twin.events import Passage

MAX_HOURS = 336.0
"""Longest horizon of generated traffic (h): two weeks, as a what-if (``schemas.api``)."""

MAX_PASSAGES = 20_000
"""Most passages one optimisation runs per evaluation (a bound on the work it may be asked)."""

MAX_ROUNDS = 200
"""Most rounds of what-if runs a problem may ask for."""


class OptimiseError(ValueError):
    """A problem the optimiser cannot solve as asked; the message says what and what is expected."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class OptimiseCancelled(Exception):
    """The optimisation was cancelled (its ``cancel`` event was set) between two rounds."""


@dataclass(frozen=True)
class OptimiseProblem:
    """A line, the state it starts from and the horizon's traffic; picklable (worker processes).

    ``state``: the twin state to start from (``None``: an empty twin). The horizon: ``hours``
    of traffic from the line's pattern (from the state's watermark, or the next service day
    of an empty twin, as a what-if does), or ``passages`` (e.g. a recorded day's, which then
    take precedence). ``horizon_days``: the divisor of the per-day figures (default hours / 24,
    or 1 for given passages: a day file is one service day). ``max_rounds``: the round after
    which the descent stops (two runs a round; the bounds, the bisection and the repair
    always finish, and the descent stops earlier when it finds nothing more).
    ``targets``: replaces the config's ``optimise:`` block (e.g. a request's own targets).
    """

    config: LineConfig
    state: StateCopy | None = None
    hours: float | None = 24.0
    passages: tuple[Passage, ...] | None = None
    horizon_days: float | None = None
    handler_settings: HandlerSettings | None = None
    max_rounds: int = 16
    targets: OptimiseTargets | None = None

    @property
    def chosen_targets(self) -> OptimiseTargets:
        """``targets`` if given, else the line config's ``optimise:`` block."""
        return self.targets if self.targets is not None else self.config.optimise

    def check(self) -> None:
        """``OptimiseError`` if the problem is out of bounds."""
        if self.passages is None:
            if self.hours is None or not 0.0 < self.hours <= MAX_HOURS:
                raise OptimiseError(
                    f"hours {self.hours!r}: expected a horizon of more than 0 and at most "
                    f"{MAX_HOURS:g} hours of traffic, or a day's passages"
                )
        elif not 0 < len(self.passages) <= MAX_PASSAGES:
            raise OptimiseError(
                f"{len(self.passages)} passages: expected 1..{MAX_PASSAGES} passages in the horizon"
            )
        if self.horizon_days is not None and not 0.0 < self.horizon_days <= 400.0:
            raise OptimiseError(
                f"horizon_days {self.horizon_days!r}: expected more than 0 and at most 400 days"
            )
        if not 1 <= self.max_rounds <= MAX_ROUNDS:
            raise OptimiseError(
                f"max_rounds {self.max_rounds}: expected 1..{MAX_ROUNDS} rounds of what-if runs"
            )
