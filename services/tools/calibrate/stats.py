"""Residual figures of a calibration, before and after the fit.

Per group of readings: ``count``, ``bias`` (mean of measured - predicted, -), ``rms`` (root
mean square of measured - predicted, -) and ``rms_normalised`` (of the residuals divided by
their sigma, -; about 1 when the twin matches the readings to their stated uncertainty).
Groups: all readings, per interface, and per curve as ``<track>/<curve>`` (the curve of the
track's geometry holding the reading, ``tangent`` elsewhere; a curve id repeats on the other
track of a double-track line, so the track is part of the key).
"""

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from schemas.measurements import FrictionReading

FloatArray = npt.NDArray[np.float64]


def group_stats(measured: FloatArray, predicted: FloatArray, sigma: FloatArray) -> dict[str, Any]:
    """``count``, ``bias``, ``rms``, ``rms_normalised`` of one group of readings."""
    residual = measured - predicted
    if len(residual) == 0:
        return {"count": 0, "bias": None, "rms": None, "rms_normalised": None}
    return {
        "count": len(residual),
        "bias": float(np.mean(residual)),
        "rms": float(np.sqrt(np.mean(residual**2))),
        "rms_normalised": float(np.sqrt(np.mean((residual / sigma) ** 2))),
    }


def residual_stats(
    readings: Sequence[FrictionReading], curves: Sequence[str], predicted: FloatArray,
) -> dict[str, Any]:
    """The figures of all readings, ``per_interface`` and ``per_curve`` (module docs)."""
    measured = np.array([r.mu for r in readings], dtype=np.float64)
    sigma = np.array([r.sigma for r in readings], dtype=np.float64)
    stats = group_stats(measured, predicted, sigma)
    for key, labels in (
        ("per_interface", [r.interface for r in readings]),
        ("per_curve", [f"{r.track}/{c}" for r, c in zip(readings, curves, strict=True)]),
    ):
        groups: dict[str, Any] = {}
        for label in sorted(set(labels)):
            mask = np.array([x == label for x in labels])
            groups[label] = group_stats(measured[mask], predicted[mask], sigma[mask])
        stats[key] = groups
    return stats
