"""A cheap stand-in for the model's predictions near the optimum, for sampling the posterior.

A model run of a calibration replays the day (0.25 s for the morning campaign of
``benchmarks/calibrate.py``, 2 s or more for a day); a posterior sample needs tens of
thousands of likelihood values. ``Surrogate`` interpolates the model's predictions of every
reading between the points where the model was run: ``scipy.interpolate.RBFInterpolator``
(thin-plate spline with a linear tail, exact at its points) on the box's scaled coordinates
``u = (z - centre) / half_width``. It is never trusted on its own: every round of the sampler
(``services.tools.calibrate.posterior``) runs the model at fresh draws of the surrogate's
posterior and compares (importance weights, the surrogate's error in sigma), and those runs
become points of the next surrogate.

**The box** ``Box``: per fitted parameter the range in ``z`` the posterior is sampled in,
centred on the least-squares optimum (moved into the prior if it lies outside). Its
half-width starts at ``START_HALF_WIDTH`` Laplace standard deviations (the Jacobian's,
which the curved valley makes too small: docs/model.md §9), at least ``MIN_HALF_WIDTH`` and
never beyond the prior (``PRIOR_FACTOR``, the schema's bounds). A coordinate whose draws
crowd an edge is widened by ``WIDEN`` (``Box.widen``).
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.interpolate import RBFInterpolator
from scipy.stats import qmc

FloatArray = npt.NDArray[np.float64]

PRIOR_FACTOR = 10.0
"""The prior (assumption, no source): each parameter log-uniform within a factor of this of
its start value (the line config's), inside the schema's range."""
START_HALF_WIDTH = 12.0
"""The box's first half-width, in Laplace standard deviations of ``z`` (-): wide, because the
Laplace std were 7-13 times too small on the curved valley (docs/model.md §9)."""
MIN_HALF_WIDTH = 0.05
"""The box's least half-width in ``z`` (-): 5 % of the value, whatever the Laplace std says."""
WIDEN = 2.0
"""Factor a half-width grows by when the draws crowd that edge of the box (-)."""
EDGE_SHARE = 0.01
"""Draws within ``EDGE_ZONE`` of an edge, above this share, crowd it (-): a box that cuts
the posterior's tail moves its 2.5 or 97.5 % quantile inwards, so only a tail thinner than
this may touch an edge."""
EDGE_ZONE = 0.1
"""The edge zone: this share of the half-width from the edge (-)."""


@dataclass
class Box:
    """Where the posterior is sampled, in ``z``: ``[low, high]`` per parameter."""

    centre: FloatArray
    half_width: FloatArray
    prior_low: FloatArray
    prior_high: FloatArray

    @classmethod
    def around(
        cls, z_opt: FloatArray, std_z: Sequence[float | None], z_low: FloatArray,
        z_high: FloatArray,
    ) -> "Box":
        """The first box: ``START_HALF_WIDTH`` Laplace std around the optimum (module docs).

        A parameter with no Laplace std (not identifiable) gets the whole prior range.
        """
        span = math.log(PRIOR_FACTOR)
        prior_low = np.maximum(z_low, -span)
        prior_high = np.minimum(z_high, span)
        half = np.array([
            span if s is None or not math.isfinite(s) else max(START_HALF_WIDTH * s, MIN_HALF_WIDTH)
            for s in std_z
        ])
        # an optimum outside the prior (a fit stuck on a plateau far off) centres it at its edge
        centre = np.clip(np.array(z_opt, dtype=np.float64), prior_low, prior_high)
        return cls(centre, half, prior_low, prior_high)

    @property
    def low(self) -> FloatArray:
        """The box's lower corner in ``z``, inside the prior."""
        return np.maximum(self.centre - self.half_width, self.prior_low)

    @property
    def high(self) -> FloatArray:
        """The box's upper corner in ``z``, inside the prior."""
        return np.minimum(self.centre + self.half_width, self.prior_high)

    def scaled(self, z: FloatArray) -> FloatArray:
        """``u``: the points in the box's own coordinates (about -1..1 inside)."""
        return (np.atleast_2d(z) - self.centre) / self.half_width

    def inside(self, z: FloatArray) -> npt.NDArray[np.bool_]:
        """Which points lie in the box."""
        z = np.atleast_2d(z)
        return np.asarray(np.all((z >= self.low) & (z <= self.high), axis=1), dtype=bool)

    def crowded(self, draws: FloatArray) -> list[int]:
        """Coordinates whose draws crowd an edge of the box that the prior does not fix."""
        low, high = self.low, self.high
        zone = EDGE_ZONE * (high - low)
        crowded = []
        for j in range(len(self.centre)):
            at_low = np.mean(draws[:, j] < low[j] + zone[j]) > EDGE_SHARE
            at_high = np.mean(draws[:, j] > high[j] - zone[j]) > EDGE_SHARE
            if (at_low and low[j] > self.prior_low[j]) or (at_high and high[j] < self.prior_high[j]):
                crowded.append(j)
        return crowded

    def widen(self, coordinates: Sequence[int]) -> None:
        """Widen those coordinates by ``WIDEN`` (up to the prior)."""
        for j in coordinates:
            self.half_width[j] *= WIDEN

    def design(self, count: int, seed: int) -> FloatArray:
        """``count`` space-filling points of the box (scrambled Sobol', seeded), in ``z``.

        The first ``count`` of a power-of-two block (the sequence's balance needs whole
        blocks; its first points are spread already).
        """
        sobol = qmc.Sobol(d=len(self.centre), scramble=True, seed=seed)
        unit = sobol.random_base2(max(0, math.ceil(math.log2(max(count, 1)))))[:count]
        return np.asarray(self.low + unit * (self.high - self.low), dtype=np.float64)


class Surrogate:
    """The model's predictions of every reading, interpolated between model runs (module docs)."""

    def __init__(self, box: Box, points: FloatArray, predictions: FloatArray) -> None:
        self.box = box
        self.points = np.array(points, dtype=np.float64)
        self.predictions = np.array(predictions, dtype=np.float64)
        self.interpolator = RBFInterpolator(
            box.scaled(self.points), self.predictions, kernel="thin_plate_spline", degree=1,
        )

    def __call__(self, z: FloatArray) -> FloatArray:
        """Predictions of every reading at each point of ``z`` (rows)."""
        return np.asarray(self.interpolator(self.box.scaled(z)), dtype=np.float64)
