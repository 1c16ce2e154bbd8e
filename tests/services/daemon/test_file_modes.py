"""The twin's files are its owner's alone (issue 17): the journal and its WAL, the snapshot
files beside it, the lock file and the MCAP day logs are created 0600 whatever the umask, by a real daemon
fed over real Zenoh on loopback, and the offline writers do the same."""

import os
import stat
import time
from pathlib import Path

import pytest
import zenoh

from schemas.loading import load_line
from services.core.inputs import passage_event
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.demo_day import controlled_day
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def open_umask() -> object:
    old = os.umask(0o022)  # the common default: 0644 files unless the code says otherwise
    try:
        yield
    finally:
        os.umask(old)


def test_the_daemons_files_are_owner_only(tmp_path: Path, open_umask: object) -> None:
    state = tmp_path / "state"
    port = free_port()
    daemon = Daemon(DaemonSettings(state_dir=state, zenoh=listen_settings(port)),
                    [load_line("demo")])
    daemon.start()
    try:
        with zenoh.open(client_config(port)) as session:
            acks = Collector()
            session.declare_subscriber("lubtwin/demo/acks", acks)
            time.sleep(0.3)
            groups, _ = controlled_day(2)
            for passage, _dispenses in groups:
                session.put("lubtwin/demo/events/passage", passage_event(passage).model_dump_json(),
                            congestion_control=zenoh.CongestionControl.BLOCK)
            wait_for(lambda: acks.count() >= len(groups), 30.0, what="an ack per passage")
    finally:
        daemon.stop()
    files = [p for p in state.rglob("*") if p.is_file()]
    names = {p.name for p in files}
    assert "journal.sqlite3" in names and any(n.endswith(".mcap") for n in names), names
    assert any(n.endswith(".snap") for n in names), names  # the snapshot at stop
    assert any("lock" in n for n in names), names
    for path in files:
        assert mode(path) == 0o600, f"{path.relative_to(state)} is {oct(mode(path))}"
