"""A fleet on loopback: two meshed routers, three daemons sharing six lines, one API (issue 18).

Real processes (``lubtwin router``, ``lubtwin daemon --network DIR --share K/3``, ``lubtwin api
--network DIR``), every one in client mode to one of the two routers, a sender replaying a day
of every line at once (``services.tools.fleet_sender``) on a third session. Checked against
independent results: each line's end state against an offline replay of its day file (model
digest), the events acked against the events in the files, each line served by exactly the
daemon its share names (state directory on disk, token zid).
"""

import hashlib
import json
import urllib.request
from collections import Counter
from pathlib import Path

import zenoh

from services.bus.client import TwinClient
from services.bus.ports import free_loopback_port
from services.bus.settings import ZenohSettings
from services.core.state_codec import restore_handler
from services.daemon.multi import network_share, parse_share
from services.tools.fleet_sender import replay_network
from services.tools.replay.day import open_day
from services.tools.replay.offline import replay_offline
from tests.services.daemon.fleet_rig import client, lubtwin, processes, router, write_network
from tests.services.zenoh_util import Collector, wait_for
from twin.line_model import LineModel

LINES = 6
DAEMONS = 3


def model_digest(line: LineModel, snapshot: bytes) -> str:
    """SHA-256 of the exact model state a handler snapshot holds."""
    return hashlib.sha256(restore_handler(line, snapshot).model.snapshot().to_bytes()).hexdigest()


def client_session(port: int) -> zenoh.Session:
    """A client session of the router on ``port`` (no listening, no multicast)."""
    settings = ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    return zenoh.open(settings.zenoh_config())


def get_json(url: str) -> object:
    """GET ``url`` from the API; the JSON body (a non-2xx status raises)."""
    with urllib.request.urlopen(url, timeout=30) as answer:  # noqa: S310 - loopback test URL
        assert answer.status == 200
        return json.loads(answer.read())


def test_three_daemons_two_routers_one_api_serve_six_lines_like_offline_replays(
    tmp_path: Path,
) -> None:
    net = tmp_path / "net"
    days = write_network(net, LINES)
    offline = {}
    for day in days:  # independent of the bus: each day file through a fresh twin
        run = replay_offline(open_day(day))
        offline[run.line.id] = (run.handler.seq, run.line,
                                hashlib.sha256(run.handler.model.snapshot().to_bytes()).hexdigest(),
                                sum(run.inputs.values()))
    shares = {k: [c.id for c in network_share(net, parse_share(f"{k}/{DAEMONS}"))]
              for k in range(1, DAEMONS + 1)}
    assert sorted(sum(shares.values(), [])) == sorted(offline)  # every line in one share
    ports = free_loopback_port(), free_loopback_port()
    http = free_loopback_port()
    with processes() as started:
        started.append(lubtwin(*router(ports[0])))
        started.append(lubtwin(*router(ports[1], ports[0])))  # meshed: connects to the first
        daemons = {}
        for k in shares:  # spread: daemon k on router k mod 2
            proc = lubtwin("daemon", "--network", str(net), "--share", f"{k}/{DAEMONS}",
                           "--state-dir", str(tmp_path / f"daemon{k}"), *client(ports[k % 2]))
            started.append(proc)
            daemons[k] = proc
        api = lubtwin("api", "--network", str(net), "--http", f"127.0.0.1:{http}",
                      *client(ports[0]), ready="lubtwin api serving")
        started.append(api)
        viewer = client_session(ports[1])
        sender = client_session(ports[0])
        try:
            summaries = Collector()
            viewer.declare_subscriber("lubtwin/*/summary", summaries)
            result = replay_network(days, sender, max_in_flight=16)
            assert result.failures == {}
            for name, report in result.reports.items():
                seq, _, _, inputs = offline[name]
                assert (report.events_sent, report.acks, report.errors, report.unanswered,
                        report.duplicates) == (inputs, inputs, 0, 0, 0), (name, report.lines())
                assert len(result.latencies_s[name]) == inputs
                assert report.last_seq == seq
            assert set(result.reports) == set(offline)
            # each line's end state, asked over the other router, equals its offline replay
            holders = {}
            for name, (seq, line, digest, _) in offline.items():
                bus = TwinClient(viewer, name, timeout_s=10.0)
                answer = bus.require_snapshot()
                assert answer.seq == seq
                assert model_digest(line, answer.data) == digest, name
                holders[name] = bus.holder()
            # a daemon process is one session: the lines of a share name one zid, shares differ
            zids = {k: {holders[n] for n in names} for k, names in shares.items()}
            assert all(len(z) == 1 for z in zids.values()) and len(set.union(*zids.values())) == DAEMONS
            # the subscriber to lubtwin/*/summary saw every line, the last at its end state
            def newest() -> dict[str, int]:
                seen: dict[str, int] = {}
                for key, payload, _ in list(summaries.samples):
                    seen[key.split("/")[1]] = json.loads(payload)["seq"]
                return seen
            wait_for(lambda: newest() == {n: v[0] for n, v in offline.items()}, 10.0,
                     "a summary of every line at its end state")
            # one API process answers for every line, at the state the daemons hold
            base = f"http://127.0.0.1:{http}/v1/lines"
            wait_for(lambda: _ready(http), 30.0, "the API ready for every line")
            listed = get_json(base)
            assert isinstance(listed, list) and sorted(x["id"] for x in listed) == sorted(offline)
            for name, (seq, *_rest) in offline.items():
                last = get_json(f"{base}/{name}/state/last-event")
                assert isinstance(last, dict) and last["seq"] == seq and last["line"] == name
        finally:
            sender.close()  # type: ignore[no-untyped-call]
            viewer.close()  # type: ignore[no-untyped-call]
    # on disk: a state directory (journal) per line, in its share's daemon directory only
    for k, names in shares.items():
        journals = {p.parent.name for p in (tmp_path / f"daemon{k}").glob("*/journal.sqlite3")}
        assert journals == set(names)
        for name in names:  # and each line's own MCAP day log in its own directory
            assert list((tmp_path / f"daemon{k}" / name / "mcap").glob("**/*.mcap")), name
    counts = Counter(p.parent.name for p in tmp_path.glob("daemon*/*/journal.sqlite3"))
    assert counts == Counter(dict.fromkeys(offline, 1))


def _ready(http: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{http}/ready", timeout=10) as answer:  # noqa: S310
            return bool(answer.status == 200)
    except OSError:
        return False
