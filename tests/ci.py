"""A test that cannot run here skips on a developer's machine and fails under CI.

CI (``CI=true``, which ``.ci/run`` and the usual CI services set) installs everything the
suite needs, so a missing tool there is a broken pipeline, not a reason to skip.
"""

import os

import pytest


def under_ci() -> bool:
    """Whether the suite runs under CI (``CI=true``)."""
    return os.environ.get("CI", "").strip().lower() in {"true", "1"}


def skip_unless_ci(reason: str) -> None:
    """Skip the calling test for ``reason``; under CI fail it loudly instead."""
    if under_ci():
        pytest.fail(f"{reason} -- under CI (CI=true) this test must run, not skip: "
                    ".ci/run installs what it needs", pytrace=False)
    pytest.skip(reason)
