"""The optimisation use case of the API: start a job, watch it, cancel it, apply its proposal.

``OptimiseService`` wraps the dosing optimiser (``services.tools.optimise.optimise``) as a job
of ``services.api.jobs.JobRunner``: one running per line, a bounded queue, cancel through
the optimiser's cancel event, finished jobs kept a bounded time and count. The optimiser runs
on a copy of the live state taken when the job starts, in the job's worker thread (and the
optimiser's own worker processes), so the API stays responsive.

Applying a proposal is a separate, explicit request with the API key: each lubricator whose
newest desired (else reported) settings differ from the proposal gets a signed
``LubricatorCommand`` through the same command path a PATCH of the lubricator takes
(``TwinService.update_lubricator``); it takes effect when the unit reports it.
"""

import datetime as dt
import logging
import math
import threading
import uuid
from pathlib import Path

from schemas.api import (
    AppliedSetting,
    LubricatorUpdate,
    OptimiseApplied,
    OptimiseJobPublic,
    OptimiseRequest,
)
from schemas.optimise import LubricatorProposal, OptimiseProgress, OptimiseResult, OptimiseTargets
from services.api.errors import ApiError, Conflict, InvalidRequest, NotFound, TooBusy, Unavailable
from services.api.jobs import (
    Job,
    JobCancelled,
    JobContext,
    JobFailed,
    JobFinished,
    JobRunner,
    QueueFull,
    RunnerClosed,
    UnknownJob,
)
from services.api.service import TwinService
from services.tools.optimise import (
    OptimiseCancelled,
    OptimiseError,
    OptimiseProblem,
    optimise,
)
from services.tools.optimise.day import day_horizon
from services.tools.whatif.runs import StateCopy
from twin.line_model import LineModel

log = logging.getLogger(__name__)

APPLIED = "applied"
"""Key of a job's extra data: the last ``OptimiseApplied`` of its proposal."""


def merged_targets(line: OptimiseTargets, given: OptimiseTargets) -> OptimiseTargets:
    """The line's targets with the keys a request gives replaced (the rest stay the line's)."""
    return OptimiseTargets.model_validate(
        {**line.model_dump(), **given.model_dump(exclude_unset=True)}
    )


class OptimiseService:
    """Optimisation jobs of every line of a ``TwinService``; thread-safe."""

    def __init__(self, service: TwinService) -> None:
        self.service = service
        settings = service.settings
        self.runner = JobRunner(
            queue_per_line=settings.optimise_queue,
            keep_jobs=settings.optimise_keep_jobs,
            keep_s=settings.optimise_keep_s,
        )
        self._apply_lock = threading.Lock()

    # ----- jobs --------------------------------------------------------------------------
    def start(self, line: str, request: OptimiseRequest) -> OptimiseJobPublic:
        """Check the request, queue the job; it starts at once if the line is free."""
        self.service._line(line)  # 404 unknown line, 503 not ready
        self._check(line, request)

        def work(context: JobContext) -> OptimiseResult:
            return self._run(line, request, context)

        try:
            job = self.runner.submit(line, work, request)
        except QueueFull as exc:
            raise TooBusy(str(exc), headers={"Retry-After": str(exc.retry_after_s)}) from None
        except RunnerClosed as exc:
            raise Unavailable(str(exc), headers={"Retry-After": "5"}) from None
        return self.public(job)

    def job(self, line: str, job_id: str) -> OptimiseJobPublic:
        """A job as it stands."""
        self._known_line(line)
        try:
            return self.public(self.runner.get(line, job_id))
        except UnknownJob as exc:
            raise NotFound(str(exc)) from None

    def jobs(self, line: str) -> list[OptimiseJobPublic]:
        """The line's jobs, newest first, without their results (GET one for it)."""
        self._known_line(line)
        return [
            self.public(job).model_copy(update={"result": None})
            for job in self.runner.jobs(line)
        ]

    def cancel(self, line: str, job_id: str) -> OptimiseJobPublic:
        """Cancel a queued or running job; 409 if it already ended."""
        self._known_line(line)
        try:
            return self.public(self.runner.cancel(line, job_id))
        except UnknownJob as exc:
            raise NotFound(str(exc)) from None
        except JobFinished as exc:
            raise Conflict(str(exc)) from None

    def close(self) -> None:
        """Cancel every job and wait for the workers (at shutdown)."""
        self.runner.close()

    # ----- apply -------------------------------------------------------------------------
    def apply(
        self, line: str, job_id: str, api_key: str | None, client: str = "unknown"
    ) -> OptimiseApplied:
        """Send a done job's proposal to the units as desired settings (needs the key).

        Lubricators already desired (or reported) at the proposal are left alone, so a
        repeated apply sends nothing new. A refusal part-way is a 409 that names what was
        sent before it; GET the job for the record.
        """
        self.service._line(line)
        try:
            job = self.runner.get(line, job_id)
        except UnknownJob as exc:
            raise NotFound(str(exc)) from None
        self.service.check_api_key(api_key, client)
        if job.status != "done" or not isinstance(job.result, OptimiseResult):
            raise Conflict(
                f"job {job_id} is {job.status}: only a done job's proposal can be applied"
                + (" (wait for it: GET the job)" if job.status in ("queued", "running") else "")
            )
        with self._apply_lock:  # two applies at once would race on "unchanged"
            rows: list[AppliedSetting] = []
            try:
                for proposal in sorted(job.result.lubricators, key=lambda p: p.id):
                    rows.append(self._apply_one(line, proposal, api_key, client))
            except ApiError as exc:
                sent = [r.lubricator for r in rows if r.outcome == "sent"]
                self._record(line, job_id, rows)
                raise Conflict(
                    f"applying job {job_id} stopped at {len(rows) + 1}. lubricator: "
                    f"{exc.message}; sent before it: {', '.join(sent) or 'none'}"
                ) from None
            return self._record(line, job_id, rows)

    def _apply_one(
        self, line: str, proposal: LubricatorProposal, api_key: str | None, client: str
    ) -> AppliedSetting:
        controller, enabled = proposal.proposed.controller, proposal.proposed.enabled
        now = self.service.lubricator(line, proposal.id)
        desired = now.settings.desired
        current = (desired.controller, desired.enabled) if desired else (now.controller, now.enabled)
        if current == (controller, enabled):
            return AppliedSetting(
                lubricator=proposal.id, outcome="unchanged", controller=controller,
                enabled=enabled,
            )
        # the whole proposed setting, not the proposal's change against the job's state:
        # the desired settings may have moved since the job copied the state
        update = LubricatorUpdate(
            controller=controller, enabled=enabled, command_id=f"optimise-{uuid.uuid4().hex}",
        )
        done = self.service.update_lubricator(line, proposal.id, update, api_key, client)
        return AppliedSetting(
            lubricator=proposal.id, outcome="sent", controller=controller, enabled=enabled,
            command_id=done.command_id, seq=done.seq,
        )

    def _record(self, line: str, job_id: str, rows: list[AppliedSetting]) -> OptimiseApplied:
        applied = OptimiseApplied(
            job=job_id, line=line, applied_at=dt.datetime.now(dt.UTC),
            sent=sum(r.outcome == "sent" for r in rows), lubricators=rows,
        )
        self.runner.update_extra(line, job_id, APPLIED, applied)
        return applied

    # ----- the run -----------------------------------------------------------------------
    def _run(self, line: str, request: OptimiseRequest, context: JobContext) -> OptimiseResult:
        context.progress(0.0, "copying the live state")
        state = self.service.source.state_copy(line)
        try:
            problem = self._problem(line, request, state)
        except OptimiseError as exc:  # e.g. a day file that holds no passage of the line
            raise JobFailed(exc.message) from None

        def progress(report: OptimiseProgress) -> None:
            planned = max(report.runs_planned, report.runs_done, 1)
            context.progress(
                report.runs_done / planned,
                report.message or f"{report.stage}: {report.runs_done} of about {planned} runs",
            )

        budget_s = self.service.settings.optimise_time_budget_s
        out_of_time = threading.Event()

        def stop() -> None:  # the optimiser's own cancel: it stops at its next round
            out_of_time.set()
            context.cancel.set()

        timer = threading.Timer(budget_s, stop)
        timer.daemon = True
        timer.start()
        try:
            return optimise(
                problem, jobs=self.service.settings.optimise_processes, progress=progress,
                cancel=context.cancel,
            )
        except OptimiseCancelled:
            if out_of_time.is_set():
                raise JobFailed(
                    f"the optimisation ran past its time budget of {budget_s:g} s and was "
                    "stopped (optimise_time_budget_s); try a shorter horizon"
                ) from None
            raise JobCancelled from None
        except OptimiseError as exc:  # the job fails, saying why (not a server error)
            raise JobFailed(exc.message) from None
        finally:
            timer.cancel()

    def _problem(self, line: str, request: OptimiseRequest, state: StateCopy) -> OptimiseProblem:
        """The optimiser's problem: the line (its targets overridden as asked) on ``state``."""
        config = self.service.source.line_model(line).config
        if request.targets is not None:
            config = config.model_copy(update={"optimise": merged_targets(config.optimise, request.targets)})
        horizon = request.horizon
        if horizon.type == "hours":
            return OptimiseProblem(
                config=config, state=state, hours=horizon.hours,
                handler_settings=self.service.source.handler_settings,
            )
        # a recorded day is its passages from the state it started from, as `lubtwin
        # optimise --day` runs it (the live state's watermark is past the day's times)
        passages, day_state = day_horizon(self._day_path(horizon.day), LineModel(config))
        return OptimiseProblem(
            config=config, state=day_state, hours=None, passages=passages,
            handler_settings=self.service.source.handler_settings,
        )

    def _check(self, line: str, request: OptimiseRequest) -> None:
        """Refuse (422) what the server will not run: too long, unknown day, unknown names."""
        horizon = request.horizon
        limit = self.service.settings.optimise_max_hours
        if horizon.type == "hours" and horizon.hours > limit:
            raise InvalidRequest(
                f"horizon.hours: {horizon.hours:g} h is longer than this server optimises "
                f"(at most {limit:g} h; optimise_max_hours)", loc=["body", "horizon", "hours"],
            )
        if horizon.type == "day":
            self._day_path(horizon.day)
        if request.targets is not None:
            self._check_targets(self.service.source.line_model(line), request.targets)

    @staticmethod
    def _check_targets(model: LineModel, targets: OptimiseTargets) -> None:
        unknown = sorted(set(targets.lubricators) - set(model.lubricators))
        if unknown:
            raise InvalidRequest(
                f"targets.lubricators: unknown lubricators {unknown[:10]}; line {model.id} has "
                f"{sorted(model.lubricators)[:30]}", loc=["body", "targets", "lubricators"],
            )
        curves = {f"{t}/{c.id}" for t in model.geometry for c in model.curves(t)}
        unknown = sorted(set(targets.curves) - curves)
        if unknown:
            raise InvalidRequest(
                f"targets.curves: unknown curves {unknown[:10]}; expected '<track>/<curve id>' "
                f"keys such as {sorted(curves)[:5]}", loc=["body", "targets", "curves"],
            )

    def _day_path(self, day: str) -> Path:
        """The file of a recorded day the server holds; 422 naming the ones it has if none."""
        folder = self.service.settings.optimise_days_dir
        path = folder / f"{day}.mcap"
        if not path.is_file():  # the name's pattern (schemas.api.DAY_NAME) keeps it in folder
            held = sorted(p.stem for p in folder.glob("*.mcap"))[:30] if folder.is_dir() else []
            raise InvalidRequest(
                f"horizon.day: no recorded day {day!r} on this server; expected one of "
                f"{held} (files of {folder}, without .mcap)", loc=["body", "horizon", "day"],
            )
        return path

    def _known_line(self, line: str) -> None:
        if line not in self.service.source.line_ids:
            raise NotFound(f"unknown line {line!r}, expected one of {self.service.source.line_ids}")

    # ----- answers -----------------------------------------------------------------------
    @staticmethod
    def public(job: Job) -> OptimiseJobPublic:
        """The API's view of a job."""
        assert isinstance(job.request, OptimiseRequest)
        result = job.result if isinstance(job.result, OptimiseResult) else None
        applied = job.extra.get(APPLIED)
        return OptimiseJobPublic(
            id=job.id, line=job.line, status=job.status,
            progress=job.progress if math.isfinite(job.progress) else 0.0,
            message=job.message, queue_position=job.queue_position,
            cancel_requested=job.cancel_requested, created_at=job.created_at,
            started_at=job.started_at, finished_at=job.finished_at, request=job.request,
            error=job.error, result=result,
            applied=applied if isinstance(applied, OptimiseApplied) else None,
        )
