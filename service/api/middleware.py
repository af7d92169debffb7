"""The API's middleware: the key check and the upload limit (401/403 and 413 before a body is read into memory) and
request timing."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from typing import Any

from fastapi import FastAPI, Request

from service.api.handlers import error_response


class UploadLimit:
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
            await error_response(413, "PayloadTooLarge", too_big)(scope, receive, send)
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
                await error_response(413, "PayloadTooLarge", too_big)(scope, receive, send)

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


_WRITE_BODY = re.compile(r"^/maps/[^/]+/frames/?$")


class KeyBeforeBody:
    """ASGI middleware: check the API key of a request that carries a body before the body is read.

    A frame upload without a write key, or any body with an unknown or revoked key, is answered 401/403 from its
    headers alone (the route's own auth dependency runs only after FastAPI has read the whole form). Requests
    without a body pass through to the route's dependencies unchanged.
    """

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope.get("method") in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        from service.api.deps import AuthError, require
        from service.api.security import Role

        path = scope.get("path", "")
        needed = (
            Role.admin if path.startswith("/admin") else Role.write if _WRITE_BODY.match(path) else Role.read
        )
        try:
            require(needed)(Request(scope))
        except AuthError as exc:
            headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
            kind = "Unauthorized" if exc.status == 401 else "Forbidden"
            await error_response(exc.status, kind, str(exc), headers)(scope, receive, send)
            return
        await self.app(scope, receive, send)


def install_timing(app: FastAPI) -> None:
    """Observe every request's latency by method, route template and status in the app's metrics, and tell
    the client in a ``Server-Timing: app;dur=MS`` header (W3C Server Timing: the server's own share of the
    request, without the network or the client's queue)."""

    @app.middleware("http")
    async def _timing(request: Request, call_next: Callable[[Request], Any]) -> Any:
        start = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        seconds = time.perf_counter() - start
        app.state.metrics.observe(request.method, path, response.status_code, seconds)
        response.headers["Server-Timing"] = f"app;dur={seconds * 1e3:.1f}"
        return response
