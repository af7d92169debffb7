"""Typed FastAPI dependencies: settings, the reader (one READ session per request), auth, encoders, spool."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.api.security import KeyVerifier, Role
from service.config import Settings
from service.errors import InvalidInput, StoreUnavailable
from service.runtime import Runtime, TextEncoders
from service.spool import Spool
from service.store.reader import MapReader


class AuthError(Exception):
    """A missing or invalid key (401) or a role too low for the endpoint (403)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime | None = request.app.state.runtime
    if runtime is None:
        raise StoreUnavailable(
            "the API has no connection to Neo4j; expected the store to be reachable at start-up"
        )
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_reader(request: Request) -> Iterator[MapReader]:
    """One READ session per request (``Runtime.reader``), closed when the response is sent."""
    with get_runtime(request).reader() as reader:
        yield reader


ReaderDep = Annotated[MapReader, Depends(get_reader)]


def get_encoders(request: Request) -> TextEncoders:
    return get_runtime(request).text_encoders


EncodersDep = Annotated[TextEncoders, Depends(get_encoders)]


def get_spool(request: Request) -> Spool:
    spool: Spool = request.app.state.spool
    return spool


SpoolDep = Annotated[Spool, Depends(get_spool)]


def _bearer(request: Request) -> str | None:
    header = request.headers.get("authorization")
    if header is None:
        return None
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise AuthError(401, "the Authorization header must be 'Bearer <api key>'")
    return token.strip()


API_KEY = HTTPBearer(
    scheme_name="APIKey",
    bearerFormat="API key",
    description=(
        "An API key from `ssg keys add --role read|write|admin`, sent as `Authorization: Bearer <key>`. Reads need "
        "a read key unless the API is bound to 127.0.0.1 with open reads; ingest needs write, /admin needs admin."
    ),
    auto_error=False,
)
"""The API-key scheme in the OpenAPI (the Authorize button of /docs); ``require`` checks the key itself."""


def require(role: Role) -> Callable[..., Role | None]:
    """A dependency that admits requests carrying a key of at least ``role`` (or open reads)."""

    def check(
        request: Request, _: Annotated[HTTPAuthorizationCredentials | None, Security(API_KEY)] = None
    ) -> Role | None:
        verifier: KeyVerifier = request.app.state.verifier
        token = _bearer(request)
        if token is None:
            if role is Role.read and request.app.state.open_reads:
                return None
            raise AuthError(
                401, f"this endpoint needs an API key with role '{role.value}' (Authorization: Bearer <key>)"
            )
        found = verifier.role_of(token)
        if found is None:
            raise AuthError(
                401, "the API key is not valid (unknown or revoked); expected a key from `ssg keys add`"
            )
        if not found.allows(role):
            raise AuthError(403, f"this endpoint needs role '{role.value}'; the key has role '{found.value}'")
        return found

    return check


ReadAuth = Depends(require(Role.read))
WriteAuth = Depends(require(Role.write))
AdminAuth = Depends(require(Role.admin))


def parse_vec3(text: str | None, what: str) -> tuple[float, float, float] | None:
    """Parse ``"x,y,z"`` (metres).

    Raises:
        InvalidInput: not three finite numbers.
    """
    if text is None:
        return None
    parts = text.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise InvalidInput(f"{what} must be three finite numbers 'x,y,z' in metres, got {text!r}")
    return (vals[0], vals[1], vals[2])
