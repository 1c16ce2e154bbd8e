"""The contact cache's cap as the daemon is configured: option, environment, bounds, line."""

from pathlib import Path

import pytest
from pydantic import ValidationError

from schemas.loading import load_line
from services.cli.daemon import settings_from_args
from services.cli.main import build_parser
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from twin.contact_cache import CONTACT_CACHE_BYTES


def test_the_option_sets_the_cap_in_mib_and_the_line_gets_it(tmp_path: Path) -> None:
    default = settings_from_args(build_parser().parse_args(["daemon", "--config", "demo"]))
    assert default.contact_cache_mb is None
    args = build_parser().parse_args(
        ["daemon", "--config", "demo", "--contact-cache-mb", "1.5", "--state-dir", str(tmp_path)])
    settings = settings_from_args(args)
    assert settings.contact_cache_mb == 1.5
    config = load_line("demo")
    daemon = Daemon(settings, [config])
    try:
        runtime = daemon._load_line(config)
        assert runtime.line.contact_cache.cap_bytes == 1.5 * 2**20 == 1_572_864
    finally:
        daemon.release()
    unset = Daemon(DaemonSettings(state_dir=tmp_path / "other"), [config])
    try:
        assert unset._load_line(config).line.contact_cache.cap_bytes == CONTACT_CACHE_BYTES
    finally:
        unset.release()


def test_the_environment_sets_it_and_bad_values_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LUBTWIN_CONTACT_CACHE_MB", "0")
    assert DaemonSettings().contact_cache_mb == 0.0
    monkeypatch.setenv("LUBTWIN_CONTACT_CACHE_MB", "-1")
    with pytest.raises(ValidationError, match="contact_cache_mb"):
        DaemonSettings()
