"""Typed FastAPI dependencies: settings, the repository (one READ session per request), auth, encoders, spool."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from typing import Annotated, Any

from fastapi import Depends, Request
from neo4j import READ_ACCESS

from service.api.repository import QueryRepository
from service.api.security import KeyVerifier, Role
from service.config import ModelSettings, Settings
from service.errors import InvalidInput, StoreUnavailable
from service.pipeline.protocols import TextEncoder
from service.spool import Spool

READ_RETRY_S = 2.0
"""How long a request's read retries a transient store failure before answering 503 (the driver's default, 30 s,
would hold every request of an outage for half a minute)."""


class ReadOnlyDriver:
    """The process's driver as the API hands it to ``MapStore``: READ sessions with the short retry budget."""

    def __init__(self, driver: Any) -> None:
        self._driver = driver

    def session(self, **config: Any) -> Any:
        config.setdefault("default_access_mode", READ_ACCESS)
        config.setdefault("max_transaction_retry_time", READ_RETRY_S)
        return self._driver.session(**config)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._driver, name)


class AuthError(Exception):
    """A missing or invalid key (401) or a role too low for the endpoint (403)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


class EncoderCache:
    """Text encoders loaded lazily, once per encoder name, shared by all requests of the process."""

    def __init__(
        self, factory: Callable[[str], TextEncoder] | None = None, models: ModelSettings | None = None
    ) -> None:
        self._factory = factory
        self._models = models or ModelSettings()
        self._encoders: dict[str, TextEncoder] = {}
        self._lock = threading.Lock()

    def get(self, name: str) -> TextEncoder:
        with self._lock:
            enc = self._encoders.get(name)
            if enc is None:
                enc = self._default(name) if self._factory is None else self._factory(name)
                self._encoders[name] = enc
            return enc

    def _default(self, name: str) -> TextEncoder:
        from service.pipeline.encoders import text_encoder_for

        options: dict[str, object] = {"device": self._models.device}
        if name.startswith("maskclip-") and self._models.clip_path is not None:
            options["model_path"] = str(self._models.clip_path)
        return text_encoder_for(name, **options)


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_repository(request: Request) -> Iterator[QueryRepository]:
    """One READ session per request, closed when the response is sent."""
    driver = getattr(request.app.state, "driver", None)
    if driver is None:
        raise StoreUnavailable(
            "the API has no connection to Neo4j; expected the store to be reachable at start-up"
        )
    settings: Settings = request.app.state.settings
    session = driver.session(
        database=settings.neo4j.database,
        default_access_mode=READ_ACCESS,
        max_transaction_retry_time=READ_RETRY_S,
    )
    try:
        yield QueryRepository(
            session,
            request.app.state.store,
            cypher_timeout_s=settings.api.cypher_timeout_s,
            cypher_row_limit=settings.api.cypher_row_limit,
            sizes=request.app.state.sizes,
        )
    finally:
        session.close()


RepoDep = Annotated[QueryRepository, Depends(get_repository)]


def get_encoders(request: Request) -> EncoderCache:
    return request.app.state.encoders


EncodersDep = Annotated[EncoderCache, Depends(get_encoders)]


def get_spool(request: Request) -> Spool:
    return request.app.state.spool


SpoolDep = Annotated[Spool, Depends(get_spool)]


def _bearer(request: Request) -> str | None:
    header = request.headers.get("authorization")
    if header is None:
        return None
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise AuthError(401, "the Authorization header must be 'Bearer <api key>'")
    return token.strip()


def require(role: Role) -> Callable[[Request], Role | None]:
    """A dependency that admits requests carrying a key of at least ``role`` (or open reads)."""

    def check(request: Request) -> Role | None:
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


def parse_vec3(text: str | None, what: str) -> list[float] | None:
    """Parse ``"x,y,z"`` (metres).

    Raises:
        InvalidInput: not three finite numbers.
    """
    if text is None:
        return None
    import math

    parts = text.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise InvalidInput(f"{what} must be three finite numbers 'x,y,z' in metres, got {text!r}")
    return vals
