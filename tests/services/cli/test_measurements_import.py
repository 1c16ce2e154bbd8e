"""``lubtwin measurements import`` into a running daemon over real Zenoh, and into a journal.

The daemon starts from an empty state (no train has run): every gauge-face prediction is
``mu_dry`` and every top-of-rail one the tread's ``mu_dry``, so each residual is
``mu - mu_dry``, worked out here from the rows by hand.
"""

import datetime as dt
import json
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from schemas.loading import load_line
from services.cli.main import main
from services.core.inputs import passage_event
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.traffic import passages_for_day

LINE = load_line("demo")
MU_DRY = 0.45  # seed 000, SPEC section 1 (gauge face, dry)
BOGOTA = dt.timezone(dt.timedelta(hours=-5))
NS = 1_000_000_000
HEAD = "time,track,rail,chainage_m,interface,mu,sigma,instrument\n"


def start_daemon(state: Path, port: int) -> Daemon:
    settings = DaemonSettings(state_dir=state, zenoh=listen_settings(port), mcap_log=False,
                              max_future_skew_s=3600.0)  # the tests' environment allows a year
    daemon = Daemon(settings, [LINE])
    daemon.start()
    return daemon


@pytest.fixture
def running(tmp_path: Path) -> Iterator[tuple[Daemon, int, Path]]:
    port = free_port()
    daemon = start_daemon(tmp_path / "state", port)
    try:
        yield daemon, port, tmp_path / "state"
    finally:
        daemon.stop()


def campaign(tmp_path: Path, rows: list[tuple[float, float, str]], *, name: str = "c4.csv",
             late_s: float = 3600.0, step_s: float = 60.0) -> Path:
    """Rows (chainage, mu, interface) on T1's right rail in C4, a minute apart, an hour ago."""
    start = dt.datetime.now(BOGOTA).replace(microsecond=0) - dt.timedelta(seconds=late_s)
    lines = [f"{(start + dt.timedelta(seconds=i * step_s)).isoformat()},T1,right,{x},{face},{mu},0.02,"
             "hand_tribometer\n" for i, (x, mu, face) in enumerate(rows)]
    path = tmp_path / name
    path.write_text(HEAD + "".join(lines))
    return path


def run(*argv: str) -> int:
    return main(["measurements", "import", *argv])


def test_publish_acks_residuals_and_reimport_is_duplicates(
    running: tuple[Daemon, int, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    daemon, port, _ = running
    rows = [(720.0, 0.16, "gauge_face"), (800.0, 0.21, "gauge_face"), (880.0, 0.29, "gauge_face"),
            (960.0, 0.38, "gauge_face"), (800.0, 0.38, "top_of_rail")]
    path = campaign(tmp_path, rows)
    bus = ["--connect", f"tcp/127.0.0.1:{port}", "--no-multicast"]
    tor_dry = daemon.read("demo", lambda h: h.model.line.params.top_of_rail.mu_dry)
    with zenoh.open(client_config(port)) as session:
        seen = Collector()
        watcher = session.declare_subscriber("lubtwin/demo/residuals", seen)
        time.sleep(0.3)
        assert run(str(path), "--publish", "--line", "demo", *bus) == 0
        out = capsys.readouterr().out
        wait_for(lambda: seen.count() >= 5, what="5 residuals on lubtwin/demo/residuals")
        watcher.undeclare()
    assert "sent 5 readings to lubtwin/demo/events/measurement: 5 applied, 0 duplicates" in out
    gauge = [mu - MU_DRY for _, mu, face in rows if face == "gauge_face"]
    bias, rms = sum(gauge) / 4, math.sqrt(sum(r * r for r in gauge) / 4)
    assert f"T1 C4 gauge_face mu: 4 readings, bias {bias:+.4f}, rms {rms:.4f}" in out
    assert f"T1 C4 top_of_rail mu: 1 readings, bias {0.38 - tor_dry:+.4f}" in out
    published = sorted(seen.json(), key=lambda r: r["time_ns"])
    for residual, (x, mu, face) in zip(published, rows, strict=True):
        dry = MU_DRY if face == "gauge_face" else tor_dry
        assert (residual["chainage_m"], residual["interface"], residual["curve"]) == (x, face, "C4")
        assert residual["measured"] == mu and residual["predicted"] == pytest.approx(dry, abs=1e-12)
        assert residual["residual"] == pytest.approx(mu - dry, abs=1e-12)
        assert residual["normalised"] == pytest.approx((mu - dry) / 0.02, abs=1e-9)
    held = daemon.read("demo", lambda h: set(h.residuals.residuals))
    assert {r["event_id"] for r in published} == held
    # the same file again, under another name: every reading is a duplicate, nothing doubles
    again = tmp_path / "again.csv"
    again.write_bytes(path.read_bytes())
    assert run(str(again), "--publish", "--line", "demo", *bus) == 0
    out = capsys.readouterr().out
    assert "5 readings to lubtwin/demo/events/measurement: 0 applied, 5 duplicates" in out
    assert daemon.read("demo", lambda h: len(h.residuals)) == 5


def test_rejected_rows_are_listed_with_the_twins_reason(
    running: tuple[Daemon, int, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    _, port, _ = running
    fine = campaign(tmp_path, [(720.0, 0.2, "gauge_face")], name="fine.csv")
    ahead = campaign(tmp_path, [(730.0, 0.2, "gauge_face")], name="ahead.csv", late_s=-3 * 3600.0)
    path = tmp_path / "mixed.csv"
    path.write_text(fine.read_text() + ahead.read_text().removeprefix(HEAD))
    code = run(str(path), "--publish", "--line", "demo", "--connect", f"tcp/127.0.0.1:{port}",
               "--no-multicast")
    out = capsys.readouterr().out
    assert code == 1, out
    assert "1 applied, 0 duplicates (held already), 1 rejected, 0 unanswered" in out
    line = next(t for t in out.splitlines() if "row 3 (meas-3-" in t)
    assert "rejected:" in line and "ahead" in line


def test_check_and_bad_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = campaign(tmp_path, [(720.0, 0.2, "gauge_face"), (7200.0, 0.2, "gauge_face")])
    assert run(str(path), "--check") == 0  # the readings alone are fine
    assert "2 readings (2 friction), rows 2-3" in capsys.readouterr().out
    assert run(str(path), "--check", "--line", "demo") == 2
    err = capsys.readouterr().err
    assert f"{path} row 3, column chainage_m: 7200 m lies beyond the end of track T1" in err
    assert run(str(path), "--publish") == 2
    assert "--publish needs --line" in capsys.readouterr().err
    assert run(str(path), "--publish", "--line", "de*mo") == 2
    assert "the line id (--line) 'de*mo' holds '*'" in capsys.readouterr().err
    assert run(str(path), "--publish", "--line", "demo", "--max-in-flight", "0") == 2
    assert "--max-in-flight must be at least 1" in capsys.readouterr().err
    assert run(str(path), "--publish", "--line", "demo", "--answer-timeout", "nan") == 2
    assert "--answer-timeout must be seconds from 0 to 86400, got nan" in capsys.readouterr().err


def test_publish_without_a_twin(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = campaign(tmp_path, [(720.0, 0.2, "gauge_face")])
    port = free_port()
    assert run(str(path), "--publish", "--line", "demo", "--listen", f"tcp/127.0.0.1:{port}",
               "--no-multicast") == 2
    assert "no twin serves lubtwin/demo" in capsys.readouterr().err


def test_journal_import_into_a_stopped_daemon(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    state = tmp_path / "state"
    daemon = start_daemon(state, port)
    path = campaign(tmp_path, [(720.0, 0.16, "gauge_face"), (800.0, 0.21, "gauge_face")])
    try:
        assert run(str(path), "--journal", str(state)) == 2  # the daemon holds the lock
        assert "stop the daemon first" in capsys.readouterr().err
    finally:
        daemon.stop()
    assert run(str(path), "--journal", str(state)) == 0
    out = capsys.readouterr().out
    assert f"journaled 2 readings to the journal of {state}: 2 applied" in out
    assert run(str(path), "--journal", str(state)) == 0
    assert "0 applied, 2 duplicates" in capsys.readouterr().out
    daemon = start_daemon(state, free_port())
    try:
        kept = daemon.read("demo", lambda h: sorted(
            (r.chainage_m, r.residual) for r in h.residuals.residuals.values()))
    finally:
        daemon.stop()
    assert kept == [(720.0, pytest.approx(0.16 - MU_DRY)), (800.0, pytest.approx(0.21 - MU_DRY))]
    assert run(str(path), "--journal", str(tmp_path / "nothing")) == 2
    assert "no journal.sqlite3 here" in capsys.readouterr().err
    json.dumps(kept)  # plain numbers


def test_readings_older_than_the_roll_back_window_are_warned(
    running: tuple[Daemon, int, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    daemon, port, _ = running
    passage = passages_for_day(daemon.lines["demo"].line, dt.date(2026, 12, 14))[0]
    with zenoh.open(client_config(port)) as session:
        acks = Collector()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        time.sleep(0.3)
        session.put("lubtwin/demo/events/passage", passage_event(passage).model_dump_json())
        wait_for(lambda: acks.count() >= 1, what="the passage's ack")
    at = dt.datetime.fromtimestamp(passage.exit_time_ns // NS, dt.UTC)
    rows = [(at - dt.timedelta(minutes=m)).isoformat() for m in (60, 1)]  # an hour, a minute before
    path = tmp_path / "late.csv"
    path.write_text(HEAD + "".join(f"{t},T1,right,720,gauge_face,0.2,0.02,hand_tribometer\n" for t in rows))
    assert run(str(path), "--publish", "--line", "demo", "--connect", f"tcp/127.0.0.1:{port}",
               "--no-multicast") == 0
    out = capsys.readouterr().out
    assert "warning: 1 readings (rows 2) are older than the twin's roll-back window (120 s" in out
    assert "2 applied" in out


def test_inspections_and_energy_readings_go_through(
    running: tuple[Daemon, int, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    daemon, port, _ = running
    start = (dt.datetime.now(BOGOTA) - dt.timedelta(hours=1)).replace(microsecond=0)
    times = [(start + dt.timedelta(minutes=i)).isoformat() for i in range(3)]
    path = tmp_path / "kinds.csv"
    path.write_text(
        "kind,time,track,rail,chainage_m,from_m,to_m,interface,instrument,lubricant_seen,"
        "film_class,train_id,mass_kg,mean_speed_m_s,gradient,frontal_area_m2,"
        "catenary_voltage_v,power_w\n"
        f"inspection,{times[0]},T1,right,730,,,gauge_face,visual,yes,,,,,,,,\n"
        f"inspection,{times[1]},T1,right,,700,760,gauge_face,visual,,thin,,,,,,,\n"
        f"energy,{times[2]},T1,,,690,1010,,,,,R99,143000,12.5,0.002,9.8,1500,250000\n"
    )
    assert run(str(path), "--publish", "--line", "demo", "--connect", f"tcp/127.0.0.1:{port}",
               "--no-multicast") == 0
    out = capsys.readouterr().out
    assert "3 applied" in out
    # the empty twin has no grease: lubricant seen (1) against none predicted (0), and the
    # thin class's band centre against 0 g/m
    assert "T1 C4 gauge_face lubricant_seen: 1 readings, bias +1.0000" in out
    assert "T1 C4 gauge_face film_g_per_m: 1 readings" in out
    kept = daemon.read("demo", lambda h: {r.quantity: r.predicted for r in h.residuals.residuals.values()})
    assert kept == {"lubricant_seen": 0.0, "film_g_per_m": 0.0}


def test_publish_waits_for_a_twin_that_went_away_and_sends_again(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    from services.tools.measurements_file import read_measurement_rows
    from services.tools.measurements_publish import publish_readings

    port = free_port()
    state = tmp_path / "state"
    daemon = start_daemon(state, port)
    rows = [(690.0 + i * 0.5, 0.2, "gauge_face") for i in range(400)]
    readings = read_measurement_rows(campaign(tmp_path, rows, step_s=1.0))
    result: dict[str, object] = {}
    notes: list[str] = []

    def send() -> None:
        with zenoh.open(client_config(port)) as session:
            # a long answer timeout: only the twin coming back may trigger the re-send here
            result["report"] = publish_readings(session, "demo", readings, max_in_flight=1,
                                                daemon_wait_s=60.0, answer_timeout_s=600.0,
                                                notify=notes.append)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    try:
        wait_for(lambda: daemon.read("demo", lambda h: len(h.residuals)) >= 20, what="20 applied")
    finally:
        daemon.stop()
    time.sleep(1.0)
    daemon = start_daemon(state, port)  # the same state and port: the import carries on
    try:
        sender.join(timeout=60)
        assert not sender.is_alive(), "the import did not resume when the twin came back"
        report = result["report"]
        assert report.outages == 1 and report.complete, report.lines()  # type: ignore[attr-defined]
        statuses = {o.status for o in report.outcomes}  # type: ignore[attr-defined]
        assert statuses <= {"applied", "duplicate"}
        held = daemon.read("demo", lambda h: set(h.residuals.residuals))
        assert held == {r.event.event_id for r in readings}
        assert any("went away" in n for n in notes) and any("is back" in n for n in notes)
        text = "\n".join(report.lines())  # type: ignore[attr-defined]
        assert "the twin went away 1 time(s)" in text
    finally:
        daemon.stop()


def test_a_silent_twin_is_reported_not_waited_for_forever(tmp_path: Path) -> None:
    """A session holding the line's token but answering nothing: re-sent, then given up."""
    from services.bus.keys import LineKeys
    from services.tools.measurements_file import read_measurement_rows
    from services.tools.measurements_publish import PublishError, publish_readings

    port = free_port()
    silent = zenoh.open(listen_settings(port).zenoh_config())
    token = silent.liveliness().declare_token(LineKeys("demo").daemon_token(str(silent.zid())))
    readings = read_measurement_rows(campaign(tmp_path, [(720.0, 0.2, "gauge_face")] * 3))
    try:
        with zenoh.open(client_config(port)) as session:
            with pytest.raises(PublishError, match="stopped answering: 1 readings without an ack"):
                publish_readings(session, "demo", readings, max_in_flight=1, answer_timeout_s=0.3)
            report = publish_readings(session, "demo", readings, max_in_flight=8, answer_timeout_s=0.3)
        assert report.count("unanswered") == 3 and not report.complete
        assert report.resent == 2 * 3  # each sent three times in all
        assert "row 2 (meas-2-" in "\n".join(report.lines())
    finally:
        token.undeclare()
        silent.close()
