"""A line's state at daemon start: a snapshot plus the journal after it, re-applied.

The newest snapshot that passes its checksum and restores (or a day file's start state with
``--from-mcap``, or an empty twin), then every journal entry after it through the handler:
exactly the state of an uninterrupted run.

A snapshot written by an older model version (``twin.model_version``) stops the start with a
message saying so, unless ``--accept-old-model``; the journal's events are measurements and
are re-applied under this model whatever model took them first.
"""

import logging
from dataclasses import dataclass

from services.core.handler import HandlerSettings, TwinHandler
from services.core.state_codec import OldModelError, StateError, restore_handler
from services.daemon.journal import Journal
from services.daemon.settings import DaemonSettings
from services.log.reader import read_day
from twin.line_model import LineModel
from twin.model import TwinModel, geometry_hash

log = logging.getLogger(__name__)


ACCEPT_HINT = "start the daemon with --accept-old-model (LUBTWIN_ACCEPT_OLD_MODEL=1)"
"""How a daemon takes a state of an older model (``DaemonSettings.accept_old_model``)."""


class StartError(RuntimeError):
    """A line's saved state cannot be loaded as asked; the message says why and what to do."""


@dataclass(frozen=True)
class LoadedState:
    """A line's handler as the journal leaves it."""

    handler: TwinHandler
    journal_pos: int
    """Journal position the handler includes."""
    replayed: int
    """Journal entries re-applied after the snapshot."""


def handler_settings(settings: DaemonSettings) -> HandlerSettings:
    """The handler's event-time windows and dedupe horizon, as the daemon is configured."""
    return HandlerSettings(
        reorder_window_s=settings.reorder_window_s,
        dispense_wait_s=settings.dispense_wait_s,
        dedupe_horizon_s=settings.dedupe_horizon_s,
        confirm_timeout_s=settings.confirm_timeout_s,
        checkpoint_every=settings.checkpoint_every,
        reading_horizon_s=settings.reading_horizon_s,
    )


def load_line_state(journal: Journal, settings: DaemonSettings, line: LineModel) -> LoadedState:
    """Bind ``line`` to the journal (refusing another geometry) and load its state."""
    config = line.config
    journal.bind_line(config.id, geometry_hash(line), config.model_dump_json())
    windows = handler_settings(settings)
    saved: tuple[int, bytes] | None = journal.latest_snapshot(config.id)
    if settings.from_mcap is not None:
        if saved is not None or journal.last_pos(config.id) > 0:
            raise StartError(
                f"--from-mcap: {settings.state_dir} already holds a state of line "
                f"{config.id!r}; use an empty --state-dir to start from a day file"
            )
        day = read_day(settings.from_mcap)
        if day.snapshot is None:
            raise StartError(f"--from-mcap: {settings.from_mcap} holds no start state")
        try:
            handler = restore_handler(
                line, day.snapshot.data, windows, accept_old_model=settings.accept_old_model,
                how_to_accept=ACCEPT_HINT,
            )
        except StateError as exc:
            raise StartError(f"--from-mcap: the state {settings.from_mcap} starts from: {exc}") from None
        journal.save_snapshot(config.id, 0, handler.snapshot())
        saved = (0, b"")
        pos = 0
    elif saved is None:
        handler, pos = TwinHandler(TwinModel(line), windows), 0
    else:
        handler, pos = restore_newest_valid(journal, settings, line, windows)
    replayed = 0
    for entry in journal.entries_after(config.id, pos):
        try:
            handler.handle_raw(entry.kind, entry.payload, entry.topic)  # type: ignore[arg-type]
        except Exception:  # noqa: BLE001 - as live: the event failed then too
            log.exception("re-applying journal entry %d failed", entry.pos)
        pos = entry.pos
        replayed += 1
    log.info(
        "line %s: state from %s, %d journal entries re-applied",
        config.id, "snapshot" if saved else "empty", replayed,
    )
    return LoadedState(handler, pos, replayed)


def restore_newest_valid(
    journal: Journal, settings: DaemonSettings, line: LineModel, windows: HandlerSettings
) -> tuple[TwinHandler, int]:
    """The newest snapshot that passes its checksum and restores, and its position.

    A bad one is logged and passed over for the one before it (the journal after that
    one brings the state back exactly); if none is usable the daemon refuses to start.
    """
    name, bad = line.config.id, []
    for pos, data, ok in journal.snapshots_newest_first(name):
        if not ok:
            bad.append(f"at position {pos}: SHA-256 does not match (corrupt)")
            log.error("line %s: the snapshot at journal position %d is corrupt", name, pos)
            continue
        try:
            handler = restore_handler(
                line, data, windows, accept_old_model=settings.accept_old_model,
                how_to_accept=ACCEPT_HINT,
            )
        except OldModelError as exc:  # every older snapshot is as old: no fallback
            raise StartError(
                f"the state of line {name!r} saved in {settings.state_dir} (snapshot at "
                f"journal position {pos}): {exc}"
            ) from None
        except StateError as exc:
            bad.append(f"at position {pos}: {exc}")
            log.error("line %s: the snapshot at journal position %d: %s", name, pos, exc)
            continue
        if bad:
            log.warning(
                "line %s: fell back to the snapshot at journal position %d plus the journal "
                "after it (passed over: %s)", name, pos, "; ".join(bad),
            )
        return handler, pos
    raise StartError(
        f"the state of line {name!r} saved in {settings.state_dir}: no snapshot is "
        f"usable ({'; '.join(bad)}). Restore the state directory from a backup, or start "
        "from an empty --state-dir."
    )
