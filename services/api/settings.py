"""Runtime settings of the REST API (``LUBTWIN_API_...``), separate from the physics.

The API key that authorises mutations is the daemon's configured command key,
``LUBTWIN_COMMAND_KEY``; there is no built-in default, and without one mutations are refused.
In-process the API uses the daemon's key; an API process (``lubtwin api``) reads its own
environment and must be given the same key as the daemon.
"""

from pathlib import Path

from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from schemas.events import KEY_ID
from schemas.loading import CONFIG_DIR
from services.bus.auth import CommandKey


class ApiSettings(BaseSettings):
    """Limits and timeouts of the REST API."""

    model_config = SettingsConfigDict(
        env_prefix="LUBTWIN_API_", extra="forbid", populate_by_name=True,
        hide_input_in_errors=True,  # a refused key is never echoed
    )

    whatif_max_passages: int = Field(
        5000, ge=1, le=1_000_000, description="Most passages one what-if may run.",
    )
    whatif_time_budget_s: float = Field(
        20.0, gt=0.0, le=600.0, description="Time one what-if may take, queueing included (s).",
    )
    whatif_concurrency: int = Field(2, ge=1, le=64, description="What-ifs running at once.")
    whatif_per_client: int = Field(
        2, ge=1, le=1000,
        description="What-ifs one client (address) may have running or waiting; more get 429.",
    )
    whatif_queue: int = Field(
        8, ge=0, le=10_000, description="What-ifs waiting beyond those running; more get 429.",
    )
    whatif_state_max_age_s: float = Field(
        5.0, ge=0.0, le=3600.0,
        description="How long a copy of the live state is reused by later what-ifs (s); under "
        "a stream of events this keeps the cached baseline useful. 0: a fresh copy every time.",
    )
    whatif_cache_entries: int = Field(
        32, ge=1, le=10_000, description="Baselines (per state, horizon and track) kept.",
    )
    optimise_queue: int = Field(
        2, ge=0, le=100,
        description="Optimisations waiting per line beyond the one running; more get 429.",
    )
    optimise_keep_jobs: int = Field(
        20, ge=1, le=10_000, description="Finished optimisation jobs kept per line.",
    )
    optimise_keep_s: float = Field(
        3600.0, gt=0.0, le=604_800.0,
        description="How long a finished optimisation job (and its result) is kept (s).",
    )
    optimise_max_hours: float = Field(
        48.0, gt=0.0, le=336.0, description="Longest optimisation horizon (h of traffic).",
    )
    optimise_days_dir: Path = Field(
        CONFIG_DIR / "days",
        description="Where the recorded days an optimisation may name are (`<day>.mcap`).",
    )
    optimise_time_budget_s: float = Field(
        900.0, gt=0.0, le=86_400.0,
        description="Time one optimisation may run (s); past it, it is stopped and fails.",
    )
    optimise_processes: int = Field(
        2, ge=1, le=64,
        description="Worker processes one optimisation uses (the optimiser's jobs).",
    )
    max_body_bytes: int = Field(
        2_000_000, ge=1024, le=1_000_000_000, description="Largest request body accepted (bytes).",
    )
    zenoh_timeout_s: float = Field(
        5.0, gt=0.0, le=120.0, description="How long to wait for the daemon over Zenoh (s).",
    )
    command_timeout_s: float = Field(
        35.0, gt=0.0, le=600.0, description="How long to wait for a command's answer (s).",
    )
    command_key: CommandKey = Field(
        None,
        validation_alias=AliasChoices("command_key", "LUBTWIN_COMMAND_KEY"),
        description="API key of mutations: the daemon's command key (LUBTWIN_COMMAND_KEY).",
    )
    command_key_id: str = Field(
        "default", pattern=KEY_ID,
        validation_alias=AliasChoices("command_key_id", "LUBTWIN_COMMAND_KEY_ID"),
        description="Key id (kid) the API signs its commands to the daemon under "
        "(LUBTWIN_COMMAND_KEY_ID); the daemon's keyring must hold this id with the key.",
    )
    reorder_window_s: float = Field(
        120.0, ge=0.0, le=86_400.0,
        validation_alias=AliasChoices("reorder_window_s", "LUBTWIN_REORDER_WINDOW_S"),
        description="The daemon's reorder window, for what-if copies read over Zenoh (s).",
    )
    live_max_streams: int = Field(
        64, ge=1, le=10_000,
        description="Live streams (GET /v1/lines/{line}/live) open at once; more get 429.",
    )
    audit_entries: int = Field(
        1000, ge=1, le=1_000_000,
        description="Commands kept per line in the audit trail (GET /v1/lines/{line}/audit).",
    )
    key_fail_delay_s: float = Field(
        1.0, gt=0.0, le=60.0,
        description="Wait after a client's first wrong API key before its next is compared "
        "(s); doubled per further wrong key.",
    )
    key_fail_max_delay_s: float = Field(
        300.0, gt=0.0, le=86_400.0,
        description="Longest wait after wrong API keys (s); a client idle this long past its "
        "wait is forgiven.",
    )
    allowed_hosts: tuple[str, ...] = Field(
        (), max_length=64,
        description="Host names (or addresses) the Host header may name, beyond the loopback "
        "names and the address a request arrived on; '*' allows any (no DNS-rebinding guard).",
    )
    http_limit_concurrency: int = Field(
        256, ge=8, le=100_000,
        description="Connections and requests served at once; beyond, uvicorn answers 503.",
    )
    http_keep_alive_s: int = Field(
        5, ge=1, le=300, description="How long an idle keep-alive connection stays (s).",
    )
    http_max_header_bytes: int = Field(
        16_384, ge=1024, le=1_048_576,
        description="Largest incomplete HTTP event (request line and headers) uvicorn buffers "
        "(bytes); a slow or huge header is dropped beyond it.",
    )
    dispense_wait_s: float | None = Field(
        None, ge=0.0, le=86_400.0,
        validation_alias=AliasChoices("dispense_wait_s", "LUBTWIN_DISPENSE_WAIT_S"),
        description="The daemon's dispense wait, for what-if copies read over Zenoh (s; "
        "default: the line's own, as the daemon's default).",
    )
