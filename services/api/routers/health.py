"""Liveness, readiness and version."""

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from schemas.api import HealthPublic, ReadyPublic, VersionPublic
from services.api.deps import ServiceDep

router = APIRouter(tags=["service"])


@router.get("/health", response_model=HealthPublic, summary="Liveness")
def health() -> HealthPublic:
    """The process answers (says nothing about the twin; see ``/ready``)."""
    return HealthPublic()


@router.get(
    "/ready",
    response_model=ReadyPublic,
    summary="Readiness",
    responses={503: {"model": ReadyPublic, "description": "Not ready yet; reason says why."}},
)
def ready(service: ServiceDep) -> JSONResponse:
    """Ready: 200 once the JIT is warmed up and the state loaded, else 503 with the reason.

    Over Zenoh (``lubtwin api``), ready also means the daemon serving the line answers. Beside
    the daemon (``lubtwin daemon --http``), a storage fault (its journal or snapshot writes
    fail, e.g. the disk is full) is a 503 too, with the reason; reads keep answering.
    """
    readiness = service.readiness()
    return JSONResponse(readiness.model_dump(), status_code=200 if readiness.ready else 503)


@router.get("/version", response_model=VersionPublic, summary="Build and version")
def version(service: ServiceDep) -> VersionPublic:
    """Package, API and library versions, the serving mode and the lines."""
    return service.version()
