"""``FleetDaemon`` in this process, the shares of a network and the fleet options (issue 18).

A fleet daemon's lines each keep a single daemon's guarantees: their own state directory and
lock, their own journal (exact recovery after a restart), their own liveliness token (all
naming the one session) and the single-holder refusal at start; a start is all or nothing.
"""

import hashlib
import itertools
import json
import sqlite3
from contextlib import closing
from pathlib import Path

import pytest
import zenoh

from schemas.line import LineConfig
from services.bus.client import TwinClient
from services.bus.ports import free_loopback_port
from services.cli.main import main
from services.core.handler import TwinHandler
from services.daemon.daemon import DaemonError
from services.daemon.multi import (
    FleetDaemon,
    Share,
    line_metres,
    line_settings,
    network_share,
    parse_share,
    split_shares,
)
from services.daemon.settings import DaemonSettings
from services.daemon.startup import handler_settings
from services.daemon.state_lock import StateDirLocked
from services.tools.traffic_day import generate_day
from tests.services.daemon.fleet_rig import DAY, line_config, write_network
from tests.services.zenoh_util import client_config, listen_settings, wait_for
from twin.line_model import LineModel
from twin.model import TwinModel


def config(index: int, km: float = 1.5) -> LineConfig:
    """Line ``L<index>`` of ``km`` km (double track)."""
    return LineConfig.model_validate(line_config(index, length_m=1000.0 * km))


def settings(state_dir: Path, port: int) -> DaemonSettings:
    """A daemon listening on ``port``, no MCAP logs, no clock checks (an old day)."""
    return DaemonSettings(state_dir=state_dir, zenoh=listen_settings(port), mcap_log=False,
                          max_future_skew_s=None)


def inputs(line: LineModel, seed: int) -> list[tuple[str, bytes]]:
    """(kind, payload) of a generated day's inputs, in sending order."""
    return [(r.kind, r.payload) for r in generate_day(line, DAY, seed=seed).inputs]


def digest(handler: TwinHandler) -> tuple[int, str]:
    """(seq, SHA-256 of the exact model state)."""
    return handler.seq, hashlib.sha256(handler.model.snapshot().to_bytes()).hexdigest()


def test_each_line_has_its_own_state_dir_token_and_journal_and_comes_back_exactly(
    tmp_path: Path,
) -> None:
    lines = [config(1), config(2, 2.0)]
    port = free_loopback_port()
    fleet = FleetDaemon(settings(tmp_path, port), lines)
    sent = {c.id: inputs(LineModel(c), seed) for seed, c in enumerate(lines, 1)}
    expected = {}
    for c in lines:  # independently: the same inputs through a plain handler
        handler = TwinHandler(TwinModel(LineModel(c)), handler_settings(fleet.settings))
        for kind, payload in sent[c.id]:
            handler.handle_raw(kind, payload)  # type: ignore[arg-type]
        expected[c.id] = digest(handler)
    fleet.start()
    try:
        assert sorted(p.name for p in tmp_path.iterdir()) == ["L01", "L02"]
        assert all((tmp_path / n / "journal.sqlite3").is_file() for n in ("L01", "L02"))
        with zenoh.open(client_config(port)) as viewer:
            holders = {c.id: TwinClient(viewer, c.id, 5.0).holder() for c in lines}
            assert set(holders.values()) == {str(fleet.session.zid())}  # type: ignore[union-attr]
            for c in lines:
                for kind, payload in sent[c.id]:
                    fleet.daemons[c.id].submit(c.id, kind, payload)  # type: ignore[arg-type]

            def applied() -> bool:
                return all(fleet.daemons[c.id].read(c.id, digest) == expected[c.id] for c in lines)
            wait_for(applied, 30.0, "every input applied on its line")
    finally:
        fleet.stop()
    # each line's journal holds its own events only, all of them
    for c in lines:
        with closing(sqlite3.connect(tmp_path / c.id / "journal.sqlite3")) as db:
            rows = db.execute("SELECT line, COUNT(*) FROM events GROUP BY line").fetchall()
        assert rows == [(c.id, len(sent[c.id]))]
    again = FleetDaemon(settings(tmp_path, free_loopback_port()), lines)
    again.start()
    try:
        for c in lines:
            assert again.daemons[c.id].read(c.id, digest) == expected[c.id]
    finally:
        again.stop()


def test_a_locked_line_refuses_the_fleet_and_frees_the_lines_it_had_taken(tmp_path: Path) -> None:
    port = free_loopback_port()
    holder = FleetDaemon(settings(tmp_path, port), [config(1)])
    try:
        with pytest.raises(StateDirLocked, match="L01") as refused:
            FleetDaemon(settings(tmp_path, port), [config(2), config(1)])
        # L02 freed at once, not when the half-made fleet is collected (the traceback kept
        # here holds it)
        FleetDaemon(settings(tmp_path, port), [config(2)]).daemons["L02"].release()
        assert refused.traceback
    finally:
        holder.daemons["L01"].release()


def test_a_line_served_elsewhere_stops_the_whole_start_and_frees_every_line(tmp_path: Path) -> None:
    port = free_loopback_port()
    first = FleetDaemon(settings(tmp_path / "a", port), [config(2)])
    first.start()
    try:
        # a second process, on the first one's network, asked for L01 and L02 (held by the
        # first): L01 starts (lines start in name order), then L02 is refused
        joined = settings(tmp_path / "b", free_loopback_port()).model_copy(update={
            "zenoh": listen_settings(free_loopback_port()).model_copy(
                update={"connect": (f"tcp/127.0.0.1:{port}",)})})
        second = FleetDaemon(joined, [config(1), config(2)])
        with pytest.raises(DaemonError, match="'L02' is already served"):
            second.start()
        with zenoh.open(client_config(port)) as viewer:
            assert TwinClient(viewer, "L01", 1.0).holders() == []  # L01's token withdrawn
        FleetDaemon(joined, [config(1)]).daemons["L01"].release()  # and its lock freed
    finally:
        first.stop()


def test_shares_are_balanced_by_track_metres_whatever_the_order() -> None:
    km = {1: 2.0, 2: 5.0, 3: 1.0, 4: 3.0, 5: 4.0, 6: 3.0}  # name order is not length order
    configs = [config(i, k) for i, k in km.items()]
    assert [line_metres(c) for c in configs] == [2000.0 * k for k in km.values()]  # two tracks
    # by hand, longest first to the lighter share (ties: lower name first, lower share):
    # L02 5 -> A (5), L05 4 -> B (4), L04 3 -> B (7), L06 3 -> A (8), L01 2 -> B (9),
    # L03 1 -> A (9)
    expected = [["L02", "L03", "L06"], ["L01", "L04", "L05"]]
    for order in itertools.permutations(configs, 6):
        if order[0].id not in ("L01", "L03"):
            continue  # a sample of the orders is enough
        assert [[c.id for c in s] for s in split_shares(list(order), 2)] == expected
    three = split_shares(configs, 3)
    assert sorted(c.id for s in three for c in s) == [c.id for c in configs]
    assert [sum(km[int(c.id[1:])] for c in s) for s in three] == [6.0, 6.0, 6.0]


def test_a_share_is_k_of_n_or_a_clear_error(tmp_path: Path) -> None:
    assert parse_share("2/3") == Share(2, 3)
    for bad in ("0/3", "4/3", "1/0", "a/b", "1-2", "", "1/2/3"):
        with pytest.raises(ValueError, match="--share"):
            parse_share(bad)
    write_network(tmp_path, 2)
    assert [c.id for c in network_share(tmp_path, Share(1, 1))] == ["L01", "L02"]
    with pytest.raises(DaemonError, match="share 3 of 3 is empty; use at most 2 shares"):
        network_share(tmp_path, Share(3, 3))
    with pytest.raises(DaemonError, match="no lines/ folder"):
        network_share(tmp_path / "nowhere", Share(1, 1))


@pytest.mark.parametrize(("argv", "said"), [
    (["daemon", "--share", "1/2"], "--share K/N splits the lines of --network DIR"),
    (["daemon", "--config", "demo", "--line", "demo"], "either with --config or with --line"),
    (["daemon", "--line", "demo", "--as-line", "x"], "--as-line renames the one line"),
    (["daemon"], "give the lines: --config LINE, --line LINE or --network DIR"),
    (["daemon", "--network", "NET", "--share", "9/9"], "share 9 of 9 is empty"),
    (["daemon", "--network", "NET", "--share", "x"], "expected K/N"),
    (["daemon", "--line", "demo", "--http", "127.0.0.1:0"], "serves no API in its process"),
    (["api", "--network", "NET", "--share", "0/2", "--connect", "tcp/127.0.0.1:1"],
     "expected 1 <= K <= N"),
])
def test_fleet_options_refuse_what_they_cannot_do(
    argv: list[str], said: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    if "NET" in argv:
        (tmp_path / "lines").mkdir()
        (tmp_path / "lines" / "L01.yaml").write_text(json.dumps(line_config(1, length_m=1500.0)))
        argv = [str(tmp_path) if a == "NET" else a for a in argv]
    assert main([*argv, "--state-dir", str(tmp_path / "state")] if argv[0] == "daemon"
                else argv) == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err
    assert not (tmp_path / "state").exists()  # refused before any state directory is made


def test_a_lines_settings_put_its_state_and_logs_below_the_given_directories(tmp_path: Path) -> None:
    base = settings(tmp_path / "state", 7447).model_copy(update={"log_dir": tmp_path / "logs"})
    own = line_settings(base, "L07")
    assert (own.state_dir, own.log_dir, own.mcap_dir) == (
        tmp_path / "state" / "L07", tmp_path / "logs" / "L07", tmp_path / "logs" / "L07")
    assert line_settings(settings(tmp_path, 7447), "L07").mcap_dir == tmp_path / "L07" / "mcap"
    assert own.model_dump(exclude={"state_dir", "log_dir"}) == base.model_dump(
        exclude={"state_dir", "log_dir"})
