"""Long jobs of the API (an optimisation): one running per line, a bounded queue, cancel.

``JobRunner`` knows nothing of what a job does: it runs a ``Work`` callable in a worker
thread of its line, one job at a time per line, the next ones waiting in a bounded FIFO
queue (more are refused: ``QueueFull``, the API's 429 with a Retry-After). A job reports
progress (a fraction 0..1 and a message) through its ``JobContext`` and stops when the
context's ``cancel`` event is set. Finished jobs are kept for ``keep_s`` seconds and at most
``keep_jobs`` per line, the oldest forgotten first, so memory is bounded.

Statuses: ``queued`` -> ``running`` -> ``done`` | ``failed`` | ``cancelled``; a queued job
cancelled never runs. A running job asked to cancel stays ``running`` (``cancel_requested``)
until its work returns, then it is ``cancelled`` and the line is free for the next.
"""

import datetime as dt
import logging
import math
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from pydantic import BaseModel

log = logging.getLogger(__name__)

JobStatus = Literal["queued", "running", "done", "failed", "cancelled"]
FINISHED: frozenset[str] = frozenset({"done", "failed", "cancelled"})
MAX_MESSAGE = 300
"""Longest progress or failure message kept (characters): a job cannot grow memory."""


class JobError(Exception):
    """Root of the runner's refusals, each saying what was wrong."""


class QueueFull(JobError):
    """The line has a running job and its queue is full."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class UnknownJob(JobError):
    """No such job on this line (never submitted, or forgotten)."""


class JobFinished(JobError):
    """The job is already finished: it cannot be cancelled."""


class RunnerClosed(JobError):
    """The runner is shutting down and takes no more jobs."""


class JobCancelled(Exception):  # noqa: N818 - a stop signal, not a failure
    """Raised by work that saw its cancel event; the job ends ``cancelled``."""


class JobFailed(Exception):  # noqa: N818 - the job's outcome, not the server's error
    """Raised by work that cannot do what it was asked; the job ends ``failed`` with the message."""


@dataclass
class JobContext:
    """What a running job sees: its cancel event and where to report progress."""

    cancel: threading.Event
    _report: Callable[[float, str], None]

    def progress(self, fraction: float, message: str = "") -> None:
        """Report progress: ``fraction`` of the work done (clipped to 0..1) and a message."""
        self._report(fraction, message)


Work = Callable[[JobContext], BaseModel]
"""What a job does: runs (blocking) and returns its result, a pydantic model."""


@dataclass
class Job:
    """A job and where it stands; read a consistent copy with ``JobRunner.get``."""

    id: str
    line: str
    work: Work
    request: BaseModel | None
    created_at: dt.datetime
    status: JobStatus = "queued"
    progress: float = 0.0
    message: str = "queued"
    started_at: dt.datetime | None = None
    finished_at: dt.datetime | None = None
    finished_mono: float | None = None
    started_mono: float | None = None
    result: BaseModel | None = None
    error: str | None = None
    queue_position: int | None = None
    cancel: threading.Event = field(default_factory=threading.Event)
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def cancel_requested(self) -> bool:
        """A cancel was asked for (it may still be running)."""
        return self.cancel.is_set()


@dataclass
class _Line:
    running: Job | None = None
    queue: deque[Job] = field(default_factory=deque)
    jobs: dict[str, Job] = field(default_factory=dict)  # insertion order: oldest first
    worker: threading.Thread | None = None


def _clipped(message: str) -> str:
    return message if len(message) <= MAX_MESSAGE else message[: MAX_MESSAGE - 3] + "..."


class JobRunner:
    """Runs jobs one at a time per line in worker threads; thread-safe."""

    def __init__(
        self,
        *,
        queue_per_line: int = 2,
        keep_jobs: int = 20,
        keep_s: float = 3600.0,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.UTC),
    ) -> None:
        if queue_per_line < 0 or keep_jobs < 1 or keep_s <= 0.0:
            raise ValueError(
                f"queue_per_line >= 0, keep_jobs >= 1 and keep_s > 0 expected, got "
                f"{queue_per_line}, {keep_jobs}, {keep_s}"
            )
        self.queue_per_line = queue_per_line
        self.keep_jobs = keep_jobs
        self.keep_s = keep_s
        self._clock = clock
        self._wall = wall
        self._lock = threading.Lock()
        self._lines: dict[str, _Line] = {}
        self._closed = False

    # ----- what the API calls ------------------------------------------------------------
    def submit(self, line: str, work: Work, request: BaseModel | None = None) -> Job:
        """Queue ``work`` on ``line``; it starts at once if the line is free.

        ``QueueFull`` when the line runs a job and ``queue_per_line`` wait already.
        """
        with self._lock:
            if self._closed:
                raise RunnerClosed("the server is shutting down: no new jobs are taken")
            state = self._lines.setdefault(line, _Line())
            self._prune(state)
            # a job just queued counts as running before its worker picks it up
            running = state.running or (state.queue[0] if state.queue else None)
            waiting = len(state.queue) - (0 if state.running else 1)
            if running is not None and waiting >= self.queue_per_line:
                raise QueueFull(
                    f"line {line} runs job {running.id} and {waiting} more wait, the most "
                    f"this server queues per line ({self.queue_per_line}); retry later or "
                    "cancel one", self._retry_after(running),
                )
            job = Job(
                id=uuid.uuid4().hex, line=line, work=work, request=request,
                created_at=self._wall(),
            )
            state.jobs[job.id] = job
            state.queue.append(job)
            self._number(state)
            if state.worker is None or not state.worker.is_alive():
                state.worker = threading.Thread(
                    target=self._serve, args=(line,), name=f"lubtwin-job-{line}", daemon=True
                )
                state.worker.start()
            return self._copy(job)

    def get(self, line: str, job_id: str) -> Job:
        """A copy of job ``job_id`` of ``line`` as it stands; ``UnknownJob`` if none."""
        with self._lock:
            return self._copy(self._find(line, job_id))

    def jobs(self, line: str) -> list[Job]:
        """Copies of the jobs ``line`` keeps, the newest first."""
        with self._lock:
            state = self._lines.get(line)
            if state is None:
                return []
            self._prune(state)
            return [self._copy(j) for j in reversed(state.jobs.values())]

    def cancel(self, line: str, job_id: str) -> Job:
        """Cancel a job: a queued one at once, a running one when its work stops.

        ``JobFinished`` if it already ended.
        """
        with self._lock:
            job = self._find(line, job_id)
            if job.status in FINISHED:
                raise JobFinished(
                    f"job {job_id} is already {job.status}: only a queued or running job can "
                    "be cancelled"
                )
            job.cancel.set()
            if job.status == "queued":
                state = self._lines[line]
                state.queue.remove(job)
                self._finish(job, "cancelled", "cancelled before it started")
                self._number(state)
            else:
                job.message = _clipped(f"cancelling ({job.message})")
            return self._copy(job)

    def update_extra(self, line: str, job_id: str, key: str, value: object) -> Job:
        """Attach ``value`` under ``key`` to a job (e.g. that it was applied)."""
        with self._lock:
            job = self._find(line, job_id)
            job.extra[key] = value
            return self._copy(job)

    def close(self, timeout_s: float = 30.0) -> None:
        """Take no more jobs, cancel every queued and running one, wait for the workers."""
        with self._lock:
            self._closed = True
            workers = []
            for state in self._lines.values():
                while state.queue:
                    job = state.queue.popleft()
                    job.cancel.set()
                    self._finish(job, "cancelled", "cancelled: the server shut down")
                if state.running is not None:
                    state.running.cancel.set()
                if state.worker is not None:
                    workers.append(state.worker)
        deadline = self._clock() + timeout_s
        for worker in workers:
            worker.join(max(0.0, deadline - self._clock()))
            if worker.is_alive():
                log.warning("job worker %s did not stop within %.0f s", worker.name, timeout_s)

    # ----- the worker --------------------------------------------------------------------
    def _serve(self, line: str) -> None:
        """Run the line's queue until it is empty (one worker thread per busy line)."""
        while True:
            with self._lock:
                state = self._lines[line]
                if not state.queue:
                    state.running = None
                    state.worker = None
                    return
                job = state.queue.popleft()
                job.status = "running"
                job.message = "starting"
                job.started_at = self._wall()
                job.started_mono = self._clock()
                job.queue_position = None
                state.running = job
                self._number(state)
            self._run(job)

    def _run(self, job: Job) -> None:
        def report(fraction: float, message: str) -> None:
            value = fraction if math.isfinite(fraction) else 0.0
            with self._lock:
                if job.status == "running":
                    job.progress = min(1.0, max(job.progress, value, 0.0))  # never backwards
                    job.message = _clipped(
                        f"cancelling ({message})" if job.cancel.is_set() else message
                    )

        context = JobContext(cancel=job.cancel, _report=report)
        try:
            result = job.work(context)
        except JobCancelled:
            with self._lock:
                self._finish(job, "cancelled", "cancelled while running")
            return
        except JobFailed as exc:
            with self._lock:
                job.error = _clipped(str(exc))
                self._finish(job, "failed", f"failed: {job.error}")
            return
        except Exception as exc:  # noqa: BLE001 - a job's failure is its status, never the server's
            log.exception("job %s on line %s failed", job.id, job.line)
            with self._lock:
                if job.cancel.is_set():
                    self._finish(job, "cancelled", "cancelled while running")
                else:
                    job.error = _clipped(f"{type(exc).__name__}: {exc}")
                    self._finish(job, "failed", f"failed: {job.error}")
            return
        with self._lock:
            if job.cancel.is_set():  # asked to stop: whatever it returned is not its answer
                self._finish(job, "cancelled", "cancelled while running")
            else:
                job.result = result
                job.progress = 1.0
                self._finish(job, "done", "done")

    # ----- bookkeeping (under the lock) ----------------------------------------------------
    def _find(self, line: str, job_id: str) -> Job:
        state = self._lines.get(line)
        if state is not None:
            self._prune(state)
        job = None if state is None else state.jobs.get(job_id)
        if job is None:
            raise UnknownJob(
                f"line {line} has no job {job_id!r}: it was never started here or it finished "
                f"more than {self.keep_s:g} s ago (or {self.keep_jobs} newer jobs finished "
                "since); start a new one with POST"
            )
        return job

    def _finish(self, job: Job, status: JobStatus, message: str) -> None:
        state = self._lines.get(job.line)
        if state is not None and state.running is job:  # the line is free at once
            state.running = None
        job.status = status
        job.message = message
        job.finished_at = self._wall()
        job.finished_mono = self._clock()
        job.queue_position = None

    def _number(self, state: _Line) -> None:
        # with nothing running the head is about to start: it waits for no job
        ahead = 0 if state.running is not None else 1
        for k, waiting in enumerate(state.queue, start=1):
            waiting.queue_position = (k - ahead) or None

    def _prune(self, state: _Line) -> None:
        """Forget finished jobs older than ``keep_s`` and all but the newest ``keep_jobs``."""
        now = self._clock()
        finished = [j for j in state.jobs.values() if j.finished_mono is not None]
        stale = {j.id for j in finished if now - (j.finished_mono or now) > self.keep_s}
        live = [j for j in finished if j.id not in stale]
        live.sort(key=lambda j: j.finished_mono or 0.0)
        stale.update(j.id for j in live[: max(0, len(live) - self.keep_jobs)])
        for job_id in stale:
            del state.jobs[job_id]

    def _retry_after(self, running: Job) -> int:
        """Seconds until the running job likely ends (from its progress), 1..600."""
        if running.started_mono is None or running.progress <= 0.0:
            return 10
        elapsed = self._clock() - running.started_mono
        left = elapsed * (1.0 - running.progress) / running.progress
        return int(min(600, max(1, math.ceil(left))))

    @staticmethod
    def _copy(job: Job) -> Job:
        return Job(
            id=job.id, line=job.line, work=job.work, request=job.request,
            created_at=job.created_at, status=job.status, progress=job.progress,
            message=job.message, started_at=job.started_at, finished_at=job.finished_at,
            finished_mono=job.finished_mono, started_mono=job.started_mono, result=job.result,
            error=job.error, queue_position=job.queue_position, cancel=job.cancel,
            extra=dict(job.extra),
        )
