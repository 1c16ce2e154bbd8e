"""Dosing optimisation as a job: start, watch, cancel, and apply its proposal (needs the key)."""

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Request
from fastapi.responses import JSONResponse

from schemas.api import JOB_ID, OptimiseApplied, OptimiseJobPublic, OptimiseRequest
from services.api.deps import ApiKeyDep
from services.api.optimising import OptimiseService
from services.api.routers.common import errors

router = APIRouter(prefix="/v1/lines/{line}/optimise", tags=["optimise"])


def get_optimise(request: Request) -> OptimiseService:
    """The optimisation service the app's lifespan created."""
    service: OptimiseService = request.app.state.optimise
    return service


OptimiseDep = Annotated[OptimiseService, Depends(get_optimise)]
JobId = Annotated[str, Path(pattern=JOB_ID, description="The job's id, as POST returned it.")]


@router.post(
    "", status_code=202, response_model=OptimiseJobPublic, summary="Start an optimisation",
    responses=errors(404, 413, 422, 429, 503),
)
def start_optimisation(
    line: str, request: OptimiseRequest, optimise: OptimiseDep
) -> JSONResponse:
    """Search the least grease per day that meets the line's targets, as a job (202).

    The search runs through the what-if engine over the horizon's traffic (hours of the
    line's traffic pattern, or a recorded day the server holds) on a copy of the live state
    taken when the job starts. One job runs at a time per line; the next wait in a small
    queue (``queue_position``), more get 429 with ``Retry-After``. Watch it with GET on
    ``Location``; the proposal is never applied by itself (POST ``.../apply``).
    """
    job = optimise.start(line, request)
    return JSONResponse(
        job.model_dump(mode="json"), status_code=202,
        headers={"Location": f"/v1/lines/{line}/optimise/{job.id}"},
    )


@router.get(
    "", response_model=list[OptimiseJobPublic], summary="List optimisation jobs",
    responses=errors(404),
)
def list_optimisations(line: str, optimise: OptimiseDep) -> list[OptimiseJobPublic]:
    """The jobs the server keeps for the line, newest first, without their results."""
    return optimise.jobs(line)


@router.get(
    "/{job}", response_model=OptimiseJobPublic, summary="An optimisation job",
    responses=errors(404, 422),
)
def get_optimisation(line: str, job: JobId, optimise: OptimiseDep) -> OptimiseJobPublic:
    """Status, progress and message; once done the result: proposal against today's settings."""
    return optimise.job(line, job)


@router.delete(
    "/{job}", response_model=OptimiseJobPublic, summary="Cancel an optimisation",
    responses=errors(404, 409, 422),
)
def cancel_optimisation(line: str, job: JobId, optimise: OptimiseDep) -> OptimiseJobPublic:
    """Cancel a queued job at once, a running one at the optimiser's next check (409 if ended).

    A running job shows ``cancel_requested`` until the optimiser stops, then ``cancelled``;
    the line is then free for the next job.
    """
    return optimise.cancel(line, job)


@router.post(
    "/{job}/apply", response_model=OptimiseApplied, summary="Apply a proposal",
    responses=errors(401, 403, 404, 409, 422, 429, 503),
)
def apply_optimisation(
    line: str, job: JobId, optimise: OptimiseDep, api_key: ApiKeyDep, request: Request
) -> OptimiseApplied:
    """Send a done job's proposed settings to the units as desired settings (needs the key).

    Per lubricator whose newest desired (else reported) settings differ from the proposal, a
    command goes through the daemon's command path as a PATCH of the lubricator does: stored
    in the journal, sent to the unit, in effect once the unit reports it. The others are
    ``unchanged``. Only an explicit request applies a proposal; 409 unless the job is done.
    """
    client = request.client.host if request.client is not None else "unknown"
    return optimise.apply(line, job, api_key, client)
