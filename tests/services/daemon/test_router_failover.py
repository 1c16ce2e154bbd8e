"""Router failover: a router of a meshed pair is SIGKILLed mid-stream; its clients carry on.

Real processes on loopback: two meshed ``lubtwin router``s; a fleet daemon (two lines), the
API and a sender, each a Zenoh client given BOTH routers' endpoints, router 1 first (a client
joins the first endpoint that answers: all three start on router 1, checked for the sender by
its session's router id, against the watcher's on router 2 only). Router 1 is SIGKILLed once
a third of the events are acked. Zenoh's client mode reconnects by itself to the next
endpoint of its ``connect/endpoints`` (``connect/retry``: every ``--reconnect-max-s`` at
most). What is lost is what was in flight through the dead router, events and acks: the
sender sees the lines' tokens go and come back (for some milliseconds: counted by
``DaemonPresence.losses``) and re-sends what has no ack (``services.tools.replay.bus``); the
daemon answers re-sends of what it applied as duplicates. Checked against independent results:

- every event of each day file is answered by an ack (its own, or its re-send's duplicate
  ack), none unanswered, none rejected;
- each line's end state, asked over router 2, equals an offline replay of its day file (model
  digest), and its seq equals the offline one (no event applied twice);
- the API, which also lost its router, answers every line's last event at that seq;
- the sender's session is on router 2 after the kill.
"""

import hashlib
import json
import urllib.request
from pathlib import Path

import zenoh

from services.bus.client import TwinClient
from services.bus.ports import free_loopback_port
from services.bus.settings import ZenohSettings
from services.tools.replay.day import open_day
from services.tools.replay.offline import replay_offline
from tests.services.daemon.fleet_rig import (
    lubtwin,
    processes,
    replay_killing,
    router,
    write_network,
)
from tests.services.daemon.test_fleet import model_digest
from tests.services.zenoh_util import Collector, wait_for

LINES = 2


def both(first: int, second: int) -> list[str]:
    """Zenoh arguments of a client given both routers' endpoints, ``first`` first."""
    return ["--mode", "client", "--connect", f"tcp/127.0.0.1:{first}",
            "--connect", f"tcp/127.0.0.1:{second}", "--reconnect-max-s", "0.5"]


def last_seq(http: int, line: str) -> int | None:
    """The API's ``state/last-event`` seq of ``line``; None if it does not answer 200."""
    url = f"http://127.0.0.1:{http}/v1/lines/{line}/state/last-event"
    try:
        with urllib.request.urlopen(url, timeout=10) as answer:  # noqa: S310 - loopback
            return int(json.loads(answer.read())["seq"])
    except (OSError, ValueError, KeyError):
        return None


def test_clients_of_both_routers_carry_on_when_one_is_killed_mid_stream(tmp_path: Path) -> None:
    net = tmp_path / "net"
    days = write_network(net, LINES, km=(1.0, 1.5), headway_min=6.0, hours=("06:00", "08:00"))
    offline = {}
    for day in days:  # independent of the bus: each day file through a fresh twin
        run = replay_offline(open_day(day))
        offline[run.line.id] = (run.handler.seq, run.line, sum(run.inputs.values()),
                                hashlib.sha256(run.handler.model.snapshot().to_bytes()).hexdigest())
    total = sum(v[2] for v in offline.values())
    ports = free_loopback_port(), free_loopback_port()
    http = free_loopback_port()
    with processes() as started:
        r1 = lubtwin(*router(ports[0]))
        started.append(r1)
        r2 = lubtwin(*router(ports[1], ports[0]))
        started.append(r2)
        started.append(lubtwin("daemon", "--network", str(net), "--state-dir",
                               str(tmp_path / "state"), *both(*ports)))
        started.append(lubtwin("api", "--network", str(net), "--http", f"127.0.0.1:{http}",
                               *both(*ports), ready="lubtwin api serving"))
        endpoints = tuple(f"tcp/127.0.0.1:{p}" for p in ports)
        settings = ZenohSettings(mode="client", connect=endpoints, reconnect_max_s=0.5)
        sender = zenoh.open(settings.zenoh_config())
        watcher = zenoh.open(ZenohSettings(mode="client", connect=endpoints[1:]).zenoh_config())
        try:
            (before,) = [str(z) for z in sender.info.routers_zid()]
            assert before not in [str(z) for z in watcher.info.routers_zid()]  # on router 1
            acks = Collector()
            watcher.declare_subscriber("lubtwin/*/acks", acks)
            result = replay_killing(days, sender, acks, total, r1, max_in_flight=8,
                                    what="the router loss")
            assert result.failures == {}
            assert [str(z) for z in sender.info.routers_zid()] == [
                str(z) for z in watcher.info.routers_zid()]  # now on router 2
            # the sender saw the outage (the tokens went with router 1) and re-sent
            assert sum(r.outages for r in result.reports.values()) >= 1
            for name, (seq, line, inputs, digest) in offline.items():
                report = result.reports[name]
                # an event whose ack died with router 1 is answered by its re-send's duplicate
                # ack (an ack that was only late comes twice: acks >= events)
                assert report.acks >= inputs and (report.errors, report.unanswered) == (0, 0), (
                    report.lines())
                bus = TwinClient(watcher, name, timeout_s=10.0)
                answer = bus.require_snapshot()
                assert answer.seq == seq, name  # every event applied once
                assert model_digest(line, answer.data) == digest, name
            wait_for(lambda: all(last_seq(http, n) == v[0] for n, v in offline.items()), 30.0,
                     "the API (its router killed too) at every line's end state")
        finally:
            sender.close()  # type: ignore[no-untyped-call]
            watcher.close()  # type: ignore[no-untyped-call]
