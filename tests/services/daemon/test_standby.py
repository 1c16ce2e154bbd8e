"""Hot standby: a follower daemon mirrors the leader, then takes over when it is SIGKILLed.

Real processes on real Zenoh (loopback, the test's session is the hub both daemons connect
to). A sender streams the demo day's passages and dispenses; the leader is SIGKILLed mid-
stream and the sender goes on without pause. Checked against an independent in-process
handler that applies every event once, in order:

- while following, the standby holds no token, answers no query and acks nothing (each
  event has exactly one ack, the leader's);
- it takes over within seconds (measured: the leader's token gone to the standby's token);
- it acks, with no re-send, every event the leader had not acked;
- re-sends of events the old leader acked come back as duplicates; the acks' seq numbers
  are 1..N, one per event (none lost, none doubled);
- the new leader's state equals the uninterrupted run bit for bit, and its journal holds
  each event once;
- the old leader, started again, refuses (the token is held) or, with ``--standby``, follows.
"""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from services.bus.client import TwinClient
from services.bus.settings import ZenohSettings
from services.core.handler import TwinHandler
from services.core.state_codec import restore_handler
from tests.services.demo_day import demo_line, event_stream
from tests.services.zenoh_util import free_port, wait_for
from twin.model import TwinModel

ROOT = Path(__file__).resolve().parents[3]
BLOCK = zenoh.CongestionControl.BLOCK
PASSAGES = 60
RATE_PER_S = 80.0
TAKE_OVER_LIMIT_S = 10.0  # the guarantee tested; the measured figure is printed


def start_daemon(port: int, state_dir: Path, *extra: str) -> tuple[subprocess.Popen[str], str]:
    """A daemon process on the hub; (process, its first line of output)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli.main", "daemon", "--config", "demo",
         "--state-dir", str(state_dir), "--connect", f"tcp/127.0.0.1:{port}",
         "--no-multicast", "--no-http", *extra],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "LUBTWIN_LIVELINESS_TIMEOUT_S": "1.0"},
    )
    assert proc.stdout is not None
    return proc, proc.stdout.readline()


def started(port: int, state_dir: Path, *extra: str) -> subprocess.Popen[str]:
    proc, line = start_daemon(port, state_dir, *extra)
    if "ready" not in line:
        _, err = proc.communicate(timeout=30)
        raise AssertionError(f"daemon did not start (exit {proc.returncode}): {err}")
    assert proc.stderr is not None
    proc.stderr.close()  # not read: a full pipe must not block the daemon
    return proc


def end(proc: subprocess.Popen[str], sig: int) -> None:
    proc.send_signal(sig)
    proc.wait(timeout=60)
    assert proc.stdout is not None
    proc.stdout.close()


def journaled_ids(state_dir: Path) -> list[str]:
    db = sqlite3.connect(f"file:{state_dir / 'journal.sqlite3'}?mode=ro", uri=True)
    try:
        rows = db.execute("SELECT payload FROM events WHERE line = 'demo' ORDER BY pos")
        return [json.loads(bytes(r[0]))["event_id"] for r in rows]
    finally:
        db.close()


class Acks:
    """Every ack seen, with the time it came."""

    def __init__(self) -> None:
        self.seen: list[tuple[float, dict[str, object]]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.seen.append((time.monotonic(), json.loads(sample.payload.to_bytes())))

    def ids(self) -> set[str]:
        with self.lock:
            return {str(a["event_id"]) for _, a in self.seen}

    def first(self) -> list[tuple[float, dict[str, object]]]:
        with self.lock:
            return [(t, a) for t, a in self.seen if not a["duplicate"]]


class Tokens:
    """When each session's token of the line appeared and went."""

    def __init__(self) -> None:
        self.put: dict[str, float] = {}
        self.gone: dict[str, float] = {}

    def __call__(self, sample: zenoh.Sample) -> None:
        zid = str(sample.key_expr).rsplit("/", 1)[-1]
        (self.put if sample.kind == zenoh.SampleKind.PUT else self.gone)[zid] = time.monotonic()


def test_standby_takes_over_a_sigkilled_leader_with_the_uninterrupted_state(tmp_path: Path) -> None:
    events = event_stream(PASSAGES)
    ids = [event_id for _, event_id, _ in events]
    port = free_port()
    hub = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    with zenoh.open(hub.zenoh_config()) as session:
        acks, tokens = Acks(), Tokens()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        session.liveliness().declare_subscriber("lubtwin/demo/daemon/*", tokens, history=True)
        publishers = {
            kind: session.declare_publisher(f"lubtwin/demo/events/{kind}", congestion_control=BLOCK)
            for kind in ("passage", "dispense")
        }
        client = TwinClient(session, "demo", timeout_s=5.0)
        leader = started(port, tmp_path / "leader")
        standby: subprocess.Popen[str] | None = None
        new_leader: subprocess.Popen[str] | None = None
        try:
            wait_for(lambda: bool(tokens.put), timeout=30.0, what="the leader's token")
            (leader_zid,) = list(tokens.put)
            standby = started(port, tmp_path / "standby", "--standby")
            # following: no token, no answer to queries (only the leader's), no output
            assert client.holders(1.0) == [leader_zid]
            answers = [r for r in session.get("lubtwin/demo/state/summary", timeout=3.0) if r.ok]
            assert [str(r.replier_id.zid) for r in answers if r.replier_id] == [leader_zid]
            wait_for(lambda: all(p.matching_status.matching for p in publishers.values()),
                     what="the daemons' subscribers")

            sent: list[str] = []
            kill_after = len(events) // 3

            def send() -> None:
                for kind, event_id, payload in events:
                    publishers[kind].put(payload)
                    sent.append(event_id)
                    time.sleep(1.0 / RATE_PER_S)

            sender = threading.Thread(target=send, daemon=True)
            sender.start()
            wait_for(lambda: len(acks.ids()) >= kill_after, timeout=60.0, what="acks before the kill")
            before_kill = [str(a["event_id"]) for _, a in acks.first()]
            assert len(before_kill) == len(set(before_kill)), "an event was acked twice while following"
            leader.send_signal(signal.SIGKILL)
            killed_at = time.monotonic()
            leader.wait(timeout=30)
            assert leader.stdout is not None
            leader.stdout.close()
            wait_for(lambda: bool(set(tokens.put) - {leader_zid}), timeout=30.0,
                     what="the standby's token")
            (standby_zid,) = set(tokens.put) - {leader_zid}
            take_over_s = tokens.put[standby_zid] - killed_at
            gone_s = tokens.gone.get(leader_zid, float("nan")) - killed_at
            sender.join(timeout=120.0)
            # every event sent is acked with no re-send: the standby acked what the leader had not
            wait_for(lambda: acks.ids() >= set(ids), timeout=60.0, what="every event acked, unsent")
            after_kill = [t for t, _ in acks.first() if t > killed_at]
            first_ack_s = min(after_kill) - killed_at
            print(f"\nstandby take-over: leader's token gone {gone_s:.2f} s after SIGKILL, the "
                  f"standby's token {take_over_s:.2f} s, first ack after the kill "
                  f"{first_ack_s:.2f} s; {len(before_kill)} acks before the kill")
            assert take_over_s < TAKE_OVER_LIMIT_S
            assert client.holders(1.0) == [standby_zid]

            # re-sends of what the old leader acked are duplicates, nothing is doubled
            for kind, _, payload in events[kill_after - 20:kill_after]:
                publishers[kind].put(payload)
            wait_for(lambda: len(acks.seen) >= len(acks.first()) + 20, timeout=30.0,
                     what="the re-sends' acks")
            # an ack of the old leader may reach the test but not the standby (killed between
            # the two): the standby then applies and acks that event itself, at the same seq
            seqs: dict[str, set[int]] = {}
            for _, ack in acks.first():
                seqs.setdefault(str(ack["event_id"]), set()).add(int(ack["seq"]))
            assert sorted(seqs) == sorted(ids)
            assert all(len(s) == 1 for s in seqs.values()), "an event applied at two seq numbers"
            assert sorted(min(s) for s in seqs.values()) == list(range(1, len(ids) + 1))

            snapshot = client.require_snapshot()
            # the old leader comes back: the token is held, so it refuses to lead ...
            proc, line = start_daemon(port, tmp_path / "leader")
            if "ready" in line:
                proc.kill()
            _, err = proc.communicate(timeout=60)
            assert "ready" not in line, f"the old leader started as a leader again: {line} {err}"
            assert proc.returncode == 2 and "already served" in err and standby_zid in err, err
            # ... and as a standby it follows the new leader
            returned = started(port, tmp_path / "leader", "--standby")
            end(returned, signal.SIGTERM)
            new_leader, standby = standby, None
            end(new_leader, signal.SIGTERM)
            new_leader = None
        finally:
            for proc in (leader, standby, new_leader):
                if proc is not None and proc.poll() is None:
                    proc.kill()
                    proc.wait(timeout=30)
                if proc is not None and proc.stdout is not None:
                    proc.stdout.close()
    line = demo_line()
    after = restore_handler(line, snapshot.data)
    reference = TwinHandler(TwinModel(line))
    for kind, _, payload in events:
        assert reference.handle_raw(kind, payload).accepted  # type: ignore[arg-type]
    assert snapshot.seq == reference.seq == len(ids)
    assert after.model.snapshot().to_bytes() == reference.model.snapshot().to_bytes()
    for key in line.rails:
        assert np.array_equal(after.model.rail_mg(*key), reference.model.rail_mg(*key)), key
    assert after.counters.passages_applied == PASSAGES
    # the standby journaled what it followed and what it took over: each event once
    stored = journaled_ids(tmp_path / "standby")
    assert stored == ids  # in the order sent (one sender): the leader's order


def test_a_standby_with_no_leader_to_follow_says_so_and_exits(tmp_path: Path) -> None:
    port = free_port()
    hub = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    with zenoh.open(hub.zenoh_config()) as session:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli.main", "daemon", "--config", "demo",
             "--state-dir", str(tmp_path / "standby"), "--connect", f"tcp/127.0.0.1:{port}",
             "--no-multicast", "--no-http", "--standby"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "LUBTWIN_STANDBY_WAIT_S": "1", "LUBTWIN_LIVELINESS_TIMEOUT_S": "0.3"},
        )
        out, err = proc.communicate(timeout=120)
        # it never declared a token: nobody serves the line
        assert TwinClient(session, "demo").holders(0.5) == []
    assert proc.returncode == 2, (out, err)
    assert "no daemon serves line 'demo'" in err and "start the leader first" in err, err
    assert "ready" not in out
