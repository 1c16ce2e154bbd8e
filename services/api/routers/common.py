"""OpenAPI descriptions of the error responses, shared by the routers."""

from typing import Any

from schemas.api import ErrorBody

ERROR = {"model": ErrorBody}


def errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` of a route: the error body for each status."""
    described = {
        401: "No API key.",
        403: "Wrong API key, or mutations disabled.",
        404: "Unknown line, track or lubricator.",
        409: "The twin refused the command, or the job is not in a state that allows it.",
        413: "Request body too large.",
        422: "Invalid request; the fields say which part and why.",
        429: "Too many what-ifs or optimisations running or queued, or wrong API keys from "
        "this client: wait Retry-After.",
        503: "The twin is not ready, did not answer in time, or the what-if ran out of time.",
    }
    return {s: {**ERROR, "description": described[s]} for s in statuses}
