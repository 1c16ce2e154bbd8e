"""The summary's ``parameters``: the assimilation's estimate of the line's parameters.

``schemas.parameter_estimate.ParameterEstimateReport`` of a model running the ensemble: per
track its members' estimate (``twin.ensemble.Ensemble.parameter_estimate``), the line's (the
tracks fused, ``Ensemble.line_estimate``) and the fragment to paste into the line config. Only
the parameters readings update (``EnsembleParameters.parameters_updated``) are listed; each
track's deterministic twin runs at its corrected values (docs/model.md section 10).
"""

from collections.abc import Sequence
from typing import Any

from twin.ensemble import ParameterEstimate, parameters_fragment
from twin.model import TwinModel


def _listed(estimates: dict[str, ParameterEstimate], names: Sequence[str]) -> dict[str, ParameterEstimate]:
    return {n: e for n, e in estimates.items() if n in names}


def parameter_report(model: TwinModel) -> dict[str, Any] | None:
    """The report of ``model``'s ensemble (JSON form); None with the ensemble off."""
    ensemble = model.ensemble
    if ensemble is None:
        return None
    names = list(ensemble.params.parameters_updated)
    line = _listed(ensemble.line_estimate(), names)
    return {
        "members": ensemble.size,
        "updated": names,
        "tracks": {
            track: {n: e.to_json() for n, e in _listed(ensemble.parameter_estimate(track), names).items()}
            for track in ensemble.track_normals
        },
        "line": {n: e.to_json() for n, e in line.items()},
        "fragment": parameters_fragment(line),
    }
