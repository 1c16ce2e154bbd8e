"""One owner per ``--state-dir``: real daemon processes on one directory.

The first daemon connects to the test's Zenoh session; the second runs on a network of its
own (its own listen port), so Zenoh's liveliness claim cannot see the first one: only the
directory's lock stands between them. It must be refused before it touches the journal or
the first daemon's open MCAP file, which keeps its name and keeps growing. ``state
inspect/verify/export`` work beside the running daemon; ``state import`` into its directory
is refused. After SIGKILL the OS drops the lock and a restart takes it.
"""

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from services.bus.settings import ZenohSettings
from services.daemon.settings import DaemonSettings
from services.daemon.state_dir import StateDirError, import_state
from services.daemon.state_lock import LOCK_NAME, StateDirLocked, StateLock, read_holder
from services.log.layout import day_files
from services.log.recovery import is_unfinished
from tests.services.daemon.test_crash import BLOCK, ROOT, end, start_daemon
from tests.services.demo_day import event_stream
from tests.services.zenoh_util import free_port, listen_settings, wait_for


def cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli.main", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
    )


class Feeder:
    """Sends the demo day's events in order and counts the daemon's acks."""

    def __init__(self, session: zenoh.Session) -> None:
        self.events = event_stream(60)
        self.next = 0
        self.acked: set[str] = set()
        self.lock = threading.Lock()
        session.declare_subscriber("lubtwin/demo/acks", self._on_ack)
        self.publishers = {
            kind: session.declare_publisher(f"lubtwin/demo/events/{kind}", congestion_control=BLOCK)
            for kind in ("passage", "dispense")
        }

    def _on_ack(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.acked.add(json.loads(sample.payload.to_bytes())["event_id"])

    def send(self, count: int) -> None:
        """Send the next ``count`` events and wait for their acks."""
        wait_for(lambda: all(p.matching_status.matching for p in self.publishers.values()),
                 timeout=30.0, what="the daemon subscribed")
        batch = self.events[self.next:self.next + count]
        self.next += len(batch)
        for kind, _, payload in batch:
            self.publishers[kind].put(payload)
        ids = {event_id for _, event_id, _ in batch}
        wait_for(lambda: ids <= self.acked, timeout=30.0, what=f"{len(ids)} acks")


def test_a_second_daemon_on_a_locked_state_dir_is_refused_and_a_killed_ones_lock_is_freed(
    tmp_path: Path,
) -> None:
    port = free_port()
    config = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    state_dir = tmp_path / "state"
    with zenoh.open(config.zenoh_config()) as session:
        feeder = Feeder(session)
        first = start_daemon(port, state_dir)
        try:
            holder = read_holder(state_dir / LOCK_NAME)
            assert holder["pid"] == first.pid and holder["host"]
            feeder.send(20)
            logs = day_files(state_dir / "mcap", "demo")
            assert len(logs) == 1 and is_unfinished(logs[0])
            wait_for(lambda: logs[0].stat().st_size > 0, timeout=15.0, what="a durable flush")
            size = logs[0].stat().st_size
            journal_mtime = (state_dir / "journal.sqlite3").stat().st_mtime_ns

            # the same directory, another port and network: refused by the lock alone
            second = cli("daemon", "--config", "demo", "--state-dir", str(state_dir),
                         "--listen", f"tcp/127.0.0.1:{free_port()}", "--no-multicast", "--no-http")
            assert second.returncode == 2, second
            assert str(state_dir) in second.stderr and f"pid {first.pid}" in second.stderr
            assert "ready" not in second.stdout
            assert day_files(state_dir / "mcap", "demo") == logs  # not recovered nor renamed
            assert is_unfinished(logs[0])
            assert (state_dir / "journal.sqlite3").stat().st_mtime_ns == journal_mtime

            # the first daemon goes on writing into the same file
            feeder.send(20)
            wait_for(lambda: logs[0].stat().st_size > size, timeout=15.0, what="the log grows")
            assert day_files(state_dir / "mcap", "demo") == logs

            # readers work beside it and take no lock; import into it is refused
            assert cli("state", "inspect", str(state_dir)).returncode == 0
            assert cli("state", "verify", str(state_dir)).returncode == 0
            archive = tmp_path / "backup.tar.gz"
            assert cli("state", "export", str(state_dir), "--out", str(archive)).returncode == 0
            refused = cli("state", "import", str(archive), "--state-dir", str(state_dir))
            assert refused.returncode == 2 and f"pid {first.pid}" in refused.stderr, refused
            assert read_holder(state_dir / LOCK_NAME)["pid"] == first.pid
        finally:
            end(first, signal.SIGKILL)

        # SIGKILL: the OS released the lock; a restart takes it and serves the state
        restarted = start_daemon(port, state_dir)
        try:
            assert read_holder(state_dir / LOCK_NAME)["pid"] == restarted.pid
            feeder.send(20)
        finally:
            end(restarted, signal.SIGTERM)
        assert restarted.returncode == 0
    with StateLock.acquire(state_dir):  # free once the holder has exited
        pass


def test_the_lock_refuses_a_second_holder_in_process_and_frees_on_release(tmp_path: Path) -> None:
    from schemas.loading import load_line
    from services.daemon.daemon import Daemon
    from services.daemon.state_dir import export_state

    settings = DaemonSettings(state_dir=tmp_path / "s", zenoh=listen_settings(free_port()))
    daemon = Daemon(settings, [load_line("demo")])
    daemon.start()
    try:
        with pytest.raises(StateDirLocked, match=rf"{tmp_path / 's'}.*pid {os.getpid()}"):
            Daemon(settings.model_copy(update={"zenoh": listen_settings(free_port())}),
                   [load_line("demo")])
        export_state(tmp_path / "s", tmp_path / "b.tar.gz")  # no lock needed
    finally:
        daemon.stop()
    # released by stop: another daemon, and an import into an empty directory, work
    again = Daemon(settings, [load_line("demo")])
    again.start()
    again.stop()
    with pytest.raises(StateDirError, match="not empty"):
        import_state(tmp_path / "b.tar.gz", tmp_path / "s")
    with StateLock.acquire(tmp_path / "fresh"), pytest.raises(StateDirError, match="in use"):
        import_state(tmp_path / "b.tar.gz", tmp_path / "fresh")
    manifest = import_state(tmp_path / "b.tar.gz", tmp_path / "fresh")  # only the lock file there
    assert manifest["lines"]["demo"] == 0
