"""The daemon with the assimilation ensemble, end to end over real Zenoh on loopback.

Passages in, the ensemble's spread of mu out on ``friction_spread/<track>/<rail>``; a
tribometer reading in, its ack, its residual and the corrected friction field out; a restart
from the state directory goes on with the same state. Expected values come from an
in-process handler fed the same events (the one handler, not the daemon under test).
"""

import json
from pathlib import Path

import numpy as np
import pytest
import zenoh

from schemas.loading import load_line
from services.bus.codec import decode_field
from services.core.handler import TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.demo_day import controlled_day
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.ensemble import with_members
from twin.line_model import LineModel
from twin.model import TwinModel

BLOCK = zenoh.CongestionControl.BLOCK
MEMBERS = 8


def settings(tmp_path: Path, port: int) -> DaemonSettings:
    return DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(port),
                          ensemble_members=MEMBERS)


@pytest.fixture
def port() -> int:
    return free_port()


def events(n: int) -> list[tuple[str, bytes]]:
    groups, _ = controlled_day(n)
    out = []
    for passage, dispenses in groups:
        out += [("dispense", dispense_event(d).model_dump_json().encode()) for d in dispenses]
        out.append(("passage", passage_event(passage).model_dump_json().encode()))
    return out


def test_spread_out_reading_in_correction_out_and_restart(tmp_path: Path, port: int) -> None:
    daemon = Daemon(settings(tmp_path, port), [load_line("demo")])
    daemon.start()
    session = zenoh.open(client_config(port))
    try:
        run(daemon, session, tmp_path)
    finally:
        session.close()
        if daemon.session is not None:  # a failure before run stopped it
            daemon.stop()


def run(daemon: Daemon, session: zenoh.Session, tmp_path: Path) -> None:
    """Everything of the test; it stops ``daemon`` (and restarts on its state directory)."""
    line = LineModel(with_members(load_line("demo"), MEMBERS))
    reference = TwinHandler(TwinModel(line))
    spreads, acks, friction = Collector(), Collector(), Collector()
    residuals = Collector()
    session.declare_subscriber("lubtwin/demo/friction_spread/**", spreads)
    adhesion_spreads = Collector()
    session.declare_subscriber("lubtwin/demo/adhesion_spread/**", adhesion_spreads)
    session.declare_subscriber("lubtwin/demo/acks", acks)
    session.declare_subscriber("lubtwin/demo/friction/T1/right", friction)
    session.declare_subscriber("lubtwin/demo/residuals", residuals)
    inputs = events(10)
    for kind, payload in inputs:
        assert reference.handle_raw(kind, payload).accepted
        session.put(f"lubtwin/demo/events/{kind}", payload, congestion_control=BLOCK)
    wait_for(lambda: acks.count() == len(inputs), what="every event acked")
    want = reference.current_fields("T1")[1].mu_spread
    assert want is not None

    def newest_spread() -> tuple[bytes, bytes | None] | None:
        found = [(p, a) for k, p, a in spreads.samples if k.endswith("/T1/right")]
        return found[-1] if found else None

    # the spread goes out after its batch's fields and acks: wait for the one of the last batch
    wait_for(lambda: (s := newest_spread()) is not None and s[0] == want.reshape(-1).tobytes(),
             what="the spread of the newest state")
    payload, attachment = newest_spread()  # type: ignore[misc]
    assert attachment is not None
    meta, values = decode_field(payload, attachment)
    n_seg = line.geometry["T1"].n_segments
    assert (meta.quantity, meta.count) == ("mu_spread", 3 * n_seg)
    p10, p50, p90 = values.reshape(3, n_seg)
    assert np.all(p10 <= p50) and np.all(p50 <= p90) and np.any(p10 < p90)
    # the members' top of rail: the spread of adhesion mu, the reference handler's bytes
    want_tor = reference.current_fields("T1")[1].adhesion_spread
    assert want_tor is not None and not np.array_equal(want_tor, want)

    def newest_tor() -> tuple[bytes, bytes | None] | None:
        found = [(p, a) for k, p, a in adhesion_spreads.samples if k.endswith("/T1/right")]
        return found[-1] if found else None

    wait_for(lambda: (s := newest_tor()) is not None and s[0] == want_tor.reshape(-1).tobytes(),
             what="the spread of adhesion of the newest state")
    tor_payload, tor_attachment = newest_tor()  # type: ignore[misc]
    assert tor_attachment is not None
    tor_meta, _ = decode_field(tor_payload, tor_attachment)
    assert (tor_meta.quantity, tor_meta.count) == ("adhesion_spread", 3 * n_seg)
    assert tor_meta.contact_spans == ((0, n_seg),)  # the tread's: the whole rail
    # a reading at a place the members disagree on corrects the field
    assert reference.model.ensemble is not None
    spread_mg = np.ptp(reference.model.ensemble.rail_mg[("T1", "right")], axis=0)
    chainage = (int(np.argmax(spread_mg)) + 0.5) * line.dx_m
    reading = json.dumps({
        "kind": "friction", "event_id": "tribo-7", "time_ns": reference.watermark_ns + 1,
        "track": "T1", "rail": "right", "chainage_m": chainage, "interface": "gauge_face",
        "mu": 0.35, "sigma": 0.02, "instrument": "hand_tribometer",
    }).encode()
    expected = reference.handle_raw("measurement", reading)
    assert expected.fields and expected.residuals
    before = friction.count()
    session.put("lubtwin/demo/events/measurement", reading, congestion_control=BLOCK)
    wait_for(lambda: any(a.get("event_id") == "tribo-7" for a in acks.json()), what="its ack")
    wait_for(lambda: friction.count() > before, what="the corrected field")
    wait_for(lambda: residuals.count() == 1, what="its residual")
    _, mu_payload, _ = friction.samples[-1]
    assert mu_payload == reference.model.mu_field("T1", "right").astype("<f4").tobytes()
    assert residuals.json()[0]["predicted"] == expected.residuals[0].predicted
    assert daemon.lines["demo"].handler.snapshot() == reference.snapshot()
    # a restart from the state directory holds the same members and rails
    daemon.stop()
    again = Daemon(settings(tmp_path, free_port()), [load_line("demo")])
    again.start()
    try:
        model = again.lines["demo"].handler.model
        assert model.ensemble is not None and model.ensemble.size == MEMBERS
        for key in line.rails:
            assert model.ensemble.rail_mg[key].tobytes() == reference.model.ensemble.rail_mg[key].tobytes()
            assert model.rail_mg(*key).tobytes() == reference.model.rail_mg(*key).tobytes()
    finally:
        again.stop()
