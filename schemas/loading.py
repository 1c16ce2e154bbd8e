"""Loading config files, with errors that name the file, the field and what was expected."""

import os
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from schemas.consist import Consist
from schemas.line import LineConfig

CONFIG_DIR = Path(
    os.environ.get("LUBTWIN_CONFIG_DIR", Path(__file__).resolve().parent.parent / "configs")
)
"""The configs shipped with the project: ``configs/`` at the repository root, or
``$LUBTWIN_CONFIG_DIR`` (an installed package has no repository beside it)."""


class ConfigError(ValueError):
    """A config file that cannot be used; the message says where and why."""


def resolve_line_path(name_or_path: str | Path) -> Path:
    """A line config by path, or by name of a file in ``configs/lines/`` (``demo``)."""
    path = Path(name_or_path)
    if path.suffix in {".yaml", ".yml", ".json"} or path.exists():
        return path
    candidate = CONFIG_DIR / "lines" / f"{name_or_path}.yaml"
    if candidate.exists():
        return candidate
    known = sorted(p.stem for p in (CONFIG_DIR / "lines").glob("*.yaml"))
    raise ConfigError(f"no line config {str(name_or_path)!r}: give a file path or one of {known}")


def load_line(name_or_path: str | Path) -> LineConfig:
    """Load and validate a line config; consists may be given as paths relative to it."""
    path = resolve_line_path(name_or_path)
    raw = _read_mapping(path)
    consists = raw.get("consists", [])
    if isinstance(consists, list):
        raw["consists"] = [
            _load_consist_raw(path.parent / item) if isinstance(item, str) else item
            for item in consists
        ]
    try:
        return LineConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(_describe(path, exc)) from None


def load_consist(path: Path) -> Consist:
    """Load and validate one consist file."""
    try:
        return Consist.model_validate(_read_mapping(path))
    except ValidationError as exc:
        raise ConfigError(_describe(path, exc)) from None


def _load_consist_raw(path: Path) -> dict[str, Any]:
    # Validate the consist on its own first so that an error names the consist's own file.
    return load_consist(path).model_dump()


def _read_mapping(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config file ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of fields at the top, got {type(data).__name__}")
    return data


def _describe(path: Path, exc: ValidationError) -> str:
    lines = [f"{path}: {exc.error_count()} invalid field(s)"]
    for error in exc.errors():
        where = ".".join(str(part) for part in error["loc"]) or "(top level)"
        got = error.get("input")
        shown = repr(got) if not isinstance(got, dict | list) else type(got).__name__
        if len(shown) > 80:
            shown = shown[:77] + "..."
        lines.append(f"  {where}: {error['msg']} (got {shown})")
    return "\n".join(lines)
