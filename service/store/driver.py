"""One Neo4j driver per process, from the settings: an existing Neo4j, or the local one started on demand."""

from __future__ import annotations

from urllib.parse import urlsplit, urlunsplit

from neo4j import Driver, GraphDatabase
from neo4j.exceptions import AuthError, ConfigurationError

from service.config import Settings, get_settings
from service.errors import InvalidInput, StoreUnavailable


def redact_uri(uri: str) -> str:
    """The URI without user information (``bolt://user:secret@host`` -> ``bolt://host``), for logs and errors."""
    try:
        parts = urlsplit(uri)
    except ValueError:
        return "<unparsable URI>"
    host = parts.netloc.rpartition("@")[2]
    return urlunsplit((parts.scheme, host, parts.path, parts.query, parts.fragment))


def resolve_uri(settings: Settings | None = None, *, start_local: bool = True) -> str:
    """The Bolt URI to use: ``NEO4J_URI`` when set, else the local instance (started when not running)."""
    settings = settings or get_settings()
    if settings.neo4j.uri:
        return settings.neo4j.uri
    from service.store import local_neo4j

    local = settings.local_neo4j
    inst = local_neo4j.status(local.data_dir)
    if inst.running:
        return inst.uri
    if not start_local:
        raise StoreUnavailable(
            f"no NEO4J_URI is set and the local Neo4j of {local.data_dir} is not running; start it with `ssg neo4j start`"
        )
    password = settings.neo4j.password.get_secret_value() if settings.neo4j.password else None
    inst = local_neo4j.start(
        local.data_dir,
        bolt_port=local.bolt_port,
        heap=local.heap,
        pagecache=local.pagecache,
        password=password,
        timeout_s=local.start_timeout_s,
    )
    return inst.uri


def create_driver(
    settings: Settings | None = None, *, start_local: bool = True, uri: str | None = None
) -> Driver:
    """Create the process's driver and check that the server answers.

    Args:
        settings: the service settings.
        start_local: start the local Neo4j when no ``NEO4J_URI`` is set and it is not running.
        uri: the Bolt URI (default: ``resolve_uri(settings)``).

    Raises:
        InvalidInput: ``NEO4J_URI`` is not a Neo4j URI, or the server refused the credentials (not worth a retry).
        StoreUnavailable: the server does not answer (worth a retry).
    """
    settings = settings or get_settings()
    uri = uri or resolve_uri(settings, start_local=start_local)
    shown = redact_uri(uri)
    auth = None
    if settings.neo4j.password is not None:
        auth = (settings.neo4j.user, settings.neo4j.password.get_secret_value())
    # The service's queries are fixed files; Neo4j's planner notices about them (unknown property keys on a
    # fresh database) are noise in every log, so the server is asked not to send them.
    try:
        driver = GraphDatabase.driver(
            uri, auth=auth, max_connection_pool_size=64, notifications_min_severity="OFF"
        )
    except (ValueError, ConfigurationError) as exc:
        raise InvalidInput(
            f"NEO4J_URI {shown!r} is not a Neo4j URI ({exc}); expected bolt://HOST:7687 or neo4j://HOST:7687"
        ) from exc
    try:
        driver.verify_connectivity()
    except AuthError as exc:
        driver.close()
        raise InvalidInput(
            f"Neo4j at {shown} refused user {settings.neo4j.user!r}: check NEO4J_USER and NEO4J_PASSWORD"
        ) from exc
    except Exception as exc:
        driver.close()
        raise StoreUnavailable(f"Neo4j at {shown} does not answer: {exc}") from exc
    return driver
