"""Generate the JSON Schema files in ``schemas/json/`` from the pydantic models.

Run ``python -m schemas.generate``; a test checks the committed files are up to date.
The files are generated, never written by hand.
"""

import json
from pathlib import Path

from pydantic import BaseModel

from schemas.alarms import AlarmMessage, AlarmState
from schemas.consist import Consist
from schemas.events import (
    Ack,
    DesiredSettings,
    DispenseEvent,
    ErrorReport,
    FieldMeta,
    LubricatorCommand,
    PassageEvent,
    ReportedSettings,
    SignedCommand,
    WeatherEvent,
)
from schemas.line import LineConfig
from schemas.measurements import (
    CurveResiduals,
    EnergyAttributionReport,
    MeasurementEvent,
    Residual,
    ResidualsState,
)
from schemas.optimise import OptimiseResult
from schemas.summary import SummaryMessage

OUT_DIR = Path(__file__).resolve().parent / "json"

MODELS: dict[str, type[BaseModel]] = {
    "line_config": LineConfig,
    "consist": Consist,
    "passage_event": PassageEvent,
    "dispense_event": DispenseEvent,
    "weather_event": WeatherEvent,
    "measurement_event": MeasurementEvent,
    "residual": Residual,
    "curve_residuals": CurveResiduals,
    "residuals_state": ResidualsState,
    "energy_attribution": EnergyAttributionReport,
    "lubricator_command": LubricatorCommand,
    "signed_command": SignedCommand,
    "desired_settings": DesiredSettings,
    "reported_settings": ReportedSettings,
    "field_meta": FieldMeta,
    "ack": Ack,
    "error_report": ErrorReport,
    "summary_message": SummaryMessage,
    "alarm_message": AlarmMessage,
    "alarm_state": AlarmState,
    "optimise_result": OptimiseResult,
}


def render(model: type[BaseModel]) -> str:
    """The JSON Schema text of a model, stable for diffs."""
    return json.dumps(model.model_json_schema(), indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def main() -> None:
    """Write every schema file."""
    OUT_DIR.mkdir(exist_ok=True)
    for name, model in MODELS.items():
        (OUT_DIR / f"{name}.schema.json").write_text(render(model), encoding="utf-8")


if __name__ == "__main__":
    main()
