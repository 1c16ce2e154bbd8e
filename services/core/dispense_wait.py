"""How long a dispense waits for its train's passage: the configured wait, or the line's own.

A lubricator fires when the train passes it; the train's passage event comes when the train
leaves the track (SPEC §5: a passage counts at its exit time), up to one whole run later. On
the demo line a run takes some 6 minutes and the default wait of 1800 s covers it many times
over, but a generated network line of 80 km takes over an hour: with a fixed 1800 s wait,
every shot fired in the first half of the run gave up on its train before the train's
passage came, and went on the rail as an orphan instead of into its passage (half the
network day's shots, issue 18).

So the wait is a property of the line unless it is given: with no ``dispense_wait_s``
configured it is ``DEFAULT_DISPENSE_WAIT_S`` or ``RUN_TIME_FACTOR`` times the longest
nominal run time of any passage type of the line (every track, consist and direction, dwell
times included: ``twin.speed``), whichever is longer. A configured wait is used as given.
The rule depends on the line's config only, so a daemon, its recovery, an offline replay
and a what-if copy of the same line all wait the same event time.
"""

from twin.line_model import LineModel
from twin.speed import speed_profile

DEFAULT_DISPENSE_WAIT_S = 1800.0
"""The wait on a line whose trains clear a track well within it (s; the default before the
rule, chosen for the demo line's 5.6 km tracks)."""

RUN_TIME_FACTOR = 2.0
"""The wait as a multiple of the line's longest nominal run time (assumption: a train at half
its profile's speed, or held at its stops as long again, still finds its shots waiting)."""


def longest_run_time_s(line: LineModel) -> float:
    """The longest nominal run time (s) over the line's tracks, consists and directions."""
    return max(
        (
            speed_profile(geometry, consist, line.params.contact, reverse=reverse).run_time_s
            for geometry in line.geometry.values()
            for consist in line.config.consists
            for reverse in (False, True)
        ),
        default=0.0,
    )


def line_dispense_wait_s(line: LineModel, configured_s: float | None) -> float:
    """The event time (s) a dispense of ``line`` waits for its train (module docstring)."""
    if configured_s is not None:
        return configured_s
    return max(DEFAULT_DISPENSE_WAIT_S, RUN_TIME_FACTOR * longest_run_time_s(line))
