"""The FastAPI application: ``create_app(settings)``; ``ssg api`` serves it with uvicorn.

One ``service.runtime.Runtime`` per app, opened in the lifespan (or built on a driver that tests pass in); one
READ session per request through ``deps.get_reader``. Errors map to HTTP statuses in ``handlers.ERROR_STATUS``,
the one place that does it.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager

from fastapi import APIRouter, FastAPI
from fastapi.middleware.cors import CORSMiddleware
from neo4j import Driver

from service.api import docs, handlers, middleware, queries
from service.api.console import routes as console
from service.api.metrics import Metrics
from service.api.security import KeyStore, KeyVerifier, check_startup, keys_file, reads_open
from service.config import Settings, check_production, get_settings
from service.runtime import Runtime, TextEncoderFactory
from service.spool import Spool


def create_app(
    settings: Settings | None = None,
    *,
    driver: Driver | None = None,
    text_encoder_factory: TextEncoderFactory | None = None,
) -> FastAPI:
    """Build the app.

    Args:
        settings: the service settings (default: ``get_settings()``).
        driver: a Neo4j driver owned by the caller (tests); ``None``: the lifespan opens a runtime and closes it.
        text_encoder_factory: encoder name -> text encoder (tests); default: loaded from the model settings.

    Raises:
        InvalidInput: production settings without API keys or with a default Neo4j password.
    """
    settings = settings or get_settings()
    check_production(settings)
    verifier = KeyVerifier(KeyStore(keys_file(settings)))
    check_startup(settings, verifier)
    app = FastAPI(
        title="Scene-graph semantic mapping API",
        version="0.1.0",
        description=(
            "Objects, open-vocabulary text queries, safe read-only Cypher for LLM agents, history and ingest "
            "over a scene graph stored in Neo4j. Send API keys as `Authorization: Bearer <key>` (the Authorize button)."
        ),
        lifespan=_lifespan(settings, text_encoder_factory),
        docs_url=None,  # /docs and /redoc are served with local assets (service.api.docs)
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.runtime = (
        None if driver is None else Runtime(settings, driver, text_encoder_factory=text_encoder_factory)
    )
    app.state.verifier = verifier
    app.state.open_reads = reads_open(settings)
    app.state.spool = Spool(settings.api.spool_dir, max_frames=settings.api.spool_max_frames)
    app.state.metrics = Metrics(app)
    handlers.install(app)
    for router in routers():
        app.include_router(router)
    console.mount_assets(app)
    docs.install(app)
    _add_middleware(app, settings)
    return app


def routers() -> tuple[APIRouter, ...]:
    """The API's routers, in the order their routes are matched."""
    from service.api.routes import admin, agents, history, ingest, maps, ops, query

    api = (*(m.router for m in (ops, maps, query, agents, history, ingest, admin)), admin.maps_router)
    return (*api, console.router, console.pages)


def _lifespan(
    settings: Settings, text_encoder_factory: TextEncoderFactory | None
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """Open the app's runtime at start-up unless one was built on a given driver; close what it opened."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        owned = None
        app.state.spool.clean()  # temporary files of writes a crash cut short, expired idempotency keys
        if app.state.runtime is None:
            owned = Runtime.open(settings, text_encoder_factory=text_encoder_factory)
            app.state.runtime = owned
            # Before the first request is served: the first text query then does not wait for a model load.
            with owned.reader() as reader:
                queries.warm_text_encoders(reader, owned.text_encoders)
        try:
            yield
        finally:
            if owned is not None:
                owned.close()
                app.state.runtime = None

    return lifespan


def _add_middleware(app: FastAPI, settings: Settings) -> None:
    app.add_middleware(middleware.UploadLimit, max_bytes=int(settings.api.max_upload_mb * 1e6))
    app.add_middleware(middleware.KeyBeforeBody)  # added last: runs first, before the upload is read
    if settings.api.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.api.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "Idempotency-Key"],
        )
    middleware.install_timing(app)
