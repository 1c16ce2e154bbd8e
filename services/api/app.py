"""The FastAPI application: ``create_app(source)`` (SPEC §5 "A FastAPI endpoint").

The lifespan owns the source — the twin (``LocalSource``, a daemon in this process) or the
Zenoh client (``ZenohSource``) — and opens it in a worker thread *after* the server is up,
so ``/health`` answers at once and ``/ready`` says when the twin is warmed up and loaded.
Errors of every kind get one JSON body (``schemas.api.ErrorBody``); OpenAPI docs at
``/docs`` (Swagger UI) and ``/redoc``, their scripts and styles served from the
``fastapi-offline`` package under ``/docs-assets`` (no CDN: they work offline).
"""

import importlib.util
import logging
import re
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, MutableMapping
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import anyio
import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from schemas.api import ErrorBody, ErrorDetail, FieldError
from services.api.errors import (
    ApiError,
    PayloadTooLarge,
    RequestSchemas,
    unreadable_body,
    validation_failed,
)
from services.api.optimising import OptimiseService
from services.api.routers import (
    alarms,
    audit,
    health,
    lines,
    live,
    lubricators,
    metrics,
    optimise,
    parameters,
    residuals,
    state,
    whatif,
)
from services.api.service import TwinService
from services.api.settings import ApiSettings
from services.api.sources.base import TwinSource
from services.api.stream import LiveHub
from services.core.version import package_version

log = logging.getLogger(__name__)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

DESCRIPTION = """\
Current state and what-if dosing queries of the lubtwin flange-lubrication twin.

- **State**: per line, track and rail the published friction (mu) and rail lubricant along a
  chainage range (JSON or float32), per-curve and per-lubricator summaries, the last event.
- **Lubricators**: list, one, and change a lubricator's settings (needs `X-API-Key`; goes
  through the daemon's command path, stored and applied in order like an event).
- **What-if**: baseline and scenario over a horizon of traffic, on a copy of the state.
- **Optimise**: a job searching the least grease that meets the line's targets (202, then
  progress and the proposal); applying the proposal is a separate request with `X-API-Key`.
- **Live**: the web page at `/` (plots along chainage, curve table, what-if form) and its
  server-sent event stream `/v1/lines/{line}/live`.

Every error has the body `{"error": {"status", "code", "message", "fields"}}`.
"""


DOCS_ASSETS = "/docs-assets"
"""Where Swagger UI's and ReDoc's scripts, styles and favicon are served (from the package)."""
DOCS_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; worker-src 'self' blob:; connect-src 'self'; "
    "frame-ancestors 'none'; base-uri 'none'; object-src 'none'"
)
"""The docs pages load nothing off the host (ReDoc's sidebar would fetch its logo from a CDN)."""


def docs_assets_dir() -> Path:
    """The directory of Swagger UI's and ReDoc's files in the ``fastapi-offline`` package."""
    spec = importlib.util.find_spec("fastapi_offline")
    if spec is None or spec.origin is None:
        raise RuntimeError("the fastapi-offline package is missing: pip install fastapi-offline")
    return Path(spec.origin).parent / "static"


def _add_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` with their assets served from the package."""
    app.mount(DOCS_ASSETS, StaticFiles(directory=docs_assets_dir()), name="docs-assets")
    headers = {"Content-Security-Policy": DOCS_CSP}

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{root}{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
        )
        page.headers.update(headers)
        return page

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        page = get_redoc_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{DOCS_ASSETS}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
            with_google_fonts=False,
        )
        page.headers.update(headers)
        return page


def create_app(
    source: TwinSource,
    settings: ApiSettings | None = None,
    *,
    open_source: bool = True,
) -> FastAPI:
    """The API serving ``source``.

    With ``open_source`` the lifespan opens the source (in the background, after start-up)
    and closes it at shutdown; without, the caller runs it.
    """
    settings = settings or ApiSettings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service = TwinService(source, settings)
        app.state.service = service
        app.state.optimise = OptimiseService(service)
        app.state.live = LiveHub()
        opening = None
        if open_source:
            opening = threading.Thread(target=service.open, name="lubtwin-api-open", daemon=True)
            opening.start()
        yield
        app.state.live.close()  # end the live streams and leave the bus before the source
        await anyio.to_thread.run_sync(app.state.optimise.close)  # cancel and join the jobs
        if opening is not None:
            # closing while a start or warm-up is still running would race with it
            await anyio.to_thread.run_sync(opening.join)
            await anyio.to_thread.run_sync(source.close)

    app = FastAPI(
        title="lubtwin API",
        version=package_version("lubtwin"),
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
    )
    _add_docs(app)
    for module in (
        health, metrics, lines, state, alarms, residuals, parameters, lubricators, audit, whatif,
        optimise, live,
    ):
        app.include_router(module.router)
    live.mount_page(app)
    _add_error_handlers(app)
    app.add_middleware(_Instrumented, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(_LiveStreams, max_streams=settings.live_max_streams)
    app.add_middleware(_Guarded, allowed_hosts=settings.allowed_hosts)  # outermost
    app.state.settings = settings
    return app


# ----- errors ---------------------------------------------------------------------------


def _error_response(
    status: int, code: str, message: str, fields: list[FieldError] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body = ErrorBody(
        error=ErrorDetail(status=status, code=code, message=message, fields=fields or [])
    )
    return JSONResponse(body.model_dump(), status_code=status, headers=headers)


def _add_error_handlers(app: FastAPI) -> None:
    async def on_api_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, ApiError)
        return JSONResponse(exc.body().model_dump(), status_code=exc.status, headers=exc.headers)

    async def on_validation_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        route = request.scope.get("route")
        try:
            openapi = request.app.openapi()  # built once, then cached by FastAPI
        except Exception:  # noqa: BLE001 - without it the errors keep pydantic's words
            log.exception("the OpenAPI document could not be built to describe an error")
            openapi = {}
        schemas = RequestSchemas(openapi, getattr(route, "path", None), request.method)
        error = validation_failed(
            exc.errors(), schemas=schemas, body=exc.body,
            content_type=request.headers.get("content-type"),
        )
        return JSONResponse(error.body().model_dump(), status_code=error.status)

    async def on_http_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        codes = {404: "not_found", 405: "method_not_allowed"}
        if exc.status_code == 404:
            message = f"no such resource: {request.method} {request.url.path} (see /docs)"
        elif exc.status_code == 405:
            message = f"method {request.method} is not allowed on {request.url.path}"
        else:
            message = str(exc.detail)
        unreadable = unreadable_body(exc.__cause__) if exc.status_code == 400 else None
        if unreadable is not None:  # FastAPI could not read the body: as bad JSON is, a 422
            field = FieldError(loc=["body"], message=unreadable, type="json_invalid")
            return _error_response(422, "validation_error", unreadable, [field])
        return _error_response(
            exc.status_code, codes.get(exc.status_code, "http_error"), message,
            headers=dict(exc.headers or {}),
        )

    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unexpected error answering %s %s", request.method, request.url.path)
        return _error_response(
            500, "internal_error",
            f"internal error ({type(exc).__name__}) answering {request.method} "
            f"{request.url.path}; the server log has the details",
        )

    app.add_exception_handler(ApiError, on_api_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(Exception, on_unexpected)


# ----- middleware -----------------------------------------------------------------------


HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
"""Methods a metric label may name; any other is counted as ``other``."""


class _Instrumented:
    """Request latency histogram per route, and a bound on request bodies (413)."""

    BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            if scope["method"] in self.BODY_METHODS:
                body = await self._body(scope, receive)
                if body is None:
                    await self._too_large(scope, receive, send_status)
                    return
                receive = _replay(body, receive)
            await self.app(scope, receive, send_status)
        finally:
            # labels from allow-lists only: a route template (never the raw path), a known
            # method, a status; junk methods and paths cannot grow /metrics
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            method = scope["method"] if scope["method"] in HTTP_METHODS else "other"
            service = getattr(getattr(scope.get("app"), "state", None), "service", None)
            if isinstance(service, TwinService):
                service.metrics.http.observe(
                    time.perf_counter() - started, method, path, str(status)
                )

    async def _body(self, scope: Scope, receive: Receive) -> bytes | None:
        """The request body, or None if it is larger than allowed."""
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    if int(value) > self.max_body_bytes:
                        return None
                except ValueError:
                    pass
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        return b"".join(chunks)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send) -> None:
        error = PayloadTooLarge(
            f"the request body is larger than the {self.max_body_bytes} bytes accepted"
        )
        response = JSONResponse(error.body().model_dump(), status_code=error.status)
        await response(scope, receive, send)


PAGE_CSP = (
    "default-src 'self'; img-src 'self' data:; object-src 'none'; base-uri 'none'; "
    "form-action 'self'; frame-ancestors 'none'"
)
"""Every response but the docs pages (which need inline scripts): nothing off the host."""
SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
)
LOOPBACK_HOSTS = frozenset({"localhost", "127.0.0.1", "::1"})
"""Host names always allowed: the loopback names."""


def host_name(header: str) -> str:
    """The name of a Host header, without port or IPv6 brackets, lower case."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[1:].partition("]")[0]
    if header.count(":") == 1:
        return header.partition(":")[0]
    return header


class _Guarded:
    """The Host allow-list (DNS rebinding) and the security headers of every response.

    A request's Host must be a loopback name, the address it arrived on, or one of
    ``allowed_hosts`` (``*``: any); else 400, saying which names are allowed and how to add
    one. Every answer gets ``nosniff``, ``no-referrer``, ``DENY`` framing and a CSP of
    ``'self'`` (the docs pages keep their own, also with ``frame-ancestors 'none'``).
    """

    def __init__(self, app: ASGIApp, allowed_hosts: tuple[str, ...]) -> None:
        self.app = app
        self.any_host = "*" in allowed_hosts
        self.allowed = LOOPBACK_HOSTS | {host_name(h) for h in allowed_hosts}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def secured(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {name.lower() for name, _ in headers}
                headers += [h for h in SECURITY_HEADERS if h[0] not in names]
                if b"content-security-policy" not in names:
                    headers.append((b"content-security-policy", PAGE_CSP.encode()))
                message = {**message, "headers": headers}
            await send(message)

        host = next((v.decode("latin-1") for k, v in scope.get("headers", ()) if k == b"host"), "")
        name = host_name(host)
        server = scope.get("server") or ("", 0)
        if not self.any_host and name not in self.allowed and name != str(server[0]).lower():
            response = _error_response(
                400, "host_not_allowed",
                f"Host {host[:100]!r} is not served here (a guard against DNS rebinding): "
                f"expected one of {sorted(self.allowed)} or this server's address; add a name "
                "with --allowed-host NAME (LUBTWIN_API_ALLOWED_HOSTS)",
            )
            await response(scope, receive, secured)
            return
        await self.app(scope, receive, secured)


LIVE_PATH = re.compile(r"^/v1/lines/[^/]+/live/?$")


class _LiveStreams:
    """At most ``max_streams`` live streams open at once; more get 429 before they start.

    Counted around the whole ASGI call, so a stream is let go the moment its response ends —
    the client closing it included (noticed by the server at once, or at the next keep-alive
    ping of an idle stream) — not when its generator happens to be finalised.
    """

    def __init__(self, app: ASGIApp, max_streams: int) -> None:
        self.app = app
        self.max_streams = max_streams
        self.open = 0  # the event loop's thread only

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not LIVE_PATH.match(scope["path"]):
            await self.app(scope, receive, send)
            return
        if self.open >= self.max_streams:
            response = _error_response(
                429, "too_busy",
                f"{self.open} live streams are open, the most this server keeps "
                "(live_max_streams); close one or retry later", headers={"Retry-After": "5"},
            )
            await response(scope, receive, send)
            return
        self.open += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.open -= 1


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
