"""Each line reports its own friction bounds and units: the page's colour scale reads them."""

from fastapi.testclient import TestClient

from schemas.api import LinePublic
from schemas.loading import load_line
from services.api import MemorySource, create_app
from services.core.handler import TwinHandler
from twin.line_model import LineModel
from twin.model import TwinModel


def line_with_mu_dry(line_id: str, mu_dry: float) -> LineModel:
    config = load_line("demo")
    params = config.parameters.model_copy(update={
        "transport": config.parameters.transport.model_copy(update={"mu_dry": mu_dry}),
    })
    return LineModel(config.model_copy(update={"id": line_id, "parameters": params}))


def test_a_line_with_another_mu_dry_gets_its_own_bounds() -> None:
    lines = {"demo": line_with_mu_dry("demo", 0.45), "wet": line_with_mu_dry("wet", 0.3)}
    source = MemorySource({key: TwinHandler(TwinModel(line)) for key, line in lines.items()})
    with TestClient(create_app(source)) as client:
        demo = LinePublic.model_validate(client.get("/v1/lines/demo").json())
        wet = LinePublic.model_validate(client.get("/v1/lines/wet").json())
    assert (demo.mu_lub, demo.mu_dry) == (0.127, 0.45)
    assert (wet.mu_lub, wet.mu_dry) == (0.127, 0.3)
    assert wet.units["mu"] == "-" and wet.units["lubricant"] == "mg/segment"
