"""Hot standby take-over time: SIGKILL the leader mid-stream, time the follower's take-over.

    python -m benchmarks.standby_takeover [--runs 3] [--passages 40] [--rate 80]

Each run: a leader and a ``--standby`` daemon process on a loopback hub (this process's
Zenoh session), a sender streaming the demo day's events, the leader SIGKILLed after a third
of them have acks. Printed per run, from the SIGKILL: when the leader's token went, when the
standby's token came, and when every event sent before that had an ack (no re-sends). The
process start and warm-up are not counted.
"""

import argparse
import signal
import statistics
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from services.bus.settings import ZenohSettings
from tests.services.daemon.test_standby import Acks, Tokens, end, started
from tests.services.demo_day import event_stream
from tests.services.zenoh_util import free_port, wait_for


def one_run(directory: Path, passages: int, rate: float) -> dict[str, float]:
    """The timings (s after the SIGKILL) of one take-over."""
    events = event_stream(passages)
    port = free_port()
    hub = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    with zenoh.open(hub.zenoh_config()) as session:
        acks, tokens = Acks(), Tokens()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        session.liveliness().declare_subscriber("lubtwin/demo/daemon/*", tokens, history=True)
        publishers = {
            kind: session.declare_publisher(f"lubtwin/demo/events/{kind}",
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            for kind in ("passage", "dispense")
        }
        leader = started(port, directory / "leader")
        wait_for(lambda: bool(tokens.put), timeout=30.0)
        (leader_zid,) = list(tokens.put)
        standby = started(port, directory / "standby", "--standby")
        try:
            wait_for(lambda: all(p.matching_status.matching for p in publishers.values()))
            sent: list[str] = []

            def send() -> None:
                for kind, event_id, payload in events:
                    publishers[kind].put(payload)
                    sent.append(event_id)
                    time.sleep(1.0 / rate)

            sender = threading.Thread(target=send, daemon=True)
            sender.start()
            wait_for(lambda: len(acks.ids()) >= len(events) // 3, timeout=60.0)
            leader.send_signal(signal.SIGKILL)
            killed = time.monotonic()
            leader.wait(timeout=30)
            wait_for(lambda: bool(set(tokens.put) - {leader_zid}), timeout=30.0)
            (standby_zid,) = set(tokens.put) - {leader_zid}
            at_token = tokens.put[standby_zid]
            upto = list(sent)  # sent before the new token: all must be acked, unsent again
            try:
                wait_for(lambda: acks.ids() >= set(upto), timeout=30.0)
            except AssertionError:
                missing = [e for e in upto if e not in acks.ids()]
                raise AssertionError(
                    f"{len(missing)} of {len(upto)} events sent before the take-over have no ack: "
                    f"{missing[:5]} (indices {[upto.index(m) for m in missing[:5]]})"
                ) from None
            caught_up = time.monotonic()
            sender.join(timeout=120.0)
            return {
                "token gone": tokens.gone.get(leader_zid, float("nan")) - killed,
                "standby token": at_token - killed,
                "all sent acked": caught_up - killed,
            }
        finally:
            for proc in (leader, standby):
                if proc.poll() is None:
                    end(proc, signal.SIGTERM)
                elif proc.stdout is not None:
                    proc.stdout.close()


def main() -> None:
    """Run the take-overs and print the timings."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--passages", type=int, default=40)
    parser.add_argument("--rate", type=float, default=80.0, help="events/s sent")
    args = parser.parse_args()
    rows = []
    for run in range(args.runs):
        with tempfile.TemporaryDirectory() as tmp:
            row = one_run(Path(tmp), args.passages, args.rate)
        rows.append(row)
        print(f"run {run + 1}: " + ", ".join(f"{k} {v:.2f} s" for k, v in row.items()), flush=True)
    for key in rows[0]:
        values = [r[key] for r in rows]
        print(f"{key}: median {statistics.median(values):.2f} s, max {max(values):.2f} s "
              f"(s after the SIGKILL, {len(rows)} runs)")


if __name__ == "__main__":
    main()
