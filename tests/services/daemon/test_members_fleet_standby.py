"""A fleet daemon and a hot standby running the assimilation ensemble (8 members).

Both paths were written before the ensemble and had only run without members. Checked
against an independent in-process handler of the same line with the same members, fed the
same events once in order: the full handler state (model with its members, history,
reading horizon; ``encode_handler``) is the same bytes. The daemons snapshot often here
(every few events), so snapshots are written on the snapshot thread while events flow; every
snapshot kept is the reference's state at its sequence number, and a restart from the state
directory (snapshot + journal) comes back to the same state.
"""

import hashlib
import signal
import sqlite3
from contextlib import closing
from pathlib import Path

import zenoh

from schemas.line import LineConfig
from schemas.loading import load_line
from services.bus.client import TwinClient
from services.bus.ports import free_loopback_port
from services.bus.settings import ZenohSettings
from services.core.handler import TwinHandler
from services.core.state_codec import encode_handler, restore_handler
from services.daemon.journal import SNAPSHOT_DIR, read_snapshot_data
from services.daemon.multi import FleetDaemon
from services.daemon.settings import DaemonSettings
from services.daemon.startup import handler_settings
from services.tools.traffic_day import generate_day
from tests.services.daemon.fleet_rig import DAY, line_config
from tests.services.daemon.test_standby import Acks, Tokens, end, journaled_ids, started
from tests.services.demo_day import event_stream
from tests.services.zenoh_util import listen_settings, wait_for
from twin.ensemble import with_members
from twin.line_model import LineModel
from twin.model import TwinModel

MEMBERS = 8
BLOCK = zenoh.CongestionControl.BLOCK


def state_digest(handler: TwinHandler) -> tuple[int, str]:
    """(seq, SHA-256 of the full handler state, members included)."""
    return handler.seq, hashlib.sha256(encode_handler(handler)).hexdigest()


def reference_digests(
    line: LineModel, inputs: list[tuple[str, bytes]], settings: DaemonSettings | None = None,
) -> dict[int, str]:
    """The reference handler's state digest after each accepted event, by seq."""
    handler = TwinHandler(TwinModel(line), None if settings is None else handler_settings(settings))
    out = {0: state_digest(handler)[1]}
    for kind, payload in inputs:
        assert handler.handle_raw(kind, payload).accepted  # type: ignore[arg-type]
        out[handler.seq] = state_digest(handler)[1]
    return out


def snapshots_match(journal: Path, line: LineModel, want: dict[int, str]) -> int:
    """How many snapshots the journal keeps; each must be the reference's state at its seq,
    and that seq the number of events journaled up to the position it claims (every event
    here is accepted: the journal's n-th is the state's seq n)."""
    with closing(sqlite3.connect(f"file:{journal}?mode=ro", uri=True)) as db:
        rows = db.execute(
            "SELECT s.data, s.file, (SELECT COUNT(*) FROM events e WHERE e.pos <= s.pos) "
            "FROM snapshots s ORDER BY s.pos"
        ).fetchall()
    for blob, file, events_up_to in rows:
        data = read_snapshot_data(journal.parent / SNAPSHOT_DIR, blob, file)
        seq, digest = state_digest(restore_handler(line, data))
        assert seq == events_up_to, f"a snapshot of seq {seq} claims {events_up_to} events"
        assert want[seq] == digest, f"the snapshot at seq {seq} is not the state of that seq"
    return len(rows)


def fleet_settings(state_dir: Path, port: int) -> DaemonSettings:
    """A fleet line's settings: snapshots every few events, taken between small batches."""
    return DaemonSettings(
        state_dir=state_dir, zenoh=listen_settings(port), mcap_log=False,
        max_future_skew_s=None, ensemble_members=MEMBERS, snapshot_every=5, batch_max=3,
        snapshots_keep=50,
    )


def test_a_fleet_daemon_with_members_ends_in_the_reference_state_and_restarts_exactly(
    tmp_path: Path,
) -> None:
    configs = [LineConfig.model_validate(line_config(i, length_m=1200.0)) for i in (1, 2)]
    lines = {c.id: LineModel(with_members(c, MEMBERS)) for c in configs}
    settings = fleet_settings(tmp_path, free_loopback_port())
    sent = {
        c.id: [(r.kind, r.payload) for r in generate_day(LineModel(c), DAY, seed=i).inputs]
        for i, c in enumerate(configs, 1)
    }
    want = {name: reference_digests(lines[name], sent[name], settings) for name in lines}
    final = {name: (max(w), w[max(w)]) for name, w in want.items()}
    fleet = FleetDaemon(settings, configs)
    fleet.start()
    try:
        for name, inputs in sent.items():
            for kind, payload in inputs:
                fleet.daemons[name].submit(name, kind, payload)  # type: ignore[arg-type]

        def applied() -> bool:
            return all(fleet.daemons[n].read(n, state_digest) == final[n] for n in lines)
        wait_for(applied, 60.0, "every input applied on its line")
    finally:
        fleet.stop()
    for name, line in lines.items():
        assert snapshots_match(tmp_path / name / "journal.sqlite3", line, want[name]) >= 2
    again = FleetDaemon(fleet_settings(tmp_path, free_loopback_port()), configs)
    again.start()
    try:
        for name in lines:
            assert again.daemons[name].read(name, state_digest) == final[name]
    finally:
        again.stop()


def test_a_standby_with_members_follows_and_takes_over_in_the_leaders_state(tmp_path: Path) -> None:
    events = event_stream(24)
    inputs = [(kind, payload) for kind, _, payload in events]
    line = LineModel(with_members(load_line("demo"), MEMBERS))
    want = reference_digests(line, inputs)
    members = ("--ensemble-members", str(MEMBERS))
    port = free_loopback_port()
    hub = ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    with zenoh.open(hub.zenoh_config()) as session:
        acks, tokens = Acks(), Tokens()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        session.liveliness().declare_subscriber("lubtwin/demo/daemon/*", tokens, history=True)
        client = TwinClient(session, "demo", timeout_s=10.0)
        leader = started(port, tmp_path / "leader", *members)
        standby = None
        try:
            wait_for(lambda: bool(tokens.put), timeout=30.0, what="the leader's token")
            (leader_zid,) = list(tokens.put)
            standby = started(port, tmp_path / "standby", "--standby", *members)
            publishers = {kind: session.declare_publisher(f"lubtwin/demo/events/{kind}",
                                                          congestion_control=BLOCK)
                          for kind in ("passage", "dispense")}
            wait_for(lambda: all(p.matching_status.matching for p in publishers.values()),
                     what="the daemons' subscribers")
            for kind, payload in inputs:
                publishers[kind].put(payload)
            wait_for(lambda: len(acks.ids()) == len(events), timeout=60.0, what="every event acked")
            end(leader, signal.SIGTERM)  # a clean stop: the standby takes over
            wait_for(lambda: bool(set(tokens.put) - {leader_zid}), timeout=30.0,
                     what="the standby's token")
            snapshot = client.require_snapshot()
            end(standby, signal.SIGTERM)
            standby = None
        finally:
            for proc in (leader, standby):
                if proc is not None and proc.poll() is None:
                    proc.kill()
                    proc.wait(timeout=30)
    taken_over = restore_handler(line, snapshot.data)
    assert taken_over.model.ensemble is not None
    assert state_digest(taken_over) == (len(events), want[len(events)])
    assert journaled_ids(tmp_path / "standby") == [event_id for _, event_id, _ in events]


def test_a_fleet_standby_takes_a_leaders_state_of_several_mib(tmp_path: Path) -> None:
    """A fleet standby that starts beside a leader with a day's state behind it takes that
    state as one message: 8 members after 24 passages make 3.5 MB, past the 1 MiB a
    daemon's session takes (with it the follower never started)."""
    events = event_stream(24)
    line = LineModel(with_members(load_line("demo"), MEMBERS))
    want = reference_digests(line, [(kind, payload) for kind, _, payload in events])
    port = free_loopback_port()
    common = {"mcap_log": False, "max_future_skew_s": None, "ensemble_members": MEMBERS}
    leader = FleetDaemon(DaemonSettings(
        state_dir=tmp_path / "leader", zenoh=listen_settings(port), **common), [load_line("demo")])
    leader.start()
    standby = None
    try:
        for kind, _, payload in events:
            leader.daemons["demo"].submit("demo", kind, payload)  # type: ignore[arg-type]
        final = (len(events), want[len(events)])
        wait_for(lambda: leader.daemons["demo"].read("demo", state_digest) == final, 60.0,
                 "every event applied by the leader")
        size = len(leader.daemons["demo"].read("demo", encode_handler))
        assert size > 2 << 20, size  # the case: several MiB
        standby = FleetDaemon(DaemonSettings(
            state_dir=tmp_path / "standby", standby=True, standby_wait_s=20.0,
            zenoh=ZenohSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",)),
            **common), [load_line("demo")])
        standby.start()  # raises if the leader's state never comes
        assert standby.daemons["demo"].read("demo", state_digest) == final
    finally:
        if standby is not None:
            standby.stop()
        leader.stop()
