"""Issue 17, attack 3: a rogue liveliness token when the daemon starts (split-brain guard).

A rogue session on loopback holds a token of line demo and answers nothing: the daemon
refuses to start, names the holder's Zenoh id, says it does not answer, and what to do; the
state directory is left as it was, and the daemon starts once the token is gone. Beside a
real daemon the refusal says that one answers.
"""

import threading
import time
from pathlib import Path

import pytest
import zenoh

from schemas.loading import load_line
from services.bus.settings import ZenohSettings
from services.daemon.daemon import Daemon, DaemonError
from services.daemon.settings import DaemonSettings
from tests.services.zenoh_util import free_port, listen_settings


def connecting(port: int, state_dir: Path) -> DaemonSettings:
    return DaemonSettings(
        state_dir=state_dir, liveliness_timeout_s=0.5,
        zenoh=ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False),
    )


def test_a_rogue_token_stops_the_start_naming_its_holder(tmp_path: Path) -> None:
    port = free_port()
    with zenoh.open(listen_settings(port).zenoh_config()) as rogue:
        zid = str(rogue.zid())
        token = rogue.liveliness().declare_token(f"lubtwin/demo/daemon/{zid}")
        daemon = Daemon(connecting(port, tmp_path / "state"), [load_line("demo")])
        with pytest.raises(DaemonError) as refused:
            daemon.start()
        message = str(refused.value)
        assert f"held by Zenoh session {zid}" in message, message
        assert "does not answer the line's state queries within 0.5 s" in message
        assert "Stop the process holding the token" in message and "secure profile" in message
        token.undeclare()  # type: ignore[no-untyped-call]
        # the refusal released the state directory: the same daemon config starts now
        again = Daemon(connecting(port, tmp_path / "state"), [load_line("demo")])
        again.start()
        try:
            assert again.session is not None
            own = f"lubtwin/demo/daemon/{again.session.zid()}"
            # its token reaches the other session a moment after the start (on a loaded machine
            # the first query once found none yet), so ask until a holder answers
            deadline = time.monotonic() + 10.0
            while True:
                replies = list(rogue.liveliness().get("lubtwin/demo/daemon/*", timeout=2.0))
                held = [str(r.ok.key_expr) for r in replies if r.ok is not None]
                if held or time.monotonic() > deadline:
                    break
                time.sleep(0.1)
            assert held == [own]
        finally:
            again.stop()


def test_beside_a_serving_daemon_the_refusal_says_it_answers(tmp_path: Path) -> None:
    port = free_port()
    first = Daemon(DaemonSettings(state_dir=tmp_path / "a", zenoh=listen_settings(port)),
                   [load_line("demo")])
    first.start()
    try:
        assert first.session is not None
        with pytest.raises(DaemonError, match=(
            f"held by Zenoh session {first.session.zid()}, which answers the line's state "
            "queries: another daemon serves it"
        )):
            Daemon(connecting(port, tmp_path / "b"), [load_line("demo")]).start()
    finally:
        first.stop()


def test_a_token_that_arrives_during_the_wait_stops_the_start(tmp_path: Path) -> None:
    """The liveliness query answers at once with the peers linked so far; a holder linked a
    moment later (gossip through a hub, a router reached late) is still seen within the wait.

    Before the fix the start's 'wait' ended with the query (0.2 ms): a returning old leader
    started as a leader beside the standby that had taken over (test_standby, under load).
    """
    port = free_port()
    sessions: list[zenoh.Session] = []
    tokens: list[zenoh.LivelinessToken] = []  # a token dropped is undeclared

    def join_late() -> None:
        holder = zenoh.open(ZenohSettings(
            connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False).zenoh_config())
        sessions.append(holder)
        tokens.append(holder.liveliness().declare_token(f"lubtwin/demo/daemon/{holder.zid()}"))

    with zenoh.open(listen_settings(port).zenoh_config()):
        settings = connecting(port, tmp_path / "state").model_copy(
            update={"liveliness_timeout_s": 3.0})
        late = threading.Timer(0.5, join_late)
        late.start()
        try:
            with pytest.raises(DaemonError) as refused:
                Daemon(settings, [load_line("demo")]).start()
            late.join()
            assert f"held by Zenoh session {sessions[0].zid()}" in str(refused.value)
        finally:
            late.join()
            for session in sessions:
                session.close()  # type: ignore[no-untyped-call]
