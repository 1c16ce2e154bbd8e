"""The offline replay's shortcuts (issue 18) change no bit of what it computes.

``replay_line`` keeps every contact (a big cache), builds no per-event fields and parses each
input once. Checked against a plain handler fed the same file the daemon's way (``handle_raw``,
fields built on every event) on a line whose contact cache evicts every off-nominal bin at
once: the end state (every array of the snapshot) and the snapshot written are the same.
"""

import datetime as dt
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from services.core.handler import TwinHandler
from services.log.reader import DayLog, read_day
from services.tools.network.day import generate_network_day
from services.tools.network.generate import NetworkSettings, generate_network
from services.tools.replay import offline
from services.tools.replay.day import start_handler
from services.tools.replay.offline import DayRun, replay_offline
from services.tools.replay.parallel import replay_line, state_digest
from twin.line_model import LineModel
from twin.model import TwinModel

DAY = dt.date(2026, 12, 14)


@pytest.fixture(scope="module")
def day_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("net")
    generate_network(root, seed=7,
                     settings=NetworkSettings(lines=1, min_km=10.0, max_km=11.0, daemons=1))
    generate_network_day(root, DAY, seed=3, jobs=1, hours=(dt.time(6, 0), dt.time(7, 30)))
    (path,) = sorted((root / "days" / DAY.isoformat()).glob("*.mcap"))
    return path


def plain_run(path: Path) -> tuple[TwinHandler, LineModel, int]:
    """The file through a fresh handler as a daemon feeds it; the fields it published."""
    day = read_day(path)
    line = LineModel(day.config(), contact_cache_bytes=1)  # every off-nominal bin evicted
    handler = TwinHandler(TwinModel(line))
    fields = 0
    for record in day.inputs():
        out = handler.handle_raw(record.kind, record.payload, record.topic)  # type: ignore[arg-type]
        fields += len(out.fields)
    return handler, line, fields


def test_the_offline_replay_ends_in_the_state_of_a_plain_handler_fed_the_same_file(
    day_file: Path, tmp_path: Path,
) -> None:
    plain, plain_line, fields = plain_run(day_file)
    assert fields > 0 and plain.counters.passages_applied > 20
    sizes = plain_line.contact_cache.sizes()
    assert sizes["evictions"] > 0  # the reference estimated its off-nominal contacts again
    expected = state_digest(plain.snapshot())
    replayed = replay_line(day_file, tmp_path)
    assert replayed.passages == plain.counters.passages_applied
    assert replayed.digest == expected
    written = (tmp_path / replayed.line / "snapshot.npz").read_bytes()
    assert state_digest(written) == expected  # the snapshot taken once is the one written


def replay_watching(
    day: DayLog, monkeypatch: pytest.MonkeyPatch, flag: Callable[[TwinHandler], bool],
) -> tuple[DayRun, TwinHandler, list[bool]]:
    """An offline replay of ``day``, the handler it started, and ``flag`` of that handler
    after each input it fed."""
    handlers: list[TwinHandler] = []

    def start(*args: Any, **kwargs: Any) -> TwinHandler:
        handlers.append(start_handler(*args, **kwargs))
        return handlers[-1]

    monkeypatch.setattr(offline, "start_handler", start)
    during: list[bool] = []
    run = replay_offline(day, progress=lambda: during.append(flag(handlers[0])))
    return run, handlers[0], during


def test_fields_are_off_only_while_the_file_is_fed(
    day_file: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    day = read_day(day_file)
    run, first, during = replay_watching(day, monkeypatch, lambda h: h.fields_in_outputs)
    assert len(during) == run.fed > 0 and not any(during)
    assert run.handler is first and run.handler.fields_in_outputs  # on again after
    passage = next(r for r in day.inputs() if r.kind == "passage")
    out = run.handler.handle_raw("passage", passage.payload.replace(b'"event_id":"', b'"event_id":"x'))
    assert out.accepted and out.fields  # a handler resumed from the replay publishes fields


def test_spare_pre_states_are_kept_only_while_the_file_is_fed(
    day_file: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    run, _, during = replay_watching(read_day(day_file), monkeypatch,
                                     lambda h: h.timeline.keep_spares)
    assert len(during) == run.fed > 0 and all(during)
    assert not run.handler.timeline.keep_spares  # a handler resumed from it runs as a daemon's
