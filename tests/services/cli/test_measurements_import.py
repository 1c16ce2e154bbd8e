"""``lubtwin measurements import`` into a running daemon over real Zenoh, and into a journal.

The daemon starts from an empty state (no train has run): every gauge-face prediction is
``mu_dry`` and every top-of-rail one the tread's ``mu_dry``, so each residual is
``mu - mu_dry``, worked out here from the rows by hand.
"""

import datetime as dt
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from schemas.loading import load_line
from services.cli.main import main
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for

LINE = load_line("demo")
MU_DRY = 0.45  # seed 000, SPEC section 1 (gauge face, dry)
BOGOTA = dt.timezone(dt.timedelta(hours=-5))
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
             late_s: float = 3600.0) -> Path:
    """Rows (chainage, mu, interface) on T1's right rail in C4, a minute apart, an hour ago."""
    start = dt.datetime.now(BOGOTA).replace(microsecond=0) - dt.timedelta(seconds=late_s)
    lines = [f"{(start + dt.timedelta(minutes=i)).isoformat()},T1,right,{x},{face},{mu},0.02,"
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
