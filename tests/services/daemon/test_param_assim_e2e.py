"""Readings move the members' parameters in a real daemon over Zenoh, and a SIGKILL keeps them.

A daemon process with 16 members (``LUBTWIN_ENSEMBLE_MEMBERS``) on loopback: passages, then
tribometer readings where the members disagree, each acked and journaled; the summary
(``state/summary``) publishes the parameter estimate, moved from the prior, equal to the one
of an in-process handler fed the same events; after a SIGKILL the restarted daemon (snapshot
and journal tail) publishes the same estimate and holds that handler's model bit for bit.
"""

import json
import signal
from pathlib import Path

import numpy as np
import zenoh

from schemas.loading import load_line
from schemas.summary import SummaryMessage
from services.bus.settings import ZenohSettings
from services.core.handler import TwinHandler
from services.core.parameter_report import parameter_report
from services.core.state_codec import restore_handler
from tests.services.daemon.test_crash import end, journaled_ids, start_daemon
from tests.services.daemon.test_measurements import send_until_acked
from tests.services.demo_day import event_stream
from tests.services.zenoh_util import Collector, free_port
from twin.ensemble import with_members
from twin.line_model import LineModel
from twin.model import TwinModel

N_PASSAGES = 20
ENV = {"LUBTWIN_SNAPSHOT_EVERY": "7", "LUBTWIN_ENSEMBLE_MEMBERS": "16"}


def summary_of(session: zenoh.Session) -> SummaryMessage:
    [reply] = [r.ok for r in session.get("lubtwin/demo/state/summary", timeout=10.0) if r.ok]
    return SummaryMessage.model_validate_json(reply.payload.to_bytes())


def disputed_readings(reference: TwinHandler) -> list[tuple[str, bytes]]:
    """A reading per track where its members disagree most, just after the last event."""
    ensemble = reference.model.ensemble
    assert ensemble is not None
    out = []
    for n, (track, rail) in enumerate((("T1", "right"), ("T2", "left"))):
        spread = np.ptp(ensemble.rail_mg[(track, rail)], axis=0)
        chainage = (int(np.argmax(spread)) + 0.5) * reference.model.line.dx_m
        event_id = f"tribo-{track}"
        out.append((event_id, json.dumps({
            "kind": "friction", "event_id": event_id, "time_ns": reference.watermark_ns + 1 + n,
            "track": track, "rail": rail, "chainage_m": chainage, "interface": "gauge_face",
            "mu": 0.40, "sigma": 0.02, "instrument": "hand_tribometer",
        }).encode()))
    return out


def test_readings_move_the_published_parameters_and_a_sigkill_keeps_them(tmp_path: Path) -> None:
    line = LineModel(with_members(load_line("demo"), 16))
    reference = TwinHandler(TwinModel(line))
    stream = event_stream(N_PASSAGES)
    for kind, _, payload in stream:
        assert reference.handle_raw(kind, payload).accepted  # type: ignore[arg-type]
    prior = parameter_report(reference.model)
    readings = disputed_readings(reference)
    for _, payload in readings:
        assert reference.handle_raw("measurement", payload).accepted
    expected = parameter_report(reference.model)
    assert prior is not None and expected is not None
    assert expected["tracks"]["T1"] != prior["tracks"]["T1"]  # the readings moved them

    port = free_port()
    config = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    state_dir = tmp_path / "state"
    with zenoh.open(config.zenoh_config()) as session:
        acks = Collector()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        proc = start_daemon(port, state_dir, ENV)
        try:
            for kind, event_id, payload in stream:
                send_until_acked(session, acks, kind, event_id, payload)
            before = summary_of(session).parameters
            assert before is not None and before.model_dump() == prior
            for event_id, payload in readings:
                assert not send_until_acked(session, acks, "measurement", event_id, payload).duplicate
            after = summary_of(session).parameters
        finally:
            end(proc, signal.SIGKILL)
        assert after is not None and after.model_dump() == expected  # published, exact
        assert after.tracks["T1"] != before.tracks["T1"]
        assert [i for i in journaled_ids(state_dir) if i.startswith("tribo-")] == [
            "tribo-T1", "tribo-T2"
        ]
        proc = start_daemon(port, state_dir, ENV)
        try:
            again = summary_of(session).parameters
            [reply] = [r.ok for r in session.get("lubtwin/demo/state/snapshot", timeout=10.0) if r.ok]
            snapshot = reply.payload.to_bytes()
        finally:
            end(proc, signal.SIGTERM)
    assert again is not None and again.model_dump() == expected  # snapshot + journal tail
    # the whole model, members, their parameters and the corrected deterministic rails: exact
    recovered = restore_handler(line, snapshot).model
    assert recovered.snapshot().to_bytes() == reference.model.snapshot().to_bytes()
    assert recovered.kernel_params("T1") == reference.model.kernel_params("T1")
