"""Exit codes of ``lubtwin`` and the one-line report of an error a user can fix."""

import sys

EXIT_NOTHING_SENT = 1
"""``replay``: nothing sent, the twin already holds every event of the file."""
EXIT_NOT_ALL_ACCEPTED = 1
"""``measurements import``: some readings were rejected or not answered (each listed)."""
EXIT_ERROR = 2
"""A bad argument, config or file: reported as one line, never as a traceback."""


def fail(command: str, error: Exception | str) -> int:
    """Print ``lubtwin <command>: error: ...`` on stderr; the exit code ``EXIT_ERROR``."""
    print(f"lubtwin {command}: error: {error}", file=sys.stderr)
    return EXIT_ERROR
