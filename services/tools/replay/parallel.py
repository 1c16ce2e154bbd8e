"""Offline replay of many day files on every core: one line per task, results as on one core.

``replay_many(paths, jobs=N)`` replays each day file with ``replay_offline`` (the one handler,
SPEC §5) in a pool of ``N`` worker processes (``forkserver`` where the platform has it, else
``spawn``: never ``fork``, whose copied locks and numba threads a worker cannot trust).
Every worker warms the numba kernels once when it starts (``warm_worker``), then takes lines.

**Why the line is the unit.** Rails and tracks are simulated separately, but the tracks of a
line share trains: a train keeps the grease on its wheels from one track to its next
passage (``parameters.wheels``, docs/model.md "The fleet's wheels"), and the handler's
ordering (roll-back, dispenses waiting for their train) spans the line. Lines share
nothing, so a line replayed in any process gives the bytes it gives in any other: the
results do not depend on ``jobs`` or on which worker ran which line.

**What comes back** (small and picklable; the twin stays in the worker): per line the
digest of its end state (``state_digest``: SHA-256 over every array of the snapshot, as the
golden tests digest npz files, so zip timestamps do not count), the inputs fed and what the
handler did with them, the day's totals (``day_totals``), the state's bytes and the worker's
CPU time and peak RSS. ``network_totals`` adds the lines' totals up in line order (never in
the order workers finish), so the sums are the same bits for every ``jobs``.

Lines are handed out longest first (by day-file size, a proxy of passages × metres), so the
last line to finish is a short one.
"""

from __future__ import annotations

import hashlib
import io
import logging
import multiprocessing
import os
import resource
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.tools.replay.day import ReplayError, open_day

log = logging.getLogger(__name__)

MAX_FILES = 10_000
"""Most day files one parallel replay takes (a bound on a directory's listing)."""

MAX_JOBS = 256
"""Most worker processes asked for (more than any machine here has cores)."""

OFFLINE_CONTACT_CACHE_BYTES = 2 << 30
"""The contact cache's cap of a line replayed offline (bytes; ``twin.contact_cache``).

A line's day reaches some 15 speed bins per passage type (measured speeds); at about
0.6 MB per km of track each, the longest generated line (79 km) holds about 1 GB of them.
With the daemon's 64 MiB a long line evicts and estimates again almost every off-nominal
passage (109 estimates for 16 bins on n10 of the seed-18 network: a third of its CPU); a
replay is a batch job on its own core, so it keeps them all (identical values either way)."""


@dataclass(frozen=True)
class LineReplay:
    """What one line's offline replay gave (everything but the twin itself)."""

    line: str
    path: str
    digest: str
    """SHA-256 of the end state (``state_digest``)."""
    inputs: dict[str, int]
    accepted: int
    rejected: int
    duplicates: int
    passages: int
    seq: int
    totals: dict[str, Any]
    """``services.tools.replay.outputs.day_totals`` of the run."""
    state_bytes: int
    """Bytes of the state's arrays (float64 and friends) at the end of the day."""
    track_km: float
    wall_s: float
    cpu_s: float
    worker: int
    """Process id of the worker that ran it."""
    peak_rss_kib: int
    """The worker's peak resident set size after this line (KiB)."""
    outputs: tuple[str, ...] = ()
    baseline_totals: dict[str, Any] | None = None
    """With overrides: the day's totals under the recorded dosing (the what-if's baseline)."""
    overridden: int = 0
    """With overrides: how many of the line's lubricators the override file changes."""


@dataclass
class NetworkReplay:
    """Every line's replay, in line order, and the run's figures."""

    lines: list[LineReplay]
    jobs: int
    wall_s: float
    totals: dict[str, float] = field(default_factory=dict)
    baseline_totals: dict[str, float] | None = None
    """With overrides: ``network_totals`` of the recorded dosing."""

    @property
    def passages(self) -> int:
        """Passages applied over every line."""
        return sum(line.passages for line in self.lines)

    @property
    def cpu_s(self) -> float:
        """CPU time of every line's replay in its worker (s)."""
        return sum(line.cpu_s for line in self.lines)

    def peak_rss_kib(self) -> dict[int, int]:
        """Peak RSS per worker process (KiB)."""
        peaks: dict[int, int] = {}
        for line in self.lines:
            peaks[line.worker] = max(peaks.get(line.worker, 0), line.peak_rss_kib)
        return peaks

    def digests(self) -> dict[str, str]:
        """The end-state digest of every line."""
        return {line.line: line.digest for line in self.lines}


def state_digest(snapshot: bytes) -> str:
    """SHA-256 over every array of a handler snapshot (``.npz``): name, dtype, shape, bytes.

    The zip container's own bytes hold write times; the arrays are the state.
    """
    digest = hashlib.sha256()
    with np.load(io.BytesIO(snapshot), allow_pickle=False) as npz:
        for name in sorted(npz.files):
            array = np.ascontiguousarray(npz[name])
            digest.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
            digest.update(array.tobytes())
    return digest.hexdigest()


def state_array_bytes(snapshot: bytes) -> int:
    """Bytes of a snapshot's arrays, uncompressed (what the state holds in memory, about)."""
    with np.load(io.BytesIO(snapshot), allow_pickle=False) as npz:
        return int(sum(npz[name].nbytes for name in npz.files))


def day_files(source: Path | Sequence[Path]) -> list[Path]:
    """The day files of a directory (``*.mcap``, sorted by name) or the files given, checked."""
    if isinstance(source, Path):
        if not source.is_dir():
            raise ReplayError(f"{source} is not a directory of day files")
        paths = sorted(p for p in source.glob("*.mcap") if p.is_file())
        if not paths:
            raise ReplayError(f"{source} holds no day files (*.mcap)")
    else:
        paths = [Path(p) for p in source]
        if not paths:
            raise ReplayError("no day files given")
    if len(paths) > MAX_FILES:
        raise ReplayError(f"{len(paths)} day files: at most {MAX_FILES} in one replay")
    return paths


def check_jobs(jobs: int | None) -> int:
    """``jobs`` or the machine's cores; ReplayError unless 1..MAX_JOBS."""
    chosen = (os.cpu_count() or 1) if jobs is None else jobs
    if not 1 <= chosen <= MAX_JOBS:
        raise ReplayError(f"--jobs must be within 1..{MAX_JOBS}, got {jobs}")
    return chosen


def pool_context() -> multiprocessing.context.BaseContext:
    """``forkserver`` where it exists (Linux, macOS), else ``spawn``."""
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


def warm_worker() -> None:
    """Compile (or load from numba's cache) the kernels once per worker, on the demo line."""
    from schemas.loading import load_line
    from services.daemon.daemon import warm_up
    from twin.line_model import LineModel

    try:
        warm_up(LineModel(load_line("demo")))
    except Exception:  # noqa: BLE001 - a warm-up is an optimisation: the first line compiles instead
        log.warning("worker %d: kernel warm-up failed; the first line compiles", os.getpid(),
                    exc_info=True)


def replay_line(path: Path, out: Path | None = None, overrides: Path | None = None) -> LineReplay:
    """Replay one day file offline (in this process) and sum it up; writes ``out`` if given.

    ``overrides``: an override file (``services.tools.replay.overrides``; patterns such as
    ``T1-*`` name lubricators of every line): the day is run with them (the what-if on a
    recorded day) and once as recorded (the baseline, its totals in ``baseline_totals``).
    """
    from services.daemon.allocator import no_huge_pages_for_arrays
    from services.tools.replay.offline import replay_offline
    from services.tools.replay.outputs import day_totals, write_offline_outputs
    from services.tools.replay.overrides import load_overrides
    from twin.line_model import LineModel

    no_huge_pages_for_arrays()  # this process replays lines: contact arrays without THP stalls
    started, cpu = time.perf_counter(), time.process_time()
    day = open_day(path)
    line_model = LineModel(day.config(), contact_cache_bytes=OFFLINE_CONTACT_CACHE_BYTES)
    changed = None if overrides is None else load_overrides(overrides, line_model)
    run = replay_offline(day, line=line_model, overrides=changed)
    baseline = None if changed is None else replay_offline(day, line=line_model)
    snapshot = run.handler.snapshot()
    written: list[Path] = []
    if out is not None:
        written = write_offline_outputs(
            run, out / run.line.id, baseline=baseline, figures=False, snapshot_bytes=snapshot
        )
    counters = run.handler.counters
    line = run.line
    return LineReplay(
        line=line.id, path=str(path), digest=state_digest(snapshot),
        inputs=dict(sorted(run.inputs.items())), accepted=counters.accepted,
        rejected=counters.rejected, duplicates=counters.duplicates,
        passages=counters.passages_applied, seq=run.handler.seq, totals=day_totals(run),
        state_bytes=state_array_bytes(snapshot),
        track_km=sum(line.config.track_length_m(t.id) for t in line.config.tracks) / 1000.0,
        wall_s=time.perf_counter() - started, cpu_s=time.process_time() - cpu,
        worker=os.getpid(),
        peak_rss_kib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
        outputs=tuple(str(p) for p in written),
        baseline_totals=None if baseline is None else day_totals(baseline),
        overridden=len(changed or {}),
    )


def run_in_pool(
    task: Callable[..., Any], args: Sequence[tuple[Any, ...]], jobs: int,
    progress: Callable[[Any], None] | None = None,
) -> list[Any]:
    """``task(*a)`` for every ``a``, on ``jobs`` warmed workers; results in the order of ``args``.

    ``jobs == 1`` runs in this process (no pool: what the parallel runs are compared with).
    Arguments are handed out in the order given; the first error is raised after the pool
    is shut down (the other tasks are cancelled).
    """
    if jobs == 1 or len(args) <= 1:
        results = []
        for a in args:
            results.append(task(*a))
            if progress is not None:
                progress(results[-1])
        return results
    with ProcessPoolExecutor(max_workers=min(jobs, len(args)), mp_context=pool_context(),
                             initializer=warm_worker) as pool:
        futures: list[Future[Any]] = [pool.submit(task, *a) for a in args]
        try:
            out = []
            for future in futures:
                out.append(future.result())
                if progress is not None:
                    progress(out[-1])
        except BaseException:
            for future in futures:
                future.cancel()
            raise
    return out


def replay_many(
    source: Path | Sequence[Path], *, jobs: int | None = None, out: Path | None = None,
    overrides: Path | None = None, progress: Callable[[LineReplay], None] | None = None,
) -> NetworkReplay:
    """Replay every day file (module docs); lines in id order, totals summed in that order.

    ``overrides``: the what-if of the network day under an override file (``replay_line``).
    """
    paths = day_files(source)
    chosen = check_jobs(jobs)
    lines = _line_ids(paths)
    started = time.perf_counter()
    order = sorted(range(len(paths)), key=lambda k: (-paths[k].stat().st_size, lines[k]))
    ran: list[LineReplay] = run_in_pool(
        replay_line, [(paths[k], out, overrides) for k in order], chosen, progress,
    )
    results = sorted(ran, key=lambda r: r.line)
    baseline = None
    if overrides is not None:
        baseline = network_totals(results, baseline=True)
    return NetworkReplay(results, chosen, time.perf_counter() - started, network_totals(results),
                         baseline)


def _line_ids(paths: list[Path]) -> list[str]:
    """Each file's line, read from its header (a bad file is named before any work starts)."""
    ids: list[str] = []
    for path in paths:
        day = open_day(path)
        try:
            ids.append(day.metadata.get("line") or day.config().id)
        except ValueError as exc:
            raise ReplayError(f"{path}: its line config does not read: {exc}") from None
    seen: dict[str, Path] = {}
    for path, line in zip(paths, ids, strict=True):
        if line in seen:
            raise ReplayError(f"{seen[line]} and {path} are both days of line {line}: "
                              "replay one day per line at a time (a line's days run in order)")
        seen[line] = path
    return ids


TOTAL_KEYS = (
    "grease_g", "shots", "consumed_g", "on_rail_g", "energy_j", "dry_energy_j",
    "energy_saving_j", "lubricated_length_m", "tor_grease_g", "tor_consumed_g",
)
"""The day totals added up over a network (``day_totals`` keys)."""


def network_totals(lines: Sequence[LineReplay], *, baseline: bool = False) -> dict[str, float]:
    """The lines' totals and counts added up in the order given (line order: same bits always).

    ``baseline``: the recorded dosing's totals of a what-if (``LineReplay.baseline_totals``).
    """
    totals: dict[str, float] = {key: 0.0 for key in TOTAL_KEYS}
    for line in lines:
        source = line.baseline_totals if baseline else line.totals
        assert source is not None, "a baseline is asked of a replay without overrides"
        for key in TOTAL_KEYS:
            totals[key] += float(source[key])
    totals["passages"] = float(sum(line.passages for line in lines))
    totals["inputs"] = float(sum(sum(line.inputs.values()) for line in lines))
    totals["rejected"] = float(sum(line.rejected for line in lines))
    totals["state_bytes"] = float(sum(line.state_bytes for line in lines))
    totals["track_km"] = sum(line.track_km for line in lines)
    return totals
