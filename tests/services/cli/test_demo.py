"""The README's main command: the whole demo, run twice, each from a fresh state."""

import subprocess
import sys
from pathlib import Path

from tests.services.zenoh_util import free_port

ROOT = Path(__file__).resolve().parents[3]


def run_demo(state_dir: Path) -> str:
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli.main", "demo", "--asap", "--exit-after-replay",
         "--http", f"127.0.0.1:{free_port()}", "--state-dir", str(state_dir)],
        cwd=ROOT, capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_demo_replays_the_bundled_day_and_runs_again_from_a_fresh_state(tmp_path: Path) -> None:
    first = run_demo(tmp_path / "state")
    assert "live page:  http://127.0.0.1:" in first and "Ctrl-C" in first
    assert "390 passage" in first and "0 rejected, 0 unanswered" in first
    assert "0 duplicates" in first
    second = run_demo(tmp_path / "state")  # the same again: the old state was wiped
    assert "0 duplicates" in second and "390 passage" in second
    assert (tmp_path / "state" / "journal.sqlite3").exists()
