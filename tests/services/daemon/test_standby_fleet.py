"""Hot standby of a fleet daemon: one follower process for every line of a share (issue 18).

Real processes on loopback: a ``lubtwin router``; a leader ``lubtwin daemon --network DIR
--share 2/2`` and its standby ``lubtwin daemon --standby --network DIR --share 2/2`` (the same
lines: a ``Standby`` per line, each following that line's leader on the shared session), both
in client mode; a sender replaying every line's day at once. The leader is SIGKILLed once a
third of the events are acked; the sender goes on. Checked against independent results:

- the share has several lines, and after the kill every one of them is served by the
  standby's session (its token), none by another;
- every event of each day file is answered (its ack, a re-send's duplicate ack, or the ack
  the new leader sends again for the newest events it applied), none rejected or unanswered;
- each line's end state equals an offline replay of its day file (an uninterrupted run):
  the seq (no event lost or applied twice) and the model digest;
- the other share's line, served by another daemon, goes on untouched.
"""

import hashlib
from pathlib import Path

import zenoh

from services.bus.client import TwinClient
from services.bus.ports import free_loopback_port
from services.bus.settings import ZenohSettings
from services.daemon.multi import network_share, parse_share
from services.tools.replay.day import open_day
from services.tools.replay.offline import replay_offline
from tests.services.daemon.fleet_rig import (
    client,
    lubtwin,
    processes,
    replay_killing,
    router,
    write_network,
)
from tests.services.daemon.test_device_settings import snapshot_when_served
from tests.services.daemon.test_fleet import model_digest
from tests.services.zenoh_util import Collector, wait_for

LINES = 3


def test_a_fleet_standby_takes_over_every_line_of_the_share(tmp_path: Path) -> None:
    net = tmp_path / "net"
    days = write_network(net, LINES, km=(1.0, 1.4), headway_min=5.0, hours=("06:00", "07:40"))
    share = sorted(c.id for c in network_share(net, parse_share("2/2")))
    other = sorted(c.id for c in network_share(net, parse_share("1/2")))
    assert len(share) >= 2 and other  # a fleet standby of several lines; one line beside it
    offline = {}
    for day in days:  # independent of the bus: each day file through a fresh twin
        run = replay_offline(open_day(day))
        offline[run.line.id] = (run.handler.seq, run.line, sum(run.inputs.values()),
                                hashlib.sha256(run.handler.model.snapshot().to_bytes()).hexdigest())
    total = sum(v[2] for v in offline.values())
    port = free_loopback_port()
    with processes() as started:
        started.append(lubtwin(*router(port)))
        fleet = ["--network", str(net), *client(port)]
        leader = lubtwin("daemon", *fleet, "--share", "2/2", "--state-dir", str(tmp_path / "lead"))
        started.append(leader)
        started.append(lubtwin("daemon", *fleet, "--share", "1/2",
                               "--state-dir", str(tmp_path / "other")))
        standby = lubtwin("daemon", *fleet, "--share", "2/2", "--standby",
                          "--state-dir", str(tmp_path / "standby"))
        started.append(standby)
        settings = ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        sender = zenoh.open(settings.zenoh_config())
        try:
            before = {n: TwinClient(sender, n, timeout_s=5.0).holder() for n in share}
            assert len(set(before.values())) == 1  # one leader session serves the share
            acks = Collector()
            sender.declare_subscriber("lubtwin/*/acks", acks)
            result = replay_killing(days, sender, acks, total, leader, max_in_flight=4,
                                    what="the leader's loss")
            assert result.failures == {}
            # the events can all be answered before the standby has taken over every line
            # (a line whose last events the old leader acked): its take-over is given time
            def taken_over() -> bool:
                holders = {n: TwinClient(sender, n, timeout_s=5.0).holders() for n in share}
                return all(h and h != [before[n]] for n, h in holders.items())
            wait_for(taken_over, timeout=30.0, what="the standby serving every line of the share")
            after = {n: TwinClient(sender, n, timeout_s=5.0).holder() for n in share}
            (new_leader,) = set(after.values())  # every line of the share: one session
            assert new_leader != before[share[0]]
            for name, (seq, line, inputs, digest) in offline.items():
                report = result.reports[name]
                # the new leader sends again the acks of its newest events: acks >= events
                assert report.acks >= inputs and (report.errors, report.unanswered) == (0, 0), (
                    name, report.lines())
                answer = snapshot_when_served(TwinClient(sender, name, timeout_s=5.0))
                assert answer.seq == seq, name  # none lost, none applied twice
                assert model_digest(line, answer.data) == digest, name
            assert all(result.reports[n].outages == 0 for n in other)  # untouched
        finally:
            sender.close()  # type: ignore[no-untyped-call]
    standby_journals = {p.parent.name for p in (tmp_path / "standby").glob("*/journal.sqlite3")}
    assert standby_journals == set(share)
