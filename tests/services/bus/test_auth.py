"""The command key check."""

import secrets

import pytest
from pydantic import SecretStr, ValidationError

from services.api.settings import ApiSettings
from services.bus import auth
from services.bus.auth import key_matches
from services.daemon.settings import DaemonSettings


def test_only_the_configured_key_matches() -> None:
    key = SecretStr("s3cret-key")
    assert key_matches("s3cret-key", key)
    assert not key_matches("s3cret-kez", key)
    assert not key_matches("s3cret-key ", key)
    assert not key_matches("", key)
    assert not key_matches(None, key)
    assert not key_matches("anything", None)
    assert not key_matches(None, None)
    assert key_matches("clé-ü", SecretStr("clé-ü"))  # compared as UTF-8 bytes


def test_the_comparison_is_constant_time(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[bytes, bytes]] = []
    original = secrets.compare_digest

    def compare(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return original(a, b)

    monkeypatch.setattr(auth.secrets, "compare_digest", compare)
    assert not key_matches("wrong", SecretStr("right"))
    assert calls == [(b"wrong", b"right")]


@pytest.mark.parametrize("settings", [DaemonSettings, ApiSettings])
def test_a_blank_command_key_is_refused_and_none_means_commands_off(settings: type) -> None:
    with pytest.raises(ValidationError, match="set but blank"):
        settings(command_key=" \t")
    assert settings(command_key=None).command_key is None
    assert settings(command_key="k").command_key.get_secret_value() == "k"
