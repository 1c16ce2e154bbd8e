"""The assimilation's estimate of the line's parameters (issue 13 item 4)."""

from fastapi import APIRouter

from schemas.parameter_estimate import ParameterEstimateReport
from services.api.deps import ServiceDep
from services.api.routers.common import errors

router = APIRouter(prefix="/v1/lines/{line}", tags=["parameters"])


@router.get(
    "/parameters", response_model=ParameterEstimateReport,
    summary="The assimilation's parameter estimate", responses=errors(404, 503),
)
def get_parameters(line: str, service: ServiceDep) -> ParameterEstimateReport:
    """What the ensemble's members, updated by every field reading, say of the parameters.

    Per track and for the line (the tracks fused): each updated parameter's value, std and
    95 % interval beside the config's value (``prior``), and ``fragment``, a ``parameters:``
    block to paste into the line config. Each track's published deterministic field already
    runs at its corrected values (docs/model.md section 10). 404 without an ensemble.
    """
    return service.parameters(line)
