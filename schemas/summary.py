"""The summary message a daemon publishes on ``lubtwin/<line>/summary`` (SPEC §3, §5).

Curves and zones are the ``twin.summary`` figures (units in their docstrings); this module
only wraps them into the message so that its JSON Schema can be generated.
"""

from typing import Literal

from pydantic import BaseModel, Field

from twin.summary import CurveSummary, ZoneSummary


class TrackSummaryReport(BaseModel):
    """One track: every curve over its outer rail, every lubricator zone."""

    curves: list[CurveSummary]
    zones: list[ZoneSummary]
    last_passage: str | None = Field(description="Event id of the newest applied passage.")


class LubricatorHealthReport(BaseModel):
    """A lubricator's reservoir and whether its reported shots match its settings."""

    reservoir_kg: float = Field(ge=0.0, description="Reservoir level (kg).")
    reservoir_source: Literal["reported", "modelled"]
    low_level: bool = Field(description="Level below the lubricator's low-level threshold.")
    expected_g: float = Field(ge=0.0, description="Grease its settings give recent trains (g).")
    reported_g: float = Field(ge=0.0, description="Grease it reported for those trains (g).")
    trains: int = Field(ge=0, description="Recent trains compared.")
    status: str = Field(description="ok, disabled, no trains yet, or what differs.")


class CountersReport(BaseModel):
    """Event counts since the state began."""

    accepted: int
    rejected: int
    duplicates: int
    passages_applied: int
    reapplied: int
    late_dispenses: int
    orphan_dispenses: int
    late_passages: int


class SummaryMessage(BaseModel):
    """``lubtwin/<line>/summary``: published after every batch of applied events."""

    line: str
    seq: int = Field(ge=0, description="Sequence number of the state described.")
    event_time_ns: int = Field(description="Event time of that state (ns UTC).")
    last_event_id: str | None
    tracks: dict[str, TrackSummaryReport]
    lubricators: dict[str, LubricatorHealthReport]
    counters: CountersReport
