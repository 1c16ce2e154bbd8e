"""The README and docs/ stand on their own: no pointers outside the repository, links that
resolve, and example payloads the schemas and the twin accept."""

import json
import re
from pathlib import Path
from typing import Any

import pytest

from schemas.generate import MODELS
from schemas.loading import load_line
from services.core.handler import TwinHandler
from twin.line_model import LineModel
from twin.model import TwinModel

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
EXAMPLE = re.compile(r"<!-- example: (\w+) -->\n```json\n(.*?)\n```", re.S)
KIND = {"passage_event": "passage", "dispense_event": "dispense", "lubricator_command": "command",
        "reported_settings": "report", "weather_event": "weather",
        "measurement_event": "measurement"}


@pytest.mark.parametrize("path", [README, *DOCS], ids=lambda p: p.name)
def test_no_pointer_outside_the_repository(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    for outside in ("../shared", "SPEC.md", "seeds/", "/work/"):
        assert outside not in text, f"{path.name} points outside the repository: {outside!r}"
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        resolved = (path.parent / target).resolve()
        assert resolved.is_relative_to(ROOT), f"{path.name} links outside: {target}"
        assert resolved.exists(), f"{path.name} links to missing {target}"


def examples() -> list[tuple[str, dict[str, Any]]]:
    found = [(name, json.loads(body)) for name, body in EXAMPLE.findall(README.read_text())]
    assert {name for name, _ in found} >= set(KIND), "README lost an example payload"
    return found


def test_readme_examples_match_the_models_and_the_generated_schemas() -> None:
    for name, body in examples():
        MODELS[name].model_validate_json(json.dumps(body))  # strict: no coercion, no extras
        schema = json.loads((ROOT / "schemas" / "json" / f"{name}.schema.json").read_text())
        if "discriminator" in schema:  # a union on kind (measurements): the kind's own schema
            ref = schema["discriminator"]["mapping"][body["kind"]].rsplit("/", 1)[-1]
            schema = schema["$defs"][ref]
        assert set(body) <= set(schema["properties"]), (name, set(body) - set(schema["properties"]))
        assert set(schema.get("required", [])) <= set(body), name


def test_the_demo_twin_takes_the_readme_examples_in_order() -> None:
    """The dispense, the passage it belongs to, the command, the unit's report of it."""
    handler = TwinHandler(TwinModel(LineModel(load_line("demo"))))
    for name, body in examples():
        out = handler.handle_raw(KIND[name], json.dumps(body).encode())
        assert out.errors == [] and out.accepted, (name, out.errors)
        if name == "lubricator_command":  # desired only, until the unit reports it
            assert handler.model.settings["T1-C4-1"].controller.pulses == 2  # type: ignore[union-attr]
    assert handler.counters.passages_applied == 1 and handler.counters.accepted == len(examples())
    # two pulses of 1.4 cm³ at 0.9 g/cm³ went onto the rail; some of it the train consumed
    # (T1-C4-1 is the curve-4 top-of-rail unit: its shot is on the top of rail, issue 12)
    on_rails_mg = handler.model.total_on_rails_mg() + handler.model.total_tor_mg()
    assert 0.0 < on_rails_mg <= 2 * 1.4 * 0.9 * 1000.0
    assert handler.model.reservoir_g["T1-C4-1"] == pytest.approx(24_100.0)  # as reported
    settings = handler.model.settings["T1-C4-1"].controller
    assert (settings.type, settings.pulses, settings.every_n_trains) == ("pulses", 3, 2)
