"""Day-log layout: service days in the line's zone and the event time that places an event."""

import datetime as dt
from zoneinfo import ZoneInfo

import pytest

from schemas.events import (
    DispenseEvent,
    PassageEvent,
)
from services.log.layout import (
    day_bounds_ns,
    event_time_of,
    service_day,
)
from tests.services.log.support import (
    NS,
    T0,
    dispense,
    passage,
)


def test_event_time_of_an_event_is_its_exit_or_its_time() -> None:
    p = PassageEvent.model_validate_json(passage(1, T0))
    d = DispenseEvent.model_validate_json(dispense(1, T0 - 5))
    assert (event_time_of(p), event_time_of(d)) == (T0, T0 - 5)

@pytest.mark.parametrize("zone", ["America/Bogota", "America/Santiago", "Europe/Berlin",
                                  "Pacific/Apia"])
def test_service_days_are_local_days_even_across_dst(zone: str) -> None:
    tz = ZoneInfo(zone)
    day = dt.date(2026, 1, 1)
    for _ in range(366):
        start, end = day_bounds_ns(day, tz)
        assert service_day(start, tz) == day == service_day(end - 1, tz)
        assert service_day(start - 1, tz) == day - dt.timedelta(days=1)
        assert 23 * 3600 * NS <= end - start <= 25 * 3600 * NS
        day += dt.timedelta(days=1)
    if zone == "America/Santiago":  # midnight skipped by the change to summer time
        start, end = day_bounds_ns(dt.date(2026, 9, 6), tz)
        assert end - start == 23 * 3600 * NS
