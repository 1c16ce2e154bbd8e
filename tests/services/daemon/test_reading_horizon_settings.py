"""The reading horizon as the daemon is configured: option, environment, bounds, handler."""

import pytest
from pydantic import ValidationError

from services.cli.daemon import settings_from_args
from services.cli.main import build_parser
from services.core.handler import HandlerSettings
from services.daemon.settings import DaemonSettings
from services.daemon.startup import handler_settings


def test_the_option_sets_the_horizon_in_hours_and_the_handler_gets_it() -> None:
    default = settings_from_args(build_parser().parse_args(["daemon", "--config", "demo"]))
    assert default.reading_horizon_s == 48 * 3600.0 == HandlerSettings().reading_horizon_s
    args = build_parser().parse_args(["daemon", "--config", "demo", "--reading-horizon-h", "12"])
    settings = settings_from_args(args)
    assert settings.reading_horizon_s == 43_200.0
    assert handler_settings(settings).reading_horizon_s == 43_200.0
    off = build_parser().parse_args(["daemon", "--config", "demo", "--reading-horizon-h", "0"])
    assert handler_settings(settings_from_args(off)).reading_horizon_s == 0.0


def test_the_environment_sets_it_and_bad_values_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LUBTWIN_READING_HORIZON_S", "3600")
    assert DaemonSettings().reading_horizon_s == 3600.0
    for bad in ("-1", str(31 * 86_400)):
        monkeypatch.setenv("LUBTWIN_READING_HORIZON_S", bad)
        with pytest.raises(ValidationError, match="reading_horizon_s"):
            DaemonSettings()
