"""The one jit decorator of the project: every kernel compiles with the same flags.

- ``cache=True``: compiled code is reused across processes (NUMBA_CACHE_DIR or __pycache__).
- ``nogil=True``: kernels release the GIL so a server stays responsive during a call.
- ``error_model="numpy"``: no Python exception checks on division in the hot loop.
- no fastmath: bit-for-bit agreement with the plain-Python oracle needs IEEE operation order
  (``contract``/``reassoc`` change rounding, ``nnan``/``ninf`` break NaN checks).
"""

from collections.abc import Callable
from typing import Any, TypeVar, cast

from numba import njit

F = TypeVar("F", bound=Callable[..., Any])


def jit(func: F) -> F:
    """Compile ``func`` with the project's numba flags."""
    compiled = njit(cache=True, nogil=True, error_model="numpy", fastmath=False)(func)
    return cast(F, compiled)
