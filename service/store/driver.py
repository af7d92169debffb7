"""One Neo4j driver per process, from the settings: an existing Neo4j, or the local one started on demand."""

from __future__ import annotations

from neo4j import Driver, GraphDatabase

from service.config import Settings, get_settings
from service.errors import StoreUnavailable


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


def create_driver(settings: Settings | None = None, *, start_local: bool = True) -> Driver:
    """Create the process's driver and check that the server answers.

    Raises:
        StoreUnavailable: the server does not answer.
    """
    settings = settings or get_settings()
    uri = resolve_uri(settings, start_local=start_local)
    auth = None
    if settings.neo4j.password is not None:
        auth = (settings.neo4j.user, settings.neo4j.password.get_secret_value())
    # The service's queries are fixed files; Neo4j's planner notices about them (unknown property keys on a
    # fresh database) are noise in every log, so the server is asked not to send them.
    driver = GraphDatabase.driver(
        uri, auth=auth, max_connection_pool_size=64, notifications_min_severity="OFF"
    )
    try:
        driver.verify_connectivity()
    except Exception as exc:
        driver.close()
        raise StoreUnavailable(f"Neo4j at {uri} does not answer: {exc}") from exc
    return driver
