"""The API's error handlers: domain errors (``service.errors``) to HTTP statuses in one table, and the bodies.

Every error body is ``{"error": <class>, "detail": <what was wrong, what was expected>}``.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from neo4j.exceptions import ServiceUnavailable, SessionExpired
from starlette.exceptions import HTTPException as StarletteHTTPException

from service import errors
from service.api.deps import AuthError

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


def error_response(
    status: int, kind: str, detail: str, headers: dict[str, str] | None = None
) -> JSONResponse:
    return JSONResponse({"error": kind, "detail": detail}, status_code=status, headers=headers)


def install(app: FastAPI) -> None:
    """Register the handlers of domain, auth, validation, HTTP and store-unavailable errors on ``app``."""
    app.add_exception_handler(errors.SSGError, _domain)  # type: ignore[arg-type]
    app.add_exception_handler(AuthError, _auth)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http)  # type: ignore[arg-type]
    app.add_exception_handler(ServiceUnavailable, _store_down)
    app.add_exception_handler(SessionExpired, _store_down)


async def _domain(_: Request, exc: errors.SSGError) -> JSONResponse:
    headers = None
    if isinstance(exc, errors.Overloaded):
        headers = {"Retry-After": str(max(1, round(exc.retry_after_s)))}
    return error_response(status_of(exc), type(exc).__name__, str(exc), headers)


async def _auth(_: Request, exc: AuthError) -> JSONResponse:
    headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
    return error_response(exc.status, "Unauthorized" if exc.status == 401 else "Forbidden", str(exc), headers)


async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e.get("loc", ()))
        parts.append(f"{loc}: {e.get('msg')} (got {e.get('input')!r})"[:300])
    return error_response(422, "InvalidInput", "; ".join(parts) or "invalid request")


async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
    kind = {404: "NotFound", 405: "MethodNotAllowed"}.get(exc.status_code, "HTTPError")
    return error_response(exc.status_code, kind, str(exc.detail), getattr(exc, "headers", None))


async def _store_down(_: Request, exc: Exception) -> JSONResponse:
    return error_response(
        503, "StoreUnavailable", f"Neo4j cannot be reached: {exc}; retry when the store is back"
    )
