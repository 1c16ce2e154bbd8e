"""Runtime settings of the daemon (paths, windows, journal): separate from the physics parameters.

Read from the environment with the ``LUBTWIN_`` prefix (``LUBTWIN_STATE_DIR=...``) and
overridden by command-line options.
"""

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from schemas.alarms import AlarmThresholds
from schemas.events import KEY_ID
from schemas.parameters import MAX_ENSEMBLE_MEMBERS
from services.bus.auth import CommandKey
from services.bus.settings import ZenohSettings
from services.core.device import CONFIRM_TIMEOUT_S
from services.core.history import CHECKPOINT_EVERY, DEDUPE_HORIZON_S, MAX_CHECKPOINT_EVERY
from services.core.reading_horizon import READING_HORIZON_S
from services.daemon.journal import COMPACT_MAX_ROWS

STANDBY_MAX_MESSAGE_BYTES = 256 << 20
"""The largest message a standby daemon takes (bytes): the leader's exact state, which it
loads at start and on a gap (``state/snapshot``), is one message; the daemon's own limit
(``DAEMON_MAX_MESSAGE_BYTES``, 1 MiB) dropped it once a state grew past it (the reading
horizon makes a day's demo state 7 MB, the ensemble's members more). An engineering bound,
not a measurement: four times the packed state of a demo line after two days with 16 members
(``benchmarks/daemon.py`` prints the snapshot size), room for a longer line."""


class DaemonSettings(BaseSettings):
    """Settings of the twin daemon."""

    model_config = SettingsConfigDict(
        env_prefix="LUBTWIN_", extra="forbid", hide_input_in_errors=True  # a weak key unshown
    )

    state_dir: Path = Field(Path("state"), description="Where the journal and snapshots live.")
    zenoh: ZenohSettings = ZenohSettings()
    reorder_window_s: float = Field(
        120.0, ge=0.0, le=86_400.0,
        description="Event time within which late events are put in their place (s).",
    )
    dispense_wait_s: float | None = Field(
        None, ge=0.0, le=86_400.0,
        description="Event time a dispense waits for its train's passage (s). Default: the "
        "line's own, 1800 s or twice its longest nominal run time, whichever is longer "
        "(services.core.dispense_wait).",
    )
    dedupe_horizon_s: float = Field(
        DEDUPE_HORIZON_S, ge=60.0, le=366 * 86_400.0,
        description="Event time behind the watermark an accepted event's id is remembered, so a "
        "re-send is recognised as a duplicate (s). Default 7 days: longer than any plausible "
        "re-send (a wayside unit storing through a long weekend's outage); older ids expire.",
    )
    ensemble_members: int | None = Field(
        None, ge=0, le=MAX_ENSEMBLE_MEMBERS,
        description="Assimilation ensemble members of every line (twin.ensemble; 0: off, "
        "readings then only get residuals). None: the line config's parameters.ensemble."
        "members where it sets one, else DAEMON_ENSEMBLE_MEMBERS (0: off).",
    )
    checkpoint_every: int = Field(
        CHECKPOINT_EVERY, ge=1, le=MAX_CHECKPOINT_EVERY,
        description="Keep a track's full state for roll-back every this many history items "
        "(an engineering choice, services.core.history.CHECKPOINT_EVERY): the history's memory "
        "is about 1/K of a pre-state per item, a late event re-applies at most K - 1 items "
        "more. Every value gives the same result; 1 keeps a state on every item.",
    )
    contact_cache_mb: float | None = Field(
        None, ge=0.0, le=1_000_000.0,
        description="Cap of each line's cached off-nominal contact bins (MiB; "
        "twin.contact_cache, default 64). A miss re-estimates the bin, identically: the cap "
        "trades memory for CPU, never a result. None: the default.",
    )
    reading_horizon_s: float = Field(
        READING_HORIZON_S, ge=0.0, le=30 * 86_400.0,
        description="Event time behind the watermark within which a late field reading is "
        "predicted from the state as of its time (s; services.core.reading_horizon). Default "
        "48 h: a campaign imported the same day or the next. Older: from the newest state, "
        "marked as_of 'arrival' and counted. 0 keeps no horizon.",
    )
    confirm_timeout_s: float = Field(
        CONFIRM_TIMEOUT_S, ge=1.0, le=7 * 86_400.0,
        description="Event time a desired lubricator setting may wait for its unit's report "
        "before the lubricator is flagged unconfirmed (s). Default 900 s, an assumption: a "
        "unit on a mobile link applies a setting within minutes.",
    )
    max_future_skew_s: float | None = Field(
        3600.0, ge=1.0, le=366 * 86_400.0,
        description="Refuse an event timed more than this ahead of the daemon's wall clock (s); "
        "the refusal goes to errors, nothing is journaled. One event far ahead would move the "
        "watermark there for good. Default 1 h (clock error of a wayside unit, an assumption); "
        "unset: no check.",
    )
    max_past_age_s: float | None = Field(
        None, ge=60.0, le=36_600 * 86_400.0,
        description="Refuse an event timed more than this behind the daemon's wall clock (s), "
        "e.g. 604800 (7 days). Unset by default: a recorded day replayed onto the bus "
        "(lubtwin replay --bus) is old by design.",
    )
    queue_max: int = Field(
        10_000, ge=1, le=10_000_000,
        description="Messages the inbound queue holds at most. A callback finding it full "
        "waits up to queue_block_s for room, then drops the message (counted in /metrics as "
        "lubtwin_inbound_dropped_total and logged).",
    )
    queue_block_s: float = Field(
        0.5, ge=0.0, le=60.0,
        description="How long a bus callback waits for room in a full inbound queue (s) "
        "before it drops the message: brief back-pressure on the sender's link.",
    )
    snapshot_every: int = Field(
        1000, ge=1, le=10_000_000, description="Accepted events between snapshots.",
    )
    snapshots_keep: int = Field(
        3, ge=1, le=1000,
        description="Snapshots kept per line. The journal is kept back to the oldest of them, "
        "so each is a fallback with the journal after it; 3 survives two bad newest ones.",
    )
    accept_old_model: bool = Field(
        False,
        description="Start from a saved state (snapshot, --from-mcap start state) written by "
        "an older model version, running it on under this one; refused otherwise. The "
        "journal's events are taken by any model.",
    )
    compact_journal: bool = Field(
        True,
        description="At each snapshot, delete the journal entries and snapshots older than "
        "the oldest kept snapshot and return freed pages; off keeps every event forever.",
    )
    compact_max_rows: int = Field(
        COMPACT_MAX_ROWS, ge=1, le=100_000_000,
        description="Journal entries (and free pages) one compaction removes at most, so a "
        "snapshot never stalls the worker long; what is left goes at the next snapshot.",
    )
    log_keep_days: int | None = Field(
        None, ge=1, le=36_600,
        description="Keep this many service days of MCAP day logs per line, counted back from "
        "the newest day file (event time); unset keeps every day.",
    )
    log_max_mb: float | None = Field(
        None, gt=0.0, le=10_000_000.0,
        description="Keep a line's MCAP day logs under this total size (MB, 10^6 bytes), "
        "removing the oldest files first, never the one being written; unset: no bound. "
        "A day of the demo line is about 6 MB.",
    )
    command_key: CommandKey = Field(
        None, description="Key that authorises commands; without one, commands are refused.",
    )
    command_key_id: str = Field(
        "default", pattern=KEY_ID,
        description="Key id (kid) under which command_key verifies signed commands.",
    )
    command_keyring: Path | None = Field(
        None,
        description="YAML file of further command keys by id ('kid: key'), re-read when it "
        "changes: add a key, switch the senders, remove the old one, with no restart.",
    )
    command_window_s: float = Field(
        30.0, ge=1.0, le=3600.0,
        description="A signed command is refused if signed more than this far from the "
        "daemon's wall clock (s); its nonce is remembered this long against replay.",
    )
    liveliness_timeout_s: float = Field(
        1.0, gt=0.0, le=60.0,
        description="How long to look for another daemon owning a line at start (s): a "
        "daemon that connects out (or scouts) waits all of it unless a holder shows up, since "
        "peers linked during the wait bring their tokens late.",
    )
    standby: bool = Field(
        False,
        description="Run as the hot standby of the line's leader (services.daemon.standby): "
        "follow its events in its ack order, journal them, publish nothing; take over when "
        "its liveliness token goes.",
    )
    standby_gap_s: float = Field(
        2.0, gt=0.0, le=600.0,
        description="How long a standby waits for the event of an ack before it loads the "
        "leader's exact state instead, and at take-over for events the leader acked still in "
        "flight (s). An engineering choice: loopback and LAN deliver within milliseconds.",
    )
    standby_wait_s: float = Field(
        30.0, ge=0.0, le=3600.0,
        description="How long a standby waits at start for a leader to follow (s), then exits.",
    )
    batch_max: int = Field(256, ge=1, le=100_000, description="Messages per journal commit.")
    log_dir: Path | None = Field(
        None, description="Where the MCAP day logs go; default <state_dir>/mcap.",
    )
    mcap_log: bool = Field(True, description="Log every input and output to MCAP.")
    fault: Literal["kill-before-commit", "kill-after-commit"] | None = Field(
        None,
        description=(
            "Test hook, never for service: the worker SIGKILLs its own process at this point "
            "of the first batch it stores (just before or just after the journal commit)."
        ),
    )
    from_mcap: Path | None = Field(
        None, description="Start a line with no state yet from the state a day file begins with.",
    )
    alarm_traction_mu: float | None = Field(
        None, ge=0.0, le=1.0,
        description="Top-of-rail mu (-) below which a stretch raises a traction alarm on every "
        "served line, instead of each line config's alarms.traction_mu (default 0.15, "
        "schemas.alarms); unset: the line's.",
    )
    alarm_braking_mu: float | None = Field(
        None, ge=0.0, le=1.0,
        description="Top-of-rail mu (-) below which a stretch raises a braking alarm on every "
        "served line, instead of each line config's alarms.braking_mu (default 0.09); unset: "
        "the line's.",
    )
    alarms: bool = Field(
        True, description="Evaluate and publish alarms (lines whose config enables them).",
    )

    def alarm_thresholds(self, line: AlarmThresholds) -> AlarmThresholds:
        """A line config's alarm thresholds with these settings' overrides applied."""
        changes: dict[str, object] = {}
        if self.alarm_traction_mu is not None:
            changes["traction_mu"] = self.alarm_traction_mu
        if self.alarm_braking_mu is not None:
            changes["braking_mu"] = self.alarm_braking_mu
        if not self.alarms:
            changes["enabled"] = False
        return AlarmThresholds.model_validate({**line.model_dump(), **changes})

    @property
    def mcap_dir(self) -> Path:
        """Directory of the MCAP day logs."""
        return self.log_dir if self.log_dir is not None else self.state_dir / "mcap"
