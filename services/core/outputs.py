"""What the handler gives out: published fields, the outputs of one message, its counters."""

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from schemas.events import Ack, DesiredSettings, ErrorReport
from schemas.measurements import EnergyAttributionReport, Residual
from twin.geometry import RAILS
from twin.line_model import ContactSpans
from twin.model import TwinModel


@dataclass
class FieldUpdate:
    """A rail's fields after a state change.

    Gauge-face mu (-) and lubricant (mg per segment), top-of-rail mu (``adhesion_mu``, -).

    ``contact_spans``: where a flange touches the rail (``LineModel.contact_spans``),
    ``[first, end)`` segment ranges; published with the gauge-face quantities (the tread's
    contact, of the adhesion field, is the whole rail).
    """

    track: str
    rail: str
    seq: int
    event_time_ns: int
    mu: npt.NDArray[np.float32]
    lubricant_mg: npt.NDArray[np.float32]
    contact_spans: ContactSpans
    adhesion_mu: npt.NDArray[np.float32]
    mu_spread: npt.NDArray[np.float32] | None = None
    """p10, p50, p90 of the ensemble members' gauge-face mu (3 x segments, -;
    ``twin.ensemble.Ensemble.spread``); None with the ensemble off."""
    adhesion_spread: npt.NDArray[np.float32] | None = None
    """p10, p50, p90 of the members' top-of-rail (adhesion) mu (3 x segments, -;
    ``twin.ensemble.Ensemble.tor_spread``); None with the ensemble or its top of rail off."""


def track_fields(
    model: TwinModel, track: str, seq: int, event_time_ns: int, *, spread: bool = True
) -> list[FieldUpdate]:
    """Both rails' fields of a track as they are now, stamped with ``seq`` and event time (ns).

    ``spread``: with the ensemble's p10/p50/p90 of mu (which brings the members up to date,
    ``twin.ensemble.Ensemble.flush``); without it the members' work may still wait.
    """
    return [
        FieldUpdate(
            track=track,
            rail=rail,
            seq=seq,
            event_time_ns=event_time_ns,
            mu=model.mu_field(track, rail).astype("<f4"),
            lubricant_mg=model.rail_mg(track, rail).astype("<f4"),
            contact_spans=model.line.contact_spans(track, rail),
            adhesion_mu=model.adhesion_field(track, rail).astype("<f4"),
            mu_spread=None if model.ensemble is None or not spread
            else model.ensemble.spread(track, rail, model.wet(track)).astype("<f4"),
            adhesion_spread=adhesion_spread(model, track, rail) if spread else None,
        )
        for rail in RAILS
    ]


def adhesion_spread(model: TwinModel, track: str, rail: str) -> npt.NDArray[np.float32] | None:
    """The members' p10/p50/p90 of adhesion mu (float32), or None without members' top of rail."""
    found = None if model.ensemble is None else model.ensemble.tor_spread(track, rail)
    return None if found is None else found.astype("<f4")


@dataclass
class Outputs:
    """What one handled message produced."""

    fields: list[FieldUpdate] = field(default_factory=list)
    acks: list[Ack] = field(default_factory=list)
    errors: list[ErrorReport] = field(default_factory=list)
    desired: list[DesiredSettings] = field(default_factory=list)  # to send the units
    residuals: list[Residual] = field(default_factory=list)  # new or changed, of field readings
    energy: list[EnergyAttributionReport] = field(default_factory=list)  # of energy readings
    changed_tracks: set[str] = field(default_factory=set)
    accepted: bool = False
    duplicate: bool = False


@dataclass
class Counters:
    """Event counts since the state began."""

    accepted: int = 0
    rejected: int = 0
    duplicates: int = 0
    passages_applied: int = 0
    reapplied: int = 0
    late_dispenses: int = 0
    orphan_dispenses: int = 0
    late_passages: int = 0
    # field readings older than the roll-back window: predicted at their event time from the
    # reading horizon, or beyond it from the newest state (as_of "arrival")
    readings_from_horizon: int = 0
    readings_as_of_arrival: int = 0
    # ... of which, with the ensemble on, left out of the assimilation (handler._correct_at_arrival)
    readings_not_assimilated: int = 0
