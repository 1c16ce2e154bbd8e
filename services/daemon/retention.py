"""Retention at snapshot time (``DaemonSettings``; README "Operations").

The journal is compacted back to the oldest kept snapshot; the line's day logs are pruned by
age and total size.
"""

from pathlib import Path

from services.daemon.journal import Journal
from services.daemon.settings import DaemonSettings
from services.log.retention import prune_day_logs


def retain(journal: Journal, settings: DaemonSettings, line: str, writing: Path | None) -> None:
    """Compact ``line``'s journal and prune its day logs, never the file being ``writing``."""
    if settings.compact_journal:
        journal.compact(line, settings.snapshots_keep, settings.compact_max_rows)
    if writing is not None and (settings.log_keep_days is not None or settings.log_max_mb is not None):
        prune_day_logs(
            settings.mcap_dir, line,
            keep_days=settings.log_keep_days,
            max_bytes=None if settings.log_max_mb is None else int(settings.log_max_mb * 1e6),
            writing=writing,
        )
