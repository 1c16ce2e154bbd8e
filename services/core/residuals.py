"""Residuals of field readings against the twin, and their aggregates per curve (issue 13).

A residual is ``measured - predicted`` for one reading (``schemas.measurements.Residual``;
the prediction is the state as of the reading's event time, ``twin.observation``). The store
keeps the newest ``MAX_RESIDUALS`` per line (by event time, then id) and, per track, curve,
interface and quantity, the aggregates of the residuals kept: count, bias (mean residual),
RMS, and the newest reading. A residual computed again (a roll-back re-applied its reading)
replaces the earlier one; aggregates are always computed from the kept residuals with
``math.fsum``, so they are exact and do not depend on the order residuals came in — a
restored store (``to_meta``/``from_meta``) gives the same aggregates bit for bit.
"""

import math
from collections.abc import Iterable
from typing import Any

from schemas.measurements import CurveResiduals, Residual

MAX_RESIDUALS = 10_000
"""Most residuals kept per line (the newest in event time). Assumption: a year of a field
team's readings on a line is some hundreds to a few thousand."""

GroupKey = tuple[str, str, str, str]
"""(track, curve, interface, quantity) of an aggregate."""


def group_of(residual: Residual) -> GroupKey:
    """The aggregate a residual counts in."""
    return (residual.track, residual.curve, residual.interface, residual.quantity)


def _age(residual: Residual) -> tuple[int, str]:
    return (residual.time_ns, residual.event_id)


def aggregate(residuals: Iterable[Residual]) -> CurveResiduals:
    """Count, bias, RMS and newest reading of some residuals (at least one)."""
    kept = sorted(residuals, key=_age)
    values = [r.residual for r in kept]
    n = len(values)
    last = kept[-1]
    return CurveResiduals(
        count=n,
        bias=math.fsum(values) / n,
        rms=math.sqrt(math.fsum(v * v for v in values) / n),
        last_time_ns=last.time_ns,
        last_measured=last.measured,
        last_predicted=last.predicted,
    )


class ResidualStore:
    """The kept residuals of a line (by event id) and their aggregates (module docstring)."""

    def __init__(self, limit: int = MAX_RESIDUALS) -> None:
        self.limit = limit
        self.residuals: dict[str, Residual] = {}
        self.aggregates: dict[GroupKey, CurveResiduals] = {}

    def __len__(self) -> int:
        return len(self.residuals)

    def record(self, residual: Residual) -> bool:
        """Keep a residual (replacing one of the same reading); False if nothing changed.

        A re-computed residual equal in value to the kept one (measured, sigma, predicted)
        is no change: the kept one stays, with its ``seq``.
        """
        old = self.residuals.get(residual.event_id)
        if old is not None and (old.measured, old.sigma, old.predicted) == (
            residual.measured, residual.sigma, residual.predicted
        ):
            return False
        self.residuals[residual.event_id] = residual
        touched = {group_of(residual)} | ({group_of(old)} if old is not None else set())
        if len(self.residuals) > self.limit:
            oldest = min(self.residuals.values(), key=_age)
            del self.residuals[oldest.event_id]
            touched.add(group_of(oldest))
        self._recompute(touched)
        return residual.event_id in self.residuals

    def _recompute(self, groups: set[GroupKey]) -> None:
        members: dict[GroupKey, list[Residual]] = {g: [] for g in groups}
        for r in self.residuals.values():
            group = group_of(r)
            if group in members:
                members[group].append(r)
        for group, kept in members.items():
            if kept:
                self.aggregates[group] = aggregate(kept)
            else:
                self.aggregates.pop(group, None)

    def newest(self, count: int, track: str | None = None) -> list[Residual]:
        """The newest ``count`` residuals in event time (of ``track``), newest first."""
        chosen = [r for r in self.residuals.values() if track is None or r.track == track]
        return sorted(chosen, key=_age, reverse=True)[:count]

    def by_curve(self) -> dict[str, dict[str, dict[str, CurveResiduals]]]:
        """Aggregates as track -> curve -> ``<interface>/<quantity>`` -> figures."""
        out: dict[str, dict[str, dict[str, CurveResiduals]]] = {}
        for (track, curve, interface, quantity), figures in sorted(self.aggregates.items()):
            out.setdefault(track, {}).setdefault(curve, {})[f"{interface}/{quantity}"] = figures
        return out

    def to_meta(self) -> list[dict[str, Any]]:
        """The kept residuals as JSON objects, by event time (floats round-trip exactly)."""
        return [r.model_dump(mode="json") for r in sorted(self.residuals.values(), key=_age)]

    @classmethod
    def from_meta(cls, rows: list[dict[str, Any]] | None, limit: int = MAX_RESIDUALS) -> "ResidualStore":
        """The store of ``to_meta``'s rows; aggregates recomputed from them (exactly)."""
        store = cls(limit)
        for row in rows or []:
            residual = Residual.model_validate(row)
            store.residuals[residual.event_id] = residual
        store._recompute({group_of(r) for r in store.residuals.values()})
        return store
