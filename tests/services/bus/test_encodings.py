"""Every sample and query reply on the bus carries an encoding, as a third party sees it.

A plain Zenoh session (not lubtwin's client) subscribes to the daemon's outputs, queries its
state and sends it a command, and reads ``sample.encoding``: JSON for JSON, the documented
octet-stream schemas for the float32 fields and the snapshot (README, topic table)."""

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from pydantic import SecretStr

from schemas.loading import load_line
from services.bus.auth import sign_text
from services.bus.client import TwinClient
from services.core.inputs import dispense_event, passage_event
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.demo_day import controlled_day
from tests.services.zenoh_util import client_config, free_port, listen_settings, wait_for

DAEMON_KEY = "daemon-key-Vq3xM9bT7kLw2ZpR8yN4cHs6JdF1aGe0"

JSON = "application/json"
FIELD = "application/octet-stream;f32le"
SNAPSHOT = "application/octet-stream;npz"
BLOCK = zenoh.CongestionControl.BLOCK


@pytest.fixture
def running(tmp_path: Path) -> Iterator[tuple[Daemon, zenoh.Session]]:
    port = free_port()
    settings = DaemonSettings(
        state_dir=tmp_path / "state", zenoh=listen_settings(port), command_key=DAEMON_KEY,
        ensemble_members=16,  # the spread's encoding too (the ensemble is opt-in)
    )
    daemon = Daemon(settings, [load_line("demo")])
    daemon.start()
    session = zenoh.open(client_config(port))
    try:
        yield daemon, session
    finally:
        session.close()
        daemon.stop()


FIELD_PREFIXES = ("lubtwin/demo/friction/", "lubtwin/demo/lubricant/", "lubtwin/demo/adhesion/",
                  "lubtwin/demo/friction_spread/",  # the ensemble's spread (16 members here)
                  "lubtwin/demo/adhesion_spread/")  # and its members' top of rail's


def test_published_samples_and_query_replies_carry_their_encoding(
    running: tuple[Daemon, zenoh.Session],
) -> None:
    _, session = running
    seen: dict[str, set[str]] = {}
    lock = threading.Lock()

    def record(sample: zenoh.Sample) -> None:
        with lock:
            seen.setdefault(str(sample.key_expr), set()).add(str(sample.encoding))

    subscriber = session.declare_subscriber("lubtwin/demo/**", record)
    time.sleep(0.3)
    groups, _ = controlled_day(3)
    for passage, dispenses in groups:
        for dispense in dispenses:
            session.put("lubtwin/demo/events/dispense", dispense_event(dispense).model_dump_json(),
                        congestion_control=BLOCK, encoding=zenoh.Encoding.APPLICATION_JSON)
        session.put("lubtwin/demo/events/passage", passage_event(passage).model_dump_json(),
                    congestion_control=BLOCK, encoding=zenoh.Encoding.APPLICATION_JSON)
    session.put("lubtwin/demo/events/passage", b"not json", congestion_control=BLOCK)

    def all_outputs() -> bool:
        with lock:
            keys = set(seen)
        return {"lubtwin/demo/acks", "lubtwin/demo/errors", "lubtwin/demo/summary"} <= keys and (
            sum(k.startswith(FIELD_PREFIXES) for k in keys) == 20
        )

    wait_for(all_outputs, what="acks, an error report, a summary and the 20 fields (with the spreads)")
    subscriber.undeclare()
    with lock:
        published = {k: v for k, v in seen.items() if "/events/" not in k}
    for key, encodings in published.items():
        field = key.startswith(FIELD_PREFIXES)
        assert encodings == {FIELD if field else JSON}, key

    # query replies: the summary and fields, the snapshot, a command's answer and its refusal
    answers = {
        str(r.ok.key_expr): str(r.ok.encoding)
        for r in session.get("lubtwin/demo/state/**", timeout=5.0) if r.ok is not None
    }
    assert answers["lubtwin/demo/state/summary"] == JSON
    fields = {k: e for k, e in answers.items() if k.startswith(("lubtwin/demo/state/friction/",
                                                                "lubtwin/demo/state/lubricant/"))}
    assert len(fields) == 8 and set(fields.values()) == {FIELD}
    (snapshot,) = session.get("lubtwin/demo/state/snapshot", timeout=5.0)
    assert snapshot.ok is not None and str(snapshot.ok.encoding) == SNAPSHOT
    body = {"command_id": "c1", "time_ns": 1, "lubricator": "T1-C4-1", "enabled": True}
    (accepted,) = session.get("lubtwin/demo/command/lubricator", timeout=10.0,
                              payload=sign_text(json.dumps(body), line="demo", kid="default",
                                                key=SecretStr(DAEMON_KEY)))
    assert accepted.ok is not None and str(accepted.ok.encoding) == JSON
    assert json.loads(accepted.ok.payload.to_bytes())["accepted"] is True


def test_the_client_sends_commands_as_json(running: tuple[Daemon, zenoh.Session]) -> None:
    _, session = running
    asked: list[str] = []

    def answer(query: zenoh.Query) -> None:
        asked.append(str(query.encoding))
        query.reply("lubtwin/other/command/lubricator", b'{"accepted":true}',
                    encoding=zenoh.Encoding.APPLICATION_JSON)
        query.drop()  # type: ignore[no-untyped-call]

    queryable = session.declare_queryable("lubtwin/other/command/**", answer)
    # answers count only from the token holder: this session plays the daemon of "other"
    token = session.liveliness().declare_token(f"lubtwin/other/daemon/{session.zid()}")
    try:
        TwinClient(session, "other").command(b'{"command_id":"c"}')
    finally:
        token.undeclare()  # type: ignore[no-untyped-call]
        queryable.undeclare()
    assert asked == [JSON]
