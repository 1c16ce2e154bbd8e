"""The command key check: one constant-time comparison for the daemon and the API."""

import secrets
from typing import Annotated

from pydantic import AfterValidator, SecretStr


def key_matches(given: str | None, configured: SecretStr | None) -> bool:
    """Whether ``given`` is the configured key; False without either.

    Compared as UTF-8 bytes with ``secrets.compare_digest``, so the time taken does not tell
    how much of a wrong key was right.
    """
    if given is None or configured is None:
        return False
    return secrets.compare_digest(given.encode(), configured.get_secret_value().encode())


def _not_blank(value: SecretStr | None) -> SecretStr | None:
    if value is not None and not value.get_secret_value().strip():
        raise ValueError(
            "LUBTWIN_COMMAND_KEY is set but blank: give a real key, or unset it to refuse commands"
        )
    return value


CommandKey = Annotated[SecretStr | None, AfterValidator(_not_blank)]
"""A configured command key: absent (commands refused) or not blank."""
