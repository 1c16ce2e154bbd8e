"""A reading hours late through a real daemon on Zenoh, before and after a restart.

The daemon gets a few hours of the demo day, then tribometer readings timed hours back (far
outside its 120 s reorder window): each residual is published with ``as_of`` event time and
the prediction of a handler that got the reading in its time order. A daemon restarted on
the same state directory (snapshot and journal) predicts a second late reading the same way,
and one older than the reading horizon is published marked ``as_of`` arrival and counted.
"""

import json
import time
from pathlib import Path

import zenoh

from schemas.measurements import Residual
from services.core.handler import HandlerSettings, TwinHandler
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.core.test_measurements import reading
from tests.services.demo_day import controlled_day, demo_line, event_stream
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.model import TwinModel

BLOCK = zenoh.CongestionControl.BLOCK
N_PASSAGES = 90  # about four hours of both tracks
NS = 10**9


def t1_time(hours_before_end: float) -> int:
    """Half-way between two T1 exits, about ``hours_before_end`` before the last exit."""
    groups, _ = controlled_day(N_PASSAGES)
    t1 = [p.exit_time_ns for p, _ in groups if p.track == "T1"]
    after = next(t for t in t1 if t > t1[-1] - int(hours_before_end * 3600 * NS))
    return (max(t for t in t1 if t < after) + after) // 2


def in_order_prediction(payload: bytes) -> float:
    """The prediction of a handler that gets ``payload`` in its event-time order."""
    at = json.loads(payload)["time_ns"]
    h = TwinHandler(TwinModel(demo_line()), HandlerSettings())
    sent = False
    for kind, _, event in event_stream(N_PASSAGES):
        body = json.loads(event)
        if not sent and int(body.get("exit_time_ns", body.get("time_ns"))) > at:
            assert h.handle_raw("measurement", payload).accepted
            sent = True
        assert h.handle_raw(kind, event).accepted  # type: ignore[arg-type]
    return h.residuals.residuals[json.loads(payload)["event_id"]].predicted


def run_daemon(state_dir: Path, payloads: list[tuple[str, bytes]], n_residuals: int,
               horizon_s: float = 48 * 3600.0) -> tuple[list[Residual], tuple[int, int]]:
    """Start a daemon on ``state_dir``, send ``payloads``, stop it.

    Its residuals published, and its counters (from the horizon, as of arrival) at the end.
    """
    port = free_port()
    settings = DaemonSettings(state_dir=state_dir, zenoh=listen_settings(port),
                              reading_horizon_s=horizon_s)
    daemon = Daemon(settings, [demo_line().config])
    daemon.start()
    try:
        with zenoh.open(client_config(port)) as session:
            acks, residuals = Collector(), Collector()
            session.declare_subscriber("lubtwin/demo/acks", acks)
            session.declare_subscriber("lubtwin/demo/residuals", residuals)
            time.sleep(0.3)  # the subscriptions known to the daemon
            for kind, payload in payloads:
                session.put(f"lubtwin/demo/events/{kind}", payload, congestion_control=BLOCK)
            wait_for(lambda: acks.count() >= len(payloads), what="the acks", timeout=120.0)
            wait_for(lambda: residuals.count() >= n_residuals, what="the residuals")
            counters = daemon.lines["demo"].handler.counters
            return [Residual.model_validate(r) for r in residuals.json()], (
                counters.readings_from_horizon, counters.readings_as_of_arrival
            )
    finally:
        daemon.stop()


def test_late_readings_are_predicted_at_event_time_before_and_after_a_restart(
    tmp_path: Path,
) -> None:
    state = tmp_path / "state"
    first = reading(t1_time(2.0), 360.0, event_id="late-1")
    events = [(kind, payload) for kind, _, payload in event_stream(N_PASSAGES)]
    [a], counted = run_daemon(state, [*events, ("measurement", first)], 1)
    assert a.as_of == "event_time" and a.predicted == in_order_prediction(first)
    assert counted == (1, 0)
    second = reading(t1_time(3.0), 2100.0, event_id="late-2")
    [b], counted = run_daemon(state, [("measurement", second)], 1)  # restored from its dir
    assert b.as_of == "event_time" and b.predicted == in_order_prediction(second)
    assert counted == (2, 0)
    # a daemon with a one-hour horizon: the reading three hours back meets the newest state
    third = reading(t1_time(3.0), 2100.0, event_id="late-3")
    [c], counted = run_daemon(state, [("measurement", third)], 1, horizon_s=3600.0)
    assert c.as_of == "arrival" and c.age_s is not None and c.age_s > 2.5 * 3600
    assert counted == (2, 1)
