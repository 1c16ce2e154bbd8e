"""What a what-if starts from (``StateCopy``) and what one track did over it (``HorizonRun``)."""

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from schemas.lubricator import Lubricator
from twin.results import RunResults
from twin.summary import GreaseBalance, ZoneBalance

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class StateCopy:
    """The live state a what-if starts from: its exact snapshot and where it stands."""

    seq: int
    watermark_ns: int
    snapshot: bytes


@dataclass
class HorizonRun:
    """What one track did over a horizon: the run's sums and the state at its end.

    End fields per rail in track chainage order: published mu (-), lubricant (mg), top-of-rail
    mu (``end_adhesion_mu``, -); reservoir levels in kg; the lubricators' settings the run used.
    """

    results: RunResults
    end_mu: dict[str, FloatArray]
    end_rail_mg: dict[str, FloatArray]
    end_adhesion_mu: dict[str, FloatArray]
    reservoir_kg: dict[str, float]
    settings: dict[str, Lubricator]
    balance: GreaseBalance  # the track's over the horizon (twin.summary.track_balance)
    zones: list[ZoneBalance] = field(default_factory=list)  # its zones' over the horizon
    tor_balance: GreaseBalance | None = None  # the same of the top of rail (interface=...)
    tor_zones: list[ZoneBalance] = field(default_factory=list)  # its top-of-rail zones'
    end_member_mu: dict[str, FloatArray] | None = None
    """With the ensemble on, per rail every member's published mu at the end (members x n)."""
    end_member_tor_mu: dict[str, FloatArray] | None = None
    """With the members' top of rail on, per rail every member's adhesion mu at the end."""

    @property
    def passages(self) -> int:
        """Passages run."""
        return sum(t.passages for t in self.results.tracks.values())

