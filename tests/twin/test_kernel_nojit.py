"""The kernel tests once more with ``NUMBA_DISABLE_JIT=1``: the kernel covered as plain Python.

The subprocess runs ``test_kernel.py`` only (never this file), so it cannot recurse; and this
test skips itself when it already runs without the JIT.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.twin._helpers import JIT_DISABLED

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.skipif(JIT_DISABLED, reason="already running without the JIT")
def test_kernel_suite_without_jit() -> None:
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1", "PYTHONHASHSEED": "0"}
    result = subprocess.run(
        [
            sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:randomly",
            "tests/twin/test_kernel.py",
            "-k", "oracle or chunking or dry_rail or decay or invalid or carried or tangent "
            "or clamps or bit_exact or friction_mu_matches",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    report = result.stdout[-4000:] + result.stderr[-2000:]
    assert result.returncode == 0, report
    assert " passed" in result.stdout and "xfail" not in result.stdout, report
