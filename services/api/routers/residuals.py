"""Field readings against the twin: per-curve residual aggregates and the newest residuals."""

from typing import Annotated, Literal

from fastapi import APIRouter, Query

from schemas.api import MAX_RESIDUALS_LIMIT, ResidualsPublic
from schemas.lubricator import RailSide
from services.api.deps import ServiceDep
from services.api.routers.common import errors

router = APIRouter(prefix="/v1/lines/{line}", tags=["residuals"])

DEFAULT_LIMIT = 100
"""Residuals listed when the request names no ``limit``."""


@router.get(
    "/residuals", response_model=ResidualsPublic, summary="Residuals of field readings",
    responses=errors(404, 422, 503),
)
def get_residuals(
    line: str,
    service: ServiceDep,
    track: Annotated[str | None, Query(min_length=1, max_length=64, description="Only this track.")] = None,
    rail: Annotated[RailSide | None, Query(description="Only this rail (the residual list).")] = None,
    curve: Annotated[
        str | None, Query(min_length=1, max_length=64, description="Only this curve id, or 'tangent'.")
    ] = None,
    interface: Annotated[
        Literal["gauge_face", "top_of_rail"] | None, Query(description="Only this interface.")
    ] = None,
    limit: Annotated[
        int, Query(ge=1, le=MAX_RESIDUALS_LIMIT, description="Newest residuals listed, at most.")
    ] = DEFAULT_LIMIT,
) -> ResidualsPublic:
    """Each field reading (``lubtwin/<line>/events/measurement``) against the twin.

    A residual is ``measured - predicted``, the prediction being the twin's state as of the
    reading's event time at its place; ``normalised`` divides it by the reading's sigma.
    ``curves``: per track, curve (``tangent`` off every curve), interface and quantity, the
    count, bias (mean residual), RMS and the newest reading, over the residuals the twin
    keeps (the summary's ``residuals``). ``residuals``: the newest ``limit`` that pass the
    filters, newest first in event time; with a rail, curve or interface filter they are
    taken from the twin's newest 1000 (of the track).
    """
    return service.residuals(line, track, rail, curve, interface, limit)
