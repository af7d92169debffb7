"""The FastAPI application: ``create_app(settings)``; ``ssg api`` serves it with uvicorn.

One ``service.runtime.Runtime`` per app, opened in the lifespan (or built on a driver that tests pass in); one
READ session per request through ``deps.get_reader``. Domain errors (``service.errors``) map to HTTP statuses in ``ERROR_STATUS``,
the one place that does it; every error body is ``{"error": <class>, "detail": <what was wrong, what was
expected>}``.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from neo4j import Driver
from neo4j.exceptions import ServiceUnavailable, SessionExpired
from starlette.exceptions import HTTPException as StarletteHTTPException

from service import errors
from service.api.deps import AuthError
from service.api.metrics import Metrics
from service.api.security import KeyStore, KeyVerifier, check_startup, keys_file, reads_open
from service.config import Settings, check_production, get_settings
from service.runtime import Runtime, TextEncoderFactory
from service.spool import Spool

ERROR_STATUS: tuple[tuple[type[errors.SSGError], int], ...] = (
    (errors.LeaseHeld, 409),
    (errors.Conflict, 409),
    (errors.InvalidInput, 422),
    (errors.NotFound, 404),
    (errors.QueryRefused, 400),
    (errors.QueryTimeout, 504),
    (errors.Overloaded, 429),
    (errors.StoreUnavailable, 503),
    (errors.ModelUnavailable, 503),
)
"""Domain error class -> HTTP status; the first matching class wins (subclasses listed first)."""


def status_of(exc: errors.SSGError) -> int:
    for cls, status in ERROR_STATUS:
        if isinstance(exc, cls):
            return status
    return 400


def _error(status: int, kind: str, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": kind, "detail": detail}, status_code=status, headers=headers)


class _UploadLimit:
    """ASGI middleware: refuse bodies above the upload limit (413) before they are read into memory."""

    def __init__(self, app: Any, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope.get("headers") or []).get(b"content-length")
        too_big = f"the request body is larger than the {self.max_bytes / 1e6:g} MB upload limit; expected a smaller frame"
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await _error(413, "PayloadTooLarge", too_big)(scope, receive, send)
            return
        seen = 0
        exceeded = False
        replied = False

        async def counting_receive() -> Any:
            nonlocal seen, exceeded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    exceeded = True
                    raise _BodyTooLarge(too_big)
            return message

        async def reply_413() -> None:
            nonlocal replied
            if not replied:
                replied = True
                await _error(413, "PayloadTooLarge", too_big)(scope, receive, send)

        async def guarded_send(message: Any) -> None:
            # The framework may turn the aborted body read into its own error response; answer 413 instead.
            if exceeded:
                await reply_413()
                return
            await send(message)

        try:
            await self.app(scope, counting_receive, guarded_send)
        except _BodyTooLarge:
            await reply_413()


class _BodyTooLarge(Exception):
    pass


def create_app(
    settings: Settings | None = None,
    *,
    driver: Driver | None = None,
    text_encoder_factory: TextEncoderFactory | None = None,
) -> FastAPI:
    """Build the app.

    Args:
        settings: the service settings (default: ``get_settings()``).
        driver: a Neo4j driver owned by the caller (tests); ``None``: the lifespan creates one and closes it.
        text_encoder_factory: encoder name -> text encoder (tests); default ``text_encoder_for``.

    Raises:
        InvalidInput: production settings without API keys or with a default Neo4j password.
    """
    settings = settings or get_settings()
    check_production(settings)
    verifier = KeyVerifier(KeyStore(keys_file(settings)))
    check_startup(settings, verifier)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        owned = None
        if app.state.runtime is None:
            owned = Runtime.open(settings, text_encoder_factory=text_encoder_factory)
            app.state.runtime = owned
        try:
            yield
        finally:
            if owned is not None:
                owned.close()
                app.state.runtime = None

    app = FastAPI(
        title="Scene-graph semantic mapping API",
        version="0.1.0",
        description=(
            "Objects, open-vocabulary text queries, safe read-only Cypher for LLM agents, history and ingest "
            "over a scene graph stored in Neo4j. Send API keys as 'Authorization: Bearer <key>'."
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.runtime = (
        None if driver is None else Runtime(settings, driver, text_encoder_factory=text_encoder_factory)
    )
    app.state.verifier = verifier
    app.state.open_reads = reads_open(settings)
    app.state.spool = Spool(settings.api.spool_dir, max_frames=settings.api.spool_max_frames)
    app.state.metrics = Metrics(app)

    @app.exception_handler(errors.SSGError)
    async def _domain(_: Request, exc: errors.SSGError) -> JSONResponse:
        headers = None
        if isinstance(exc, errors.Overloaded):
            headers = {"Retry-After": str(max(1, round(exc.retry_after_s)))}
        return _error(status_of(exc), type(exc).__name__, str(exc), headers)

    @app.exception_handler(AuthError)
    async def _auth(_: Request, exc: AuthError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return _error(exc.status, "Unauthorized" if exc.status == 401 else "Forbidden", str(exc), headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for e in exc.errors():
            loc = ".".join(str(p) for p in e.get("loc", ()))
            parts.append(f"{loc}: {e.get('msg')} (got {e.get('input')!r})"[:300])
        return _error(422, "InvalidInput", "; ".join(parts) or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = {404: "NotFound", 405: "MethodNotAllowed"}.get(exc.status_code, "HTTPError")
        return _error(exc.status_code, kind, str(exc.detail), getattr(exc, "headers", None))

    @app.exception_handler(ServiceUnavailable)
    @app.exception_handler(SessionExpired)
    async def _store_down(_: Request, exc: Exception) -> JSONResponse:
        return _error(
            503, "StoreUnavailable", f"Neo4j cannot be reached: {exc}; retry when the store is back"
        )

    from service.api.routes import admin, agents, history, ingest, maps, ops, query

    for module in (ops, maps, query, agents, history, ingest, admin):
        app.include_router(module.router)

    app.add_middleware(_UploadLimit, max_bytes=int(settings.api.max_upload_mb * 1e6))
    if settings.api.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.api.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type"],
        )

    @app.middleware("http")
    async def _timing(request: Request, call_next: Callable[[Request], Any]) -> Any:
        start = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        app.state.metrics.observe(request.method, path, response.status_code, time.perf_counter() - start)
        return response

    return app
