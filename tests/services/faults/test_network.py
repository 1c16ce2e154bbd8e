"""The Zenoh router stopped and restarted, and the daemon's link to it cut and restored.

A router runs as its own process (``tests.services.faults.router``); the daemon (a
``lubtwin daemon`` process) and the sender are Zenoh clients of it, the daemon through a TCP
proxy the test cuts and restores. Zenoh clients reconnect by themselves; the sender re-sends
an event until it is acked (at-least-once), one at a time so the order holds. The end: every
event journaled once, in order, and the state bit-identical to an uninterrupted run.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from schemas.loading import load_line
from services.bus.settings import ZenohSettings
from services.core.state_codec import restore_handler
from tests.services.demo_day import event_stream
from tests.services.faults.common import journaled_ids, reference
from tests.services.faults.proxy import TcpProxy
from tests.services.zenoh_util import free_port, wait_for
from twin.line_model import LineModel

ROOT = Path(__file__).resolve().parents[3]
EVENTS = event_stream(60)
BLOCK = zenoh.CongestionControl.BLOCK


def start_router(port: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.services.faults.router", f"tcp/127.0.0.1:{port}"],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


def stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> None:
    proc.send_signal(sig)
    proc.wait(timeout=30)
    for stream in (proc.stdin, proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


def start_daemon(proxy_port: int, state_dir: Path) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli.main", "daemon", "--config", "demo",
         "--state-dir", str(state_dir), "--mode", "client",
         "--connect", f"tcp/127.0.0.1:{proxy_port}", "--no-multicast", "--no-http",
         "--reconnect-max-s", "0.5"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        env={**os.environ, "LUBTWIN_LIVELINESS_TIMEOUT_S": "0.3"},
    )
    assert proc.stdout is not None
    assert "ready" in proc.stdout.readline(), "the daemon did not start"
    return proc


class Sender:
    """Sends the events in order; re-sends each until its ack arrives."""

    def __init__(self, session: zenoh.Session, resend_s: float = 0.3) -> None:
        self.session, self.resend_s = session, resend_s
        self.acked: set[str] = set()
        self.puts = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        session.declare_subscriber("lubtwin/demo/acks", self._on_ack)
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.acked.add(json.loads(sample.payload.to_bytes())["event_id"])
            self._cond.notify_all()

    def count(self) -> int:
        with self._cond:
            return len(self.acked)

    def _run(self) -> None:
        for kind, event_id, payload in EVENTS:
            while not self._stop.is_set():
                self.session.put(f"lubtwin/demo/events/{kind}", payload, congestion_control=BLOCK)
                self.puts += 1
                with self._cond:
                    if self._cond.wait_for(lambda i=event_id: i in self.acked, self.resend_s):
                        break


def test_the_reconnect_setting_reaches_the_zenoh_config() -> None:
    retry = json.loads(ZenohSettings(reconnect_max_s=0.5).zenoh_config().get_json("connect/retry"))
    assert retry == {"period_init_ms": 500, "period_max_ms": 500, "period_increase_factor": 2.0}


def test_router_restart_and_a_cut_link_lose_nothing_and_double_nothing(tmp_path: Path) -> None:
    router_port, proxy_port = free_port(), free_port()
    state_dir = tmp_path / "state"
    router = start_router(router_port)
    proxy = TcpProxy(proxy_port, router_port)
    daemon = start_daemon(proxy_port, state_dir)
    client = ZenohSettings(
        mode="client", connect=(f"tcp/127.0.0.1:{router_port}",), multicast_scouting=False,
        reconnect_max_s=0.5,
    )
    session = zenoh.open(client.zenoh_config())
    try:
        sender = Sender(session)
        sender._thread.start()
        wait_for(lambda: sender.count() >= 20, timeout=30.0, what="20 events acked")
        proxy.cut()  # the daemon's link to the router goes away
        at_cut = sender.count()
        time.sleep(1.5)
        assert sender.count() <= at_cut + 1, "acks arrived through a cut link"
        proxy.restore()
        wait_for(lambda: sender.count() >= at_cut + 20, timeout=30.0, what="acks after the link came back")
        stop(router)  # the router itself goes away and comes back on its port
        time.sleep(1.0)
        router = start_router(router_port)
        wait_for(lambda: sender.count() == len(EVENTS), timeout=60.0, what="every event acked")
        assert sender.puts > len(EVENTS), "nothing was re-sent: the faults did not bite"
        replies = [r.ok for r in session.get("lubtwin/demo/state/snapshot", timeout=10.0) if r.ok]
        assert len(replies) == 1
        snapshot = replies[0].payload.to_bytes()
    finally:
        sender._stop.set()
        session.close()  # type: ignore[no-untyped-call]
        stop(daemon)
        proxy.close()
        stop(router)
    got = restore_handler(LineModel(load_line("demo")), snapshot)
    want = reference(EVENTS)
    assert got.model.snapshot().to_bytes() == want.model.snapshot().to_bytes()
    assert got.seq == want.seq  # every event applied once
    assert journaled_ids(state_dir) == [event_id for _, event_id, _ in EVENTS]
