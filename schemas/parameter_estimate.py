"""The assimilation's current estimate of the line's parameters (issue 13 item 4).

With the ensemble on, every reading also updates its track's members' parameters, slowly
(``twin.assimilation``, docs/model.md section 10). ``ParameterEstimateReport`` is what the
summary (``parameters``) and ``GET /v1/lines/{line}/parameters`` publish: per track and for
the line (the tracks fused), each updated parameter's value, std and 95 % interval in the
parameter's unit (calibrate's ``calibration.json`` form) beside the configured value, and a
``parameters:`` fragment to paste into the line config.
"""

from typing import Any

from pydantic import BaseModel, Field


class ParameterValue(BaseModel):
    """One parameter's estimate in its unit (k_consume_mg_per_j: mg/J; c_per_mg: m/mg; others -)."""

    value: float = Field(description="At the members' mean normal (log or logit space).")
    std: float = Field(ge=0.0, description="By the delta method from the members' spread.")
    low: float = Field(description="At the mean normal - 1.96 sd.")
    high: float = Field(description="At the mean normal + 1.96 sd.")
    prior: float = Field(description="The line config's value.")


class ParameterEstimateReport(BaseModel):
    """The members' parameter estimate of a line: per track, fused, and a fragment."""

    members: int = Field(ge=0, description="Ensemble members.")
    updated: list[str] = Field(description="The parameters readings update.")
    tracks: dict[str, dict[str, ParameterValue]] = Field(
        description="Per track the members' estimate of each updated parameter.",
    )
    line: dict[str, ParameterValue] = Field(
        description="The tracks fused as independent evidence over the common prior.",
    )
    fragment: dict[str, Any] = Field(
        description="The line estimate as a line config 'parameters:' block (calibrate's "
        "parameters.yaml form): pasted, it becomes every track's prior.",
    )
