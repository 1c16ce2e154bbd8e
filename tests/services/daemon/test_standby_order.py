"""A standby applies events in its leader's order, whatever order they reach it in.

Two daemons in this process on real Zenoh (loopback): the leader takes the demo day's events
in order (``submit``, not over the bus); the standby gets the same events in reverse order
(through its inbound path, as bus callbacks would hand them over) and the leader's acks over
the bus. Reversed, most passages would be beyond the reorder window and applied late: applied
in arrival order the state would differ. The standby's full state (``TwinHandler.snapshot``
bytes: model, seq, history, counters) must equal the leader's, and so must what its journal
restores. Then the leader applies events
the standby never receives: after ``standby_gap_s`` the standby loads the leader's state.
"""

import time
from pathlib import Path

from schemas.events import LubricatorCommand
from schemas.loading import load_line
from services.bus.keys import LineKeys
from services.bus.settings import ZenohSettings
from services.core.state_codec import restore_handler
from services.daemon.daemon import Daemon, _Inbound
from services.daemon.settings import DaemonSettings
from services.daemon.startup import handler_settings
from tests.services.demo_day import demo_line, event_stream
from tests.services.zenoh_util import free_port, listen_settings, wait_for

PASSAGES = 24


def test_standby_state_equals_the_leaders_though_events_arrive_reversed(tmp_path: Path) -> None:
    events = event_stream(PASSAGES)
    first, rest = events[:-3], events[-3:]
    port = free_port()
    leader = Daemon(
        DaemonSettings(state_dir=tmp_path / "leader", zenoh=listen_settings(port), mcap_log=False),
        [load_line("demo")],
    )
    leader.start()
    try:
        hub = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
        standby = Daemon(
            DaemonSettings(state_dir=tmp_path / "standby", zenoh=hub, mcap_log=False,
                           standby=True, standby_gap_s=0.5),
            [load_line("demo")],
        )
        standby.start()
        try:
            assert standby.standby is not None and standby.standby.resyncs == 1  # at start
            keys = LineKeys("demo")
            for kind, _, payload in reversed(first):
                standby._enqueue(_Inbound("demo", kind, keys.event(kind), payload))  # type: ignore[arg-type]
            for kind, _, payload in first:
                leader.submit("demo", kind, payload)  # type: ignore[arg-type]
            wait_for(lambda: standby.read("demo", lambda h: h.seq) == len(first), timeout=60.0,
                     what="the standby at the leader's seq")
            mirrored = standby.read("demo", lambda h: h.snapshot())
            assert mirrored == leader.read("demo", lambda h: h.snapshot())
            assert standby.standby.resyncs == 1  # followed event by event, no state loaded
            assert standby.journal.last_pos("demo") == len(first)  # each journaled
            # what a restart would load: the snapshot it took of the leader's state at start
            # plus its journal after it, re-applied, is that state too
            saved = standby.journal.latest_snapshot("demo")
            assert saved is not None and saved[0] == 0
            restarted = restore_handler(demo_line(), saved[1], handler_settings(standby.settings))
            for entry in standby.journal.entries_after("demo", saved[0]):
                restarted.handle_raw(entry.kind, entry.payload, entry.topic)  # type: ignore[arg-type]
            assert restarted.snapshot() == mirrored

            # events the standby never gets: a gap, closed by the leader's state
            for kind, _, payload in rest:
                leader.submit("demo", kind, payload)  # type: ignore[arg-type]
            wait_for(lambda: standby.read("demo", lambda h: h.seq) == len(events), timeout=60.0,
                     what="the standby at the leader's seq after the gap")
            assert standby.standby.resyncs == 2
            assert standby.read("demo", lambda h: h.snapshot()) == leader.read(
                "demo", lambda h: h.snapshot()
            )
            assert standby.standby.following
            # a command to a standby is refused, not applied
            refused = standby.submit_command("demo", None)  # type: ignore[arg-type]
            assert not refused["accepted"] and "hot standby" in str(refused["reason"])
        finally:
            standby.stop()
    finally:
        leader.stop()


def test_a_command_reaching_only_the_leader_is_taken_from_its_state_at_once(tmp_path: Path) -> None:
    """A command comes to the leader as a query, never on the bus: on its ack the standby loads
    the leader's state at once, not after the gap time (60 s here)."""
    key = "standby-test-key-Vq3xM9bT7kLw2ZpR8yN4cHs6JdF1aGe0"
    events = event_stream(4)
    port = free_port()
    leader = Daemon(
        DaemonSettings(state_dir=tmp_path / "leader", zenoh=listen_settings(port), mcap_log=False,
                       command_key=key),
        [load_line("demo")],
    )
    leader.start()
    try:
        hub = ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
        standby = Daemon(
            DaemonSettings(state_dir=tmp_path / "standby", zenoh=hub, mcap_log=False,
                           standby=True, standby_gap_s=60.0),
            [load_line("demo")],
        )
        standby.start()
        try:
            assert standby.standby is not None
            keys = LineKeys("demo")
            for kind, _, payload in events:
                standby._enqueue(_Inbound("demo", kind, keys.event(kind), payload))  # type: ignore[arg-type]
                leader.submit("demo", kind, payload)  # type: ignore[arg-type]
            wait_for(lambda: standby.read("demo", lambda h: h.seq) == len(events), timeout=30.0,
                     what="the standby following the events")
            time_ns = leader.read("demo", lambda h: h.watermark_ns)
            command = LubricatorCommand(command_id="standby-cmd-1", time_ns=time_ns,
                                        lubricator="T1-C4-1", enabled=False)
            assert leader.submit_command("demo", command)["accepted"]
            started_at = time.monotonic()
            wait_for(lambda: standby.read("demo", lambda h: h.seq) == len(events) + 1,
                     timeout=20.0, what="the standby at the command's seq")
            print(f"\nstandby: a command taken from the leader's state "
                  f"{time.monotonic() - started_at:.2f} s after it was accepted")
            assert standby.standby.resyncs == 2
            assert standby.read("demo", lambda h: h.snapshot()) == leader.read(
                "demo", lambda h: h.snapshot()
            )
        finally:
            standby.stop()
    finally:
        leader.stop()
