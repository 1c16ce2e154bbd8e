"""The command key check: one constant-time comparison for the daemon and the API."""

import secrets

from pydantic import SecretStr


def key_matches(given: str | None, configured: SecretStr | None) -> bool:
    """Whether ``given`` is the configured key; False without either.

    Compared as UTF-8 bytes with ``secrets.compare_digest``, so the time taken does not tell
    how much of a wrong key was right.
    """
    if given is None or configured is None:
        return False
    return secrets.compare_digest(given.encode(), configured.get_secret_value().encode())
