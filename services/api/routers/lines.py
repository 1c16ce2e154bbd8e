"""The served lines."""

from fastapi import APIRouter

from schemas.api import LinePublic
from services.api.deps import ServiceDep
from services.api.routers.common import errors

router = APIRouter(prefix="/v1/lines", tags=["lines"])


@router.get("", response_model=list[LinePublic], summary="List lines", responses=errors(503))
def list_lines(service: ServiceDep) -> list[LinePublic]:
    """Every line this API serves: tracks, curves, lubricators and the state's position."""
    return service.lines()


@router.get("/{line}", response_model=LinePublic, summary="One line", responses=errors(404, 503))
def get_line(line: str, service: ServiceDep) -> LinePublic:
    """A line: tracks, curves, lubricators and the state's sequence number and watermark."""
    return service.line(line)
