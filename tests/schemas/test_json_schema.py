from schemas.generate import MODELS, OUT_DIR, render


def test_committed_json_schemas_are_generated_from_the_models() -> None:
    for name, model in MODELS.items():
        path = OUT_DIR / f"{name}.schema.json"
        assert path.read_text(encoding="utf-8") == render(model), (
            f"{path} is stale: run python -m schemas.generate"
        )
