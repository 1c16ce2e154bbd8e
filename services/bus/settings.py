"""How a process joins the Zenoh network: runtime settings, separate from the physics.

Read from the environment with the ``LUBTWIN_ZENOH_`` prefix and overridden by command-line
options (``services.cli.zenoh_options``).
"""

import json
from pathlib import Path
from typing import Literal

import zenoh
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class ZenohSettings(BaseSettings):
    """How to join the Zenoh network."""

    model_config = SettingsConfigDict(env_prefix="LUBTWIN_ZENOH_", extra="forbid")

    config_file: Path | None = Field(None, description="A Zenoh JSON5 config file to start from.")
    mode: Literal["peer", "client", "router"] = "peer"
    listen: tuple[str, ...] = Field((), description="Endpoints to listen on, e.g. tcp/127.0.0.1:7447.")
    connect: tuple[str, ...] = Field((), description="Endpoints to connect to.")
    reconnect_max_s: float = Field(
        4.0, ge=0.1, le=3600.0,
        description=(
            "Longest wait between tries to reach a lost connect endpoint (s); a client whose "
            "router went away retries from 1 s (or this, if less), doubling up to it. Zenoh's "
            "own default is 4 s."
        ),
    )
    multicast_scouting: bool = Field(
        True, description="Find peers by multicast (turn off in tests and on shared hosts).",
    )

    def zenoh_config(self) -> zenoh.Config:
        """The ``zenoh.Config`` these settings describe."""
        config = (
            zenoh.Config.from_file(str(self.config_file)) if self.config_file else zenoh.Config()
        )
        config.insert_json5("mode", json.dumps(self.mode))
        if self.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        max_ms = round(self.reconnect_max_s * 1000)
        config.insert_json5("connect/retry", json.dumps({
            "period_init_ms": min(1000, max_ms), "period_max_ms": max_ms,
            "period_increase_factor": 2,
        }))
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        return config
