"""Shared building blocks of the config models."""

from pydantic import BaseModel, ConfigDict


class ConfigModel(BaseModel):
    """Base of every config model: unknown keys are errors, values are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)
