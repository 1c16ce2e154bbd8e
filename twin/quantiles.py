"""Quantiles over an ensemble's members, per column (the published spreads)."""

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def member_quantiles(values: FloatArray, quantiles: tuple[float, ...]) -> FloatArray:
    """Quantiles over the members (axis 0) per column: ``numpy.quantile``'s default method.

    Linear interpolation between order statistics at ``(N - 1) q``, with numpy's own
    interpolation step (``a + (b - a) t``, from ``b`` for ``t >= 0.5``), so the values are
    the same bits; sorting each column's members in a contiguous row is faster than
    ``numpy.quantile`` over axis 0 (it partitions a strided axis).
    """
    ordered = np.sort(np.ascontiguousarray(values.T), axis=1)  # columns x members
    n = ordered.shape[1]
    out = np.empty((len(quantiles), ordered.shape[0]))
    for k, q in enumerate(quantiles):
        position = (n - 1) * q
        low = int(math.floor(position))
        high = min(low + 1, n - 1)
        t = position - low
        a, b = ordered[:, low], ordered[:, high]
        diff = b - a
        out[k] = b - diff * (1.0 - t) if t >= 0.5 else a + diff * t
    return out
