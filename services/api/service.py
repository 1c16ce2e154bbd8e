"""The API's service layer: what the endpoints do with the twin.

``TwinService`` is what the routers call: it checks names and readiness, shapes the answers
(``schemas.api``) and runs what-ifs (``services.tools.whatif``) off the event loop, bounded in
number and time. Where the twin lives is its *source* (``services.api.sources``). Every
failure is an ``ApiError`` that says what was wrong.
"""

import datetime as dt
import logging
import math
import os
import platform
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import anyio
import anyio.to_thread
import numpy as np
from pydantic import ValidationError

from schemas.alarms import AlarmState
from schemas.api import (
    API_VERSION,
    MAX_RESIDUALS_LIMIT,
    CurveInfo,
    CurveResidualsPublic,
    CurveSummaryPublic,
    FieldPublic,
    LastEventPublic,
    LinePublic,
    LubricatorPublic,
    LubricatorUpdate,
    LubricatorUpdated,
    ReadyPublic,
    ResidualsPublic,
    TrackPublic,
    VersionPublic,
    WhatIfRequest,
    WhatIfResponse,
    ZoneSummaryPublic,
)
from schemas.events import FieldMeta, LubricatorCommand
from schemas.lubricator import Lubricator
from schemas.parameter_estimate import ParameterEstimateReport
from schemas.summary import LubricatorHealthReport, LubricatorSettingsReport, SummaryMessage
from services.api.audit import AuditEntry, AuditTrail, key_id
from services.api.errors import (
    ApiError,
    Conflict,
    Forbidden,
    InvalidRequest,
    NotFound,
    NotReady,
    TooBusy,
    TooManyAttempts,
    Unauthorized,
    Unavailable,
)
from services.api.guard import KeyAttempts
from services.api.prometheus import ApiMetrics, sample_lines
from services.api.settings import ApiSettings
from services.api.sources.base import FloatArray, LiveView, RailField, TwinSource
from services.bus.auth import key_matches
from services.core.version import package_version
from services.tools.whatif.engine import WhatIfEngine, WhatIfLimits
from services.tools.whatif.errors import WhatIfError, WhatIfTimeout, WhatIfTooLarge
from services.tools.whatif.runs import StateCopy
from twin.line_model import LineModel, clip_spans
from twin.lubricator_change import SettingsChangeError, apply_change, dose_g

log = logging.getLogger(__name__)

TANGENT = "tangent"
"""The curve id of residuals off every curve (``twin.observation.reading_curve``)."""

JSON_DECIMALS = 6
"""Decimals of field values in JSON (the binary format is exact float32)."""


SPREAD_QUANTITIES = ("mu_p10", "mu_p50", "mu_p90")
"""The ensemble's p10, p50, p90 of gauge-face mu as field quantities (rows of ``mu_spread``)."""
ADHESION_SPREAD_QUANTITIES = ("adhesion_mu_p10", "adhesion_mu_p50", "adhesion_mu_p90")
"""The same of its members' top-of-rail mu (rows of ``adhesion_spread``)."""

class TwinService:
    """What the endpoints do; thread-safe, blocking methods run off the event loop."""

    def __init__(self, source: TwinSource, settings: ApiSettings | None = None) -> None:
        self.source = source
        self.settings = settings or ApiSettings()
        self.metrics = ApiMetrics()
        self.audit = AuditTrail(self.settings.audit_entries)
        self.key_attempts = KeyAttempts(
            self.settings.key_fail_delay_s, self.settings.key_fail_max_delay_s
        )
        self._engines: dict[str, WhatIfEngine] = {}
        self._engines_lock = threading.Lock()
        self._copies: dict[str, tuple[StateCopy, float]] = {}  # line -> (copy, taken at)
        self._copies_lock = threading.Lock()
        self._whatif_limiter: anyio.CapacityLimiter | None = None
        self._whatif_inflight = 0
        self._whatif_clients: dict[str, int] = {}
        self.open_error: str | None = None

    # ----- life cycle ------------------------------------------------------------------
    def open(self) -> None:
        """Open the source (blocking); a failure is kept and reported by readiness."""
        try:
            self.source.open()
        except Exception as exc:  # noqa: BLE001 - reported by /ready and logged
            self.open_error = f"the twin could not be opened: {exc}"
            log.exception("opening the twin source failed")

    # ----- service ---------------------------------------------------------------------
    def readiness(self) -> ReadyPublic:
        """Ready only after the JIT warm-up and the state load, and while events are stored."""
        reason = self.open_error or self.source.readiness() or self.source.fault()
        return ReadyPublic(
            ready=reason is None, reason=reason, mode=self.source.mode,
            lines=list(self.source.line_ids),
        )

    def version(self) -> VersionPublic:
        """Build and version information."""
        return VersionPublic(
            name="lubtwin",
            version=package_version("lubtwin"),
            api_version=API_VERSION,
            mode=self.source.mode,
            build_commit=os.environ.get("LUBTWIN_BUILD_COMMIT") or None,
            python=platform.python_version(),
            numba=package_version("numba"),
            numpy=np.__version__,
            fastapi=package_version("fastapi"),
            zenoh=package_version("eclipse-zenoh"),
            lines=list(self.source.line_ids),
        )

    def require_ready(self, line: str | None = None) -> None:
        """``NotReady`` (503) unless the twin (with ``line``: that line's daemon) is ready."""
        reason = self.open_error or self.source.readiness(line)
        if reason is not None:
            raise NotReady(f"the twin is not ready: {reason}", headers={"Retry-After": "1"})

    def _line(self, line: str) -> LineModel:
        if line not in self.source.line_ids:
            raise NotFound(f"unknown line {line!r}, expected one of {self.source.line_ids}")
        self.require_ready(line)
        return self.source.line_model(line)

    def _track(self, model: LineModel, track: str) -> None:
        if track not in model.geometry:
            raise NotFound(
                f"line {model.id} has no track {track!r}, expected one of {sorted(model.geometry)}"
            )

    # ----- lines and state ---------------------------------------------------------------
    def lines(self) -> list[LinePublic]:
        """Every served line."""
        return [self.line(line) for line in self.source.line_ids]

    def line(self, line: str) -> LinePublic:
        """A line's tracks, curves and lubricators, and where its state stands."""
        model = self._line(line)
        view = self.source.view(line)
        config = model.config
        tracks = []
        for track_id, geometry in model.geometry.items():
            reverse_of = config.track(track_id).reverse_of
            tracks.append(TrackPublic(
                id=track_id,
                reverse_of=reverse_of,
                reference_track=reverse_of or track_id,
                chainage_direction="same" if reverse_of is None else "opposite",
                length_m=geometry.length_m,
                segment_length_m=geometry.dx_m,
                n_segments=geometry.n_segments,
                curves=[
                    CurveInfo(
                        id=c.id, start_m=c.start_m, end_m=c.end_m, radius_m=c.radius_m,
                        outer_rail=c.outer_rail,
                    )
                    for c in geometry.curves
                ],
                lubricators=sorted(
                    lub.id for lub in model.lubricators.values() if lub.track == track_id
                ),
            ))
        return LinePublic(
            id=line, name=config.name, time_zone=config.traffic.time_zone,
            consists=[c.id for c in config.consists], tracks=tracks, seq=view.seq,
            event_time_ns=view.watermark_ns, mu_lub=model.params.transport.mu_lub,
            mu_dry=model.params.transport.mu_dry, tor_mu_fm=model.params.top_of_rail.mu_fm,
            tor_mu_dry=model.params.top_of_rail.mu_dry, alarms=config.alarms,
        )

    def state(self, line: str) -> SummaryMessage:
        """The line summary: per track curves and zones, lubricator health, counters."""
        self._line(line)
        return SummaryMessage.model_validate(self.source.summary(line))

    def parameters(self, line: str) -> ParameterEstimateReport:
        """The assimilation's parameter estimate (the summary's ``parameters``).

        404 where the line runs no ensemble (``parameters.ensemble.members`` 0): its
        parameters are the config's, which readings do not move.
        """
        report = self.state(line).parameters
        if report is None:
            raise NotFound(
                f"line {line} runs no assimilation ensemble, so readings update no parameter "
                "(start the daemon with --ensemble-members 16 or set parameters.ensemble.members)"
            )
        return report

    def alarms(self, line: str) -> AlarmState:
        """The active alarms and the thresholds (``schemas.alarms``)."""
        self._line(line)
        return self.source.alarms(line)

    def residuals(
        self, line: str, track: str | None, rail: str | None, curve: str | None,
        interface: str | None, limit: int,
    ) -> ResidualsPublic:
        """The residual aggregates per curve and the newest residuals, filtered."""
        model = self._line(line)
        if track is not None:
            self._track(model, track)
        if curve is not None:
            tracks = [track] if track is not None else list(model.geometry)
            known = {c.id for t in tracks for c in model.geometry[t].curves} | {TANGENT}
            if curve not in known:
                raise NotFound(
                    f"line {line} has no curve {curve!r}"
                    + (f" on track {track}" if track is not None else "")
                    + f"; expected {TANGENT!r} or a curve id, e.g. {sorted(known - {TANGENT})[:5]}"
                )
        narrowed = rail is not None or curve is not None or interface is not None
        state = self.source.residuals(line, track, MAX_RESIDUALS_LIMIT if narrowed else limit)
        listed = [
            r for r in state.residuals
            if (track is None or r.track == track) and (rail is None or r.rail == rail)
            and (curve is None or r.curve == curve)
            and (interface is None or r.interface == interface)
        ][:limit]
        try:
            curves = [
                CurveResidualsPublic(
                    track=track_id, curve=curve_id, interface=name.partition("/")[0],
                    quantity=name.partition("/")[2], **figures.model_dump(),
                )
                for track_id, by_curve in sorted(state.aggregates.items())
                if track is None or track_id == track
                for curve_id, groups in sorted(by_curve.items())
                if curve is None or curve_id == curve
                for name, figures in sorted(groups.items())
                if interface is None or name.partition("/")[0] == interface
            ]
            return ResidualsPublic(
                line=line, seq=state.seq, kept=state.kept, curves=curves, residuals=listed,
            )
        except ValidationError as exc:  # a daemon's answer is read as untrusted: never a 500
            raise Unavailable(
                f"the twin's residuals of line {line} are not readable: {exc.error_count()} "
                f"problems, first {exc.errors()[0]['msg']}"
            ) from None

    def curves(self, line: str, track: str | None) -> list[CurveSummaryPublic]:
        """Per-curve summaries over the outer rails, optionally of one track."""
        model = self._line(line)
        if track is not None:
            self._track(model, track)
        summary = self.source.summary(line)
        return [
            CurveSummaryPublic.model_validate(curve)
            for track_id, figures in summary["tracks"].items()
            if track is None or track_id == track
            for curve in figures["curves"]
        ]

    def zones(
        self, line: str, track: str | None, lubricator: str | None
    ) -> list[ZoneSummaryPublic]:
        """Per-lubricator zone summaries, optionally of one track or one lubricator."""
        model = self._line(line)
        if track is not None:
            self._track(model, track)
        if lubricator is not None and lubricator not in model.lubricators:
            raise NotFound(self._unknown_lubricator(model, lubricator))
        summary = self.source.summary(line)
        return [
            ZoneSummaryPublic.model_validate(zone)
            for track_id, figures in summary["tracks"].items()
            if track is None or track_id == track
            for zone in figures["zones"]
            if lubricator is None or zone["lubricator"] == lubricator
        ]

    def last_event(self, line: str) -> LastEventPublic:
        """The newest applied event and the sequence number."""
        self._line(line)
        view = self.source.view(line)
        return LastEventPublic(
            line=line, seq=view.seq, event_time_ns=view.watermark_ns,
            last_event_id=view.last_event_id,
        )

    def field(
        self, line: str, track: str, rail: str, start_m: float | None, end_m: float | None
    ) -> tuple[FieldMeta, RailField, slice]:
        """A rail's fields over ``[start_m, end_m)`` (default the whole track)."""
        model = self._line(line)
        self._track(model, track)
        geometry = model.geometry[track]
        dx, n = geometry.dx_m, geometry.n_segments
        length = n * dx
        lo_m = 0.0 if start_m is None else start_m
        hi_m = length if end_m is None else min(end_m, length)
        if lo_m >= length:
            raise InvalidRequest(
                f"start_m {lo_m} lies at or beyond the end of track {track} ({length:g} m)",
                loc=["query", "start_m"],
            )
        if hi_m <= lo_m:
            raise InvalidRequest(
                f"end_m ({end_m}) must be greater than start_m ({lo_m})", loc=["query", "end_m"],
            )
        lo = int(lo_m // dx)
        hi = min(n, max(lo + 1, int(-(-hi_m // dx))))
        values = self.source.field(line, track, rail)
        meta = FieldMeta(
            line=line, track=track, rail=rail,
            quantity="mu", first_chainage_m=lo * dx, segment_length_m=dx, count=hi - lo,
            seq=values.seq, event_time_ns=values.event_time_ns,
            contact_spans=clip_spans(model.contact_spans(track, rail), lo, hi),
        )
        return meta, values, slice(lo, hi)

    def field_json(
        self, meta: FieldMeta, values: RailField, span: slice, quantity: str | None
    ) -> FieldPublic:
        """The JSON form of ``field``'s answer (values rounded to 1e-6)."""

        def listed(array: FloatArray) -> list[float]:
            rounded: list[float] = np.round(array[span].astype(np.float64), JSON_DECIMALS).tolist()
            return rounded

        return FieldPublic(
            line=meta.line, track=meta.track, rail=meta.rail, seq=meta.seq,
            event_time_ns=meta.event_time_ns, first_chainage_m=meta.first_chainage_m,
            segment_length_m=meta.segment_length_m, count=meta.count,
            # the top of rail's field alone carries its own span, the whole rail (as on the bus
            # and in the binary answer); otherwise the flange's
            contact_spans=(
                [(0, meta.count)]
                if quantity in ("adhesion_mu", *ADHESION_SPREAD_QUANTITIES) and meta.count
                else list(meta.contact_spans or ())
            ),
            mu=listed(values.mu) if quantity in (None, "mu") else None,
            lubricant_mg=(
                listed(values.lubricant_mg) if quantity in (None, "lubricant_mg") else None
            ),
            adhesion_mu=(
                listed(values.adhesion_mu) if quantity in (None, "adhesion_mu") else None
            ),
            **{  # the ensemble's spread of mu, with it on
                name: listed(values.mu_spread[k])
                for k, name in enumerate(SPREAD_QUANTITIES)
                if values.mu_spread is not None and quantity in (None, name)
            },
            **{  # and of adhesion mu, with its members' top of rail on
                name: listed(values.adhesion_spread[k])
                for k, name in enumerate(ADHESION_SPREAD_QUANTITIES)
                if values.adhesion_spread is not None and quantity in (None, name)
            },
        )

    @staticmethod
    def spread_values(meta: FieldMeta, values: RailField, quantity: str) -> FloatArray:
        """One percentile of the ensemble's mu (``SPREAD_QUANTITIES``), full length.

        ``InvalidRequest`` if the line runs no ensemble (nothing to give).
        """
        if quantity in ADHESION_SPREAD_QUANTITIES:
            if values.adhesion_spread is None:
                raise InvalidRequest(
                    f"{quantity} is the assimilation ensemble's spread of adhesion mu, and line "
                    f"{meta.line} runs no members' top of rail (no ensemble, or "
                    "parameters.ensemble.tor_members false); expected mu, lubricant_mg or "
                    "adhesion_mu", loc=["query", "quantity"],
                )
            tor: FloatArray = values.adhesion_spread[ADHESION_SPREAD_QUANTITIES.index(quantity)]
            return tor
        if values.mu_spread is None:
            raise InvalidRequest(
                f"{quantity} is the assimilation ensemble's spread of mu, and line {meta.line} "
                "runs no ensemble (the daemon's --ensemble-members 0, or a line config with "
                "parameters.ensemble.members 0); expected mu, lubricant_mg or adhesion_mu",
                loc=["query", "quantity"],
            )
        array: FloatArray = values.mu_spread[SPREAD_QUANTITIES.index(quantity)]
        return array

    # ----- lubricators -----------------------------------------------------------------
    @staticmethod
    def _unknown_lubricator(model: LineModel, lubricator: str) -> str:
        known = sorted(model.lubricators)
        more = f" ({len(known)} in all)" if len(known) > 30 else ""
        return f"line {model.id} has no lubricator {lubricator!r}, expected one of {known[:30]}{more}"

    def lubricators(self, line: str) -> list[LubricatorPublic]:
        """Every lubricator with its settings and health."""
        self._line(line)
        view = self.source.view(line)
        return [self._lubricator_public(view, lub_id) for lub_id in sorted(view.settings)]

    def lubricator(self, line: str, lubricator: str) -> LubricatorPublic:
        """One lubricator."""
        model = self._line(line)
        if lubricator not in model.lubricators:
            raise NotFound(self._unknown_lubricator(model, lubricator))
        return self._lubricator_public(self.source.view(line), lubricator)

    @staticmethod
    def _lubricator_public(view: LiveView, lub_id: str) -> LubricatorPublic:
        lub = view.settings[lub_id]
        return LubricatorPublic(
            id=lub.id, track=lub.track, chainage_m=lub.chainage_m, rails=list(lub.rails),
            applicator_length_m=lub.applicator_length_m, controller=lub.controller,
            enabled=lub.enabled, dose_g=dose_g(lub),
            health=LubricatorHealthReport.model_validate(view.health[lub_id]),
            settings=LubricatorSettingsReport.model_validate(view.device[lub_id]),
        )

    def check_api_key(self, given: str | None, client: str = "unknown") -> None:
        """Authorise a mutation: 401 without a key, 403 with a wrong one or none configured.

        A ``client`` (address) that sent wrong keys gets 429 until its back-off has passed
        (``KeyAttempts``), before its key is compared; each wrong key is logged with it.
        """
        configured = self.source.command_key
        if configured is None:
            raise Forbidden(
                "mutations are disabled: the twin has no API key configured "
                "(set LUBTWIN_COMMAND_KEY for the daemon and the API)"
            )
        if not given:
            raise Unauthorized(
                "this request changes the twin: send the API key in the X-API-Key header",
                headers={"WWW-Authenticate": "ApiKey"},
            )
        wait_s = self.key_attempts.wait_s(client)
        if wait_s > 0.0:
            raise TooManyAttempts(
                f"wrong API keys were sent from {client}: wait {wait_s:.1f} s before the next "
                "try", headers={"Retry-After": str(max(1, math.ceil(wait_s)))},
            )
        if not key_matches(given, configured):
            delay = self.key_attempts.failed(client)
            raise Forbidden(
                f"wrong API key in the X-API-Key header; the next from {client} is compared "
                f"in {delay:.1f} s"
            )
        self.key_attempts.succeeded(client)

    def update_lubricator(
        self, line: str, lubricator: str, update: LubricatorUpdate, api_key: str | None,
        client: str = "unknown",
    ) -> LubricatorUpdated:
        """Desire a change of a lubricator's settings through the daemon's command path.

        The change applies to the newest desired setting (or the reported one); the daemon
        stores it and sends it to the unit, whose report makes it take effect.
        """
        model = self._line(line)
        if lubricator not in model.lubricators:
            raise NotFound(self._unknown_lubricator(model, lubricator))
        self.check_api_key(api_key, client)
        view = self.source.view(line)
        try:
            changed = apply_change(_desired(view, lubricator), update, ("body",))
        except SettingsChangeError as exc:
            raise InvalidRequest(exc.message, loc=list(exc.loc)) from None
        command = LubricatorCommand(
            command_id=update.command_id or f"api-{uuid.uuid4().hex}",
            time_ns=view.watermark_ns,  # "now" in event time: never moves the watermark
            lubricator=lubricator,
            controller=changed.controller,
            enabled=update.enabled,
        )
        key = self.source.command_key
        assert key is not None  # check_api_key refused the request otherwise
        answer = self.source.command(line, command)
        self._forget_copy(line)  # the next what-if sees the new settings
        accepted = bool(answer.get("accepted"))
        self.audit.record(line, AuditEntry(
            time=dt.datetime.now(dt.UTC), client=client, key_id=key_id(key),
            lubricator=lubricator, command_id=command.command_id,
            change=update.model_dump(mode="json", exclude_unset=True, exclude={"command_id"}),
            outcome="accepted" if accepted else "refused",
            seq=int(answer["seq"]) if accepted else None,
            reason=None if accepted else str(answer.get("reason", "refused")),
        ))
        if not accepted:
            reason = str(answer.get("reason", "refused"))
            if reason == "duplicate":
                raise Conflict(
                    f"command {command.command_id} was already stored; use a new command_id"
                )
            raise Conflict(f"the twin refused the command: {reason}")
        return LubricatorUpdated(
            command_id=command.command_id,
            seq=int(answer["seq"]),
            lubricator=self._lubricator_public(self.source.view(line), lubricator),
        )

    def audit_trail(self, line: str, limit: int, api_key: str | None, client: str) -> list[AuditEntry]:
        """The newest commands sent through this API on ``line`` (needs the key)."""
        self._line(line)
        self.check_api_key(api_key, client)
        return self.audit.entries(line, limit)

    # ----- what-if ---------------------------------------------------------------------
    def engine(self, line: str) -> WhatIfEngine:
        """The what-if engine of a line (one per line, created on first use)."""
        with self._engines_lock:
            engine = self._engines.get(line)
            if engine is None:
                limits = WhatIfLimits(
                    max_passages=self.settings.whatif_max_passages,
                    time_budget_s=self.settings.whatif_time_budget_s,
                    cache_entries=self.settings.whatif_cache_entries,
                )
                engine = WhatIfEngine(
                    self.source.line_model(line), self.source.handler_settings, limits
                )
                self._engines[line] = engine
            return engine

    def state_copy(self, line: str) -> StateCopy:
        """A copy of the live state for a what-if, reused for ``whatif_state_max_age_s``.

        Under a stream of events every event makes a new state; reusing a copy for a few
        seconds keeps the baseline cache useful (the answer names the ``seq`` it ran on).
        """
        now = time.monotonic()
        with self._copies_lock:
            found = self._copies.get(line)
        if found is not None and now - found[1] <= self.settings.whatif_state_max_age_s:
            return found[0]
        state = self.source.state_copy(line)
        with self._copies_lock:
            self._copies[line] = (state, now)
        return state

    def _forget_copy(self, line: str) -> None:
        with self._copies_lock:
            self._copies.pop(line, None)

    def _run_whatif(self, line: str, request: WhatIfRequest, deadline: float) -> WhatIfResponse:
        engine = self.engine(line)
        state = self.state_copy(line)
        try:
            return engine.run(state, request, deadline=deadline)
        except WhatIfTimeout as exc:
            raise Unavailable(exc.message, code=exc.code, headers={"Retry-After": "5"}) from None
        except WhatIfTooLarge as exc:
            raise InvalidRequest(exc.message, loc=["body", *exc.loc], code=exc.code) from None
        except WhatIfError as exc:
            loc = ["body", *exc.loc] if exc.loc else None
            raise InvalidRequest(exc.message, loc=loc, code=exc.code) from None

    async def whatif(
        self, line: str, request: WhatIfRequest, client: str = "unknown"
    ) -> WhatIfResponse:
        """Run a what-if in a worker thread; at most ``whatif_concurrency`` at once.

        One ``client`` (address) has at most ``whatif_per_client`` running or waiting; more
        get 429, so one client cannot take every slot.
        """
        started = time.perf_counter()
        deadline = time.monotonic() + self.settings.whatif_time_budget_s
        outcome = "error"
        try:
            await anyio.to_thread.run_sync(self._line, line)
            limit = self.settings.whatif_concurrency + self.settings.whatif_queue
            if self._whatif_inflight >= limit:
                raise TooBusy(
                    f"{self._whatif_inflight} what-ifs are running or waiting, the most this "
                    "server takes; retry shortly", headers={"Retry-After": "2"},
                )
            mine = self._whatif_clients.get(client, 0)
            if mine >= self.settings.whatif_per_client:
                raise TooBusy(
                    f"{mine} what-ifs from {client} are running or waiting, the most one client "
                    "may have; wait for one to finish", headers={"Retry-After": "2"},
                )
            if self._whatif_limiter is None:
                self._whatif_limiter = anyio.CapacityLimiter(self.settings.whatif_concurrency)
            self._whatif_inflight += 1
            self._whatif_clients[client] = mine + 1  # the event loop's thread only: no lock
            try:
                response = await anyio.to_thread.run_sync(
                    self._run_whatif, line, request, deadline, limiter=self._whatif_limiter
                )
            finally:
                self._whatif_inflight -= 1
                left = self._whatif_clients.pop(client) - 1
                if left:  # bounded: only clients with what-ifs in flight are kept
                    self._whatif_clients[client] = left
            outcome = "cached" if response.baseline_cached else "ok"
            response.elapsed_ms = (time.perf_counter() - started) * 1000.0
            return response
        except ApiError as exc:
            outcome = exc.code
            raise
        finally:  # a known line id or "unknown": unknown names cannot grow /metrics
            label = line if line in self.source.line_ids else "unknown"
            self.metrics.whatif.observe(time.perf_counter() - started, label, outcome)
            self.metrics.whatif_requests.inc(label, outcome)

    # ----- metrics ---------------------------------------------------------------------
    def _summary_gauges(self, line_ids: list[str]) -> list[str]:
        """Per-lubricator and per-curve gauges, read from each line's summary."""
        lubs: list[tuple[dict[str, str], dict[str, Any]]] = []
        curves: list[tuple[dict[str, str], dict[str, Any]]] = []
        settings: list[tuple[dict[str, str], float]] = []
        for line in line_ids:
            try:
                summary = self.source.summary(line)
            except ApiError:
                log.warning("metrics: the summary of line %s could not be read", line)
                continue
            for lub_id, health in sorted(summary.get("lubricators", {}).items()):
                lubs.append(({"line": line, "lubricator": lub_id}, health))
            for lub_id, state in sorted(summary.get("settings", {}).items()):
                labels = {"line": line, "lubricator": lub_id}
                settings.append((labels, 1.0 if state["unconfirmed"] else 0.0))
            for track, report in sorted(summary.get("tracks", {}).items()):
                for curve in report.get("curves", []):
                    curves.append(({"line": line, "track": track, "curve": str(curve["curve"])}, curve))
        lines: list[str] = []
        lub_gauges: tuple[tuple[str, str, Callable[[dict[str, Any]], float]], ...] = (
            ("lubtwin_lubricator_reservoir_kg", "Reservoir level (kg; reported, else modelled).",
             lambda h: float(h["reservoir_kg"])),
            ("lubtwin_lubricator_healthy", "1 when the shots match the settings (status ok) and "
             "the reservoir is above its low level, else 0.",
             lambda h: 1.0 if h["status"] == "ok" and not h["low_level"] else 0.0),
            ("lubtwin_lubricator_low_level", "1 when the reservoir is below its low level.",
             lambda h: 1.0 if h["low_level"] else 0.0),
            ("lubtwin_lubricator_expected_grams", "Grease its settings give the recent trains (g).",
             lambda h: float(h["expected_g"])),
            ("lubtwin_lubricator_reported_grams", "Grease it reported for those trains (g).",
             lambda h: float(h["reported_g"])),
            ("lubtwin_lubricator_trains_compared", "Recent trains compared.",
             lambda h: float(h["trains"])),
        )
        for name, text, value in lub_gauges:
            lines += sample_lines(name, text, "gauge", [(labels, value(h)) for labels, h in lubs])
        lines += sample_lines(
            "lubtwin_lubricator_unconfirmed", "1 when a desired setting waits for the unit's "
            "report longer than the confirm timeout (event time), else 0.", "gauge", settings,
        )
        for key, text in (("mu_min", "lowest"), ("mu_mean", "mean")):
            lines += sample_lines(
                f"lubtwin_curve_{key}", f"Published friction coefficient over the curve's outer "
                f"rail, {text} (-).", "gauge", [(labels, float(c[key])) for labels, c in curves],
            )
        return lines

    def metrics_text(self) -> str:
        """Prometheus text exposition: twin counters per line and latency histograms."""
        ready = self.open_error is None and self.source.readiness() is None
        lines = sample_lines(
            "lubtwin_ready", "1 when the twin is ready (JIT warmed up, state loaded).",
            "gauge", [({}, 1.0 if ready else 0.0)],
        )
        views: dict[str, LiveView] = {}
        if ready:
            for line in self.source.line_ids:
                try:
                    views[line] = self.source.view(line)
                except ApiError:
                    log.warning("metrics: line %s could not be read", line)
        counters = (
            ("lubtwin_events_accepted_total", "accepted", "Events and commands accepted."),
            ("lubtwin_events_rejected_total", "rejected", "Messages rejected as invalid."),
            ("lubtwin_events_duplicate_total", "duplicates", "Duplicate events ignored."),
            ("lubtwin_passages_applied_total", "passages_applied", "Passages applied."),
            ("lubtwin_passages_reapplied_total", "reapplied", "Passages re-applied (roll-back)."),
            ("lubtwin_dispenses_late_total", "late_dispenses", "Dispenses applied late."),
            ("lubtwin_dispenses_orphan_total", "orphan_dispenses", "Dispenses whose train never came."),
            ("lubtwin_passages_late_total", "late_passages", "Passages applied late."),
        )
        for name, key, text in counters:
            lines += sample_lines(
                name, text, "counter",
                [({"line": line}, float(v.counters[key])) for line, v in views.items()],
            )
        lines += sample_lines(
            "lubtwin_state_seq", "Sequence number of the current state.", "gauge",
            [({"line": line}, float(v.seq)) for line, v in views.items()],
        )
        lines += sample_lines(
            "lubtwin_event_time_seconds", "Watermark: latest event time seen (s since epoch).",
            "gauge", [({"line": line}, v.watermark_ns / 1e9) for line, v in views.items()],
        )
        lines += self._summary_gauges(list(views))
        lines += self.source.event_metrics()
        lines += self.metrics.http.render()
        lines += self.metrics.whatif.render()
        lines += self.metrics.whatif_requests.render()
        return "\n".join(lines) + "\n"


def _desired(view: LiveView, lub_id: str) -> Lubricator:
    """The lubricator as last desired: its newest pending setting, else the reported one."""
    lub = view.settings[lub_id]
    desired = LubricatorSettingsReport.model_validate(view.device[lub_id]).desired
    if desired is None:
        return lub
    return lub.model_copy(update={"controller": desired.controller, "enabled": desired.enabled})
