"""Event-time settings of replay and state verify: the daemon's environment, then the options."""

import argparse

import pytest

from services.cli.event_time import event_time_settings


def args(**given: float | None) -> argparse.Namespace:
    return argparse.Namespace(**{"reorder_window": None, "dispense_wait": None, **given})


def test_options_override_the_daemons_environment_and_zero_is_a_value(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("LUBTWIN_REORDER_WINDOW_S", "60")
    monkeypatch.setenv("LUBTWIN_DEDUPE_HORIZON_S", "3600")
    settings = event_time_settings(args())
    assert (settings.reorder_window_s, settings.dispense_wait_s) == (60.0, None)  # the line's own
    assert settings.dedupe_horizon_s == 3600.0  # a command without the option still reads it
    settings = event_time_settings(args(reorder_window=0.0, dispense_wait=5.0))
    assert (settings.reorder_window_s, settings.dispense_wait_s) == (0.0, 5.0)


def test_a_value_outside_the_daemons_bounds_names_the_option() -> None:
    with pytest.raises(ValueError, match=r"--dispense-wait -1.0: .*greater than or equal to 0"):
        event_time_settings(args(dispense_wait=-1.0))
