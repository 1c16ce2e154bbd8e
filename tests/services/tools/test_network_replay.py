"""A network day: one day file per line, replayed offline on several processes as on one.

The network is small (three lines of 10-12 km, one morning hour) so the pools stay quick; the
full-size day is ``benchmarks/network.py``'s.
"""

import datetime as dt
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.cli.main import main
from services.log.reader import read_day
from services.tools.network.day import SEED_STRIDE, generate_network_day
from services.tools.network.generate import NetworkSettings, generate_network
from services.tools.network.manifest import NetworkError
from services.tools.replay.day import ReplayError, open_day
from services.tools.replay.offline import replay_offline
from services.tools.replay.outputs import day_totals
from services.tools.replay.overrides import load_overrides
from services.tools.replay.parallel import TOTAL_KEYS, replay_many, state_digest
from twin.line_model import LineModel

DAY = dt.date(2026, 12, 14)
HOURS = (dt.time(6, 30), dt.time(7, 30))


@pytest.fixture(scope="module")
def network_day(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("net")
    generate_network(root, seed=5,
                     settings=NetworkSettings(lines=3, min_km=10.0, max_km=12.0, daemons=2))
    generate_network_day(root, DAY, seed=2, jobs=2, hours=HOURS)
    return root


def arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        return {name: npz[name] for name in npz.files}


def test_one_day_file_per_line_made_on_two_cores_as_on_one(network_day: Path, tmp_path: Path) -> None:
    files = sorted((network_day / "days" / DAY.isoformat()).glob("*.mcap"))
    assert [f.stem for f in files] == ["n01", "n02", "n03"]
    # the same lines made again in this process, one by one: the same bytes
    generate_network(tmp_path, seed=5,
                     settings=NetworkSettings(lines=3, min_km=10.0, max_km=12.0, daemons=2))
    again = generate_network_day(tmp_path, DAY, seed=2, jobs=1, hours=HOURS)
    assert [Path(d.path).read_bytes() for d in again] == [f.read_bytes() for f in files]
    for k, (made, path) in enumerate(zip(again, files, strict=True)):
        day = read_day(path)
        assert day.config().id == path.stem == made.line
        assert made.seed == 2 * SEED_STRIDE + k
        passages = [r for r in day.inputs() if r.kind == "passage"]
        assert len(passages) == made.passages > 20  # about 40 trains in the hour on 2 tracks


def test_replay_on_two_processes_equals_one_and_each_line_alone(
    network_day: Path, tmp_path: Path,
) -> None:
    folder = network_day / "days" / DAY.isoformat()
    one = replay_many(folder, jobs=1)
    two = replay_many(folder, jobs=2, out=tmp_path / "out")
    assert one.digests() == two.digests()
    assert one.totals == two.totals  # the same bits: added up in line order
    # the pool's processes ran the lines, not this one; which of its two workers took which
    # line is the pool's scheduling (a worker still starting may find three short lines taken)
    workers = two.peak_rss_kib()
    assert 1 <= len(workers) <= 2 and os.getpid() not in workers
    assert {line.worker for line in one.lines} == {os.getpid()}  # jobs=1: in this process
    assert [line.line for line in two.lines] == ["n01", "n02", "n03"]
    expected = {key: 0.0 for key in TOTAL_KEYS}
    for line in two.lines:
        # each line replayed here, alone: the worker's end state and totals are its own
        run = replay_offline(open_day(Path(line.path)))
        written = arrays(tmp_path / "out" / line.line / "snapshot.npz")
        mine = np.load(io.BytesIO(run.handler.snapshot()), allow_pickle=False)
        assert sorted(written) == sorted(mine.files)
        for name in mine.files:
            assert np.array_equal(written[name], mine[name]), (line.line, name)
        totals = day_totals(run)
        assert line.totals["grease_g"] == totals["grease_g"] > 0.0
        assert line.passages == run.handler.counters.passages_applied
        for key in TOTAL_KEYS:
            expected[key] += float(totals[key])
    assert {k: two.totals[k] for k in TOTAL_KEYS} == expected
    assert two.totals["passages"] == sum(line.passages for line in two.lines)


def test_the_tracks_of_a_line_share_its_trains(network_day: Path) -> None:
    """Why the line is the unit of work: its trains run both tracks and keep their wheels.

    Trains circulate T1 -> T2 -> T1 (6 min turnaround) and carry the grease on their wheels
    from one passage to the next (``parameters.wheels``): the fleet's wheel state, like the
    handler's ordering, belongs to the line, so a line is replayed whole in one process.
    """
    day = open_day(network_day / "days" / DAY.isoformat() / "n01.mcap")
    tracks_of: dict[str, set[str]] = {}
    for record in day.inputs():
        if record.kind == "passage":
            event = json.loads(record.payload)
            tracks_of.setdefault(event["train_id"], set()).add(event["track"])
    assert any(tracks == {"T1", "T2"} for tracks in tracks_of.values())
    handler = replay_offline(day).handler
    fleet = handler.model.wheels
    assert any(train in fleet for train, tracks in tracks_of.items() if len(tracks) == 2)


def test_the_cli_replays_a_directory_on_jobs_processes(
    network_day: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    folder = network_day / "days" / DAY.isoformat()
    assert main(["replay", str(folder), "--offline", "--jobs", "2", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "3 lines" in out and "on 2 process(es)" in out
    report = json.loads((tmp_path / "network.json").read_text(encoding="utf-8"))
    one = replay_many(folder, jobs=1)
    assert {k: v["digest"] for k, v in report["lines"].items()} == one.digests()
    assert report["totals"] == one.totals
    for line in ("n01", "n02", "n03"):
        assert (tmp_path / line / "summary.json").exists()


def test_bad_directories_and_options_are_refused(
    network_day: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    folder = network_day / "days" / DAY.isoformat()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["replay", str(empty), "--offline", "--out", str(tmp_path / "o")]) == 2
    assert "holds no day files" in capsys.readouterr().err
    assert main(["replay", str(folder), "--offline", "--jobs", "0", "--out", str(tmp_path)]) == 2
    assert "--jobs must be within 1..256, got 0" in capsys.readouterr().err
    assert main(["replay", str(folder), "--offline"]) == 2
    assert "needs --out" in capsys.readouterr().err
    assert main(["replay", str(folder), "--offline", "--as-line", "x", "--out", str(tmp_path)]) == 2
    assert "--as-line applies to one day file" in capsys.readouterr().err
    assert main(["replay", str(folder / "n01.mcap"), "--jobs", "2"]) == 2
    assert "--jobs applies to --offline replays of a directory" in capsys.readouterr().err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "n01.mcap").write_bytes((folder / "n01.mcap").read_bytes())
    (broken / "zz.mcap").write_bytes(b"not an mcap file")
    assert main(["replay", str(broken), "--offline", "--out", str(tmp_path / "b")]) == 2
    assert "zz.mcap" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()  # nothing was run: the bad file was named first
    twice = tmp_path / "twice"
    twice.mkdir()
    for name in ("a.mcap", "b.mcap"):
        (twice / name).write_bytes((folder / "n01.mcap").read_bytes())
    with pytest.raises(ReplayError, match="both days of line n01"):
        replay_many(twice, jobs=1)
    with pytest.raises(NetworkError, match="already holds day files"):
        generate_network_day(network_day, DAY, seed=2, jobs=1, hours=HOURS)
    with pytest.raises(NetworkError, match="no lines"):
        generate_network_day(network_day, dt.date(2026, 12, 15), lines=("nope",))


def test_a_what_if_of_the_network_day_on_two_processes(network_day: Path, tmp_path: Path) -> None:
    """An override file over every line (patterns name each line's lubricators), on 2 workers."""
    folder = network_day / "days" / DAY.isoformat()
    override = tmp_path / "every-train.yaml"
    override.write_text("lubricators:\n  'T1-*': {every_n_trains: 1}\n", encoding="utf-8")
    what_if = replay_many(folder, jobs=2, overrides=override)
    assert what_if.baseline_totals is not None
    for line in what_if.lines:
        day = open_day(Path(line.path))
        model = LineModel(day.config())
        alone = replay_offline(day, line=model, overrides=load_overrides(override, model))
        assert line.digest == state_digest(alone.handler.snapshot())
        assert line.totals == day_totals(alone)
        assert line.baseline_totals == day_totals(replay_offline(day, line=model))
        assert line.overridden == sum(lub.startswith("T1-") for lub in model.lubricators) > 0
    # every train instead of two pulses every three: more grease than recorded
    assert what_if.totals["grease_g"] > what_if.baseline_totals["grease_g"] > 0.0
    recorded = replay_many(folder, jobs=1).totals  # the baseline is the day as recorded
    assert {k: what_if.baseline_totals[k] for k in TOTAL_KEYS} == {k: recorded[k] for k in TOTAL_KEYS}


def test_a_line_is_replayed_without_numpys_huge_page_advice(network_day: Path) -> None:
    # a worker's contact arrays stalled in the kernel's huge-page compaction (the allocator's
    # docs); the advice is process-wide, so the probe runs in a fresh interpreter
    day = sorted((network_day / "days" / DAY.isoformat()).glob("*.mcap"))[0]
    probe = (
        "from pathlib import Path\n"
        "import numpy._core.multiarray as m\n"
        "from services.tools.replay.parallel import replay_line\n"
        "print(m._set_madvise_hugepage(True))\n"  # NumPy's default: on
        f"replay_line(Path({str(day)!r}))\n"
        "print(m._set_madvise_hugepage(True))\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          check=True, cwd=Path(__file__).resolve().parents[3])
    assert done.stdout.split()[-2:] == ["True", "False"], done.stdout
