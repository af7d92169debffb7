"""Shared fixtures. Neo4j for tests comes from one place, in this order:

1. ``NEO4J_URI`` set: that server (with ``NEO4J_USER``/``NEO4J_PASSWORD``);
2. a running container engine: testcontainers' ``Neo4jContainer`` with the official 5.26 image;
3. otherwise the project's local launcher (the real engine from Maven jars) on a free port, in a temporary
   data directory, stopped at the end of the session.

Tests isolate themselves by map id (``map_id`` fixture), so they can share one database.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest


def _container_engine_available() -> bool:
    docker = shutil.which("docker")
    if docker is None:
        return False
    try:
        return subprocess.run([docker, "info"], capture_output=True, timeout=10, check=False).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def neo4j_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, tuple[str, str] | None]]:
    """(uri, auth) of the Neo4j the tests use."""
    uri = os.environ.get("NEO4J_URI")
    if uri:
        password = os.environ.get("NEO4J_PASSWORD")
        auth = (os.environ.get("NEO4J_USER", "neo4j"), password) if password else None
        yield uri, auth
        return
    if _container_engine_available():
        from testcontainers.neo4j import Neo4jContainer

        with Neo4jContainer("neo4j:5.26-community") as container:
            yield container.get_connection_url(), (container.username, container.password)
        return
    from service.store import local_neo4j

    data_dir = tmp_path_factory.mktemp("neo4j")
    inst = local_neo4j.start(data_dir, bolt_port=_free_port(), heap="1g", pagecache="512m", timeout_s=180)
    try:
        yield inst.uri, None
    finally:
        local_neo4j.stop(data_dir)


@pytest.fixture(scope="session")
def driver(neo4j_server: tuple[str, tuple[str, str] | None]) -> Iterator[object]:
    """One driver for the whole session, as in the service (one per process)."""
    from neo4j import GraphDatabase

    uri, auth = neo4j_server
    drv = GraphDatabase.driver(uri, auth=auth)
    drv.verify_connectivity()
    yield drv
    drv.close()


@pytest.fixture
def index_state(driver: Any) -> Callable[[str], dict[str, int]]:
    """How a map's objects stand with the vector index: ``queued`` (``:IndexPending``), ``copies`` (with an
    ``embedding_indexed``) and ``n`` (all, retired ones included)."""

    def state(map_id: str) -> dict[str, int]:
        with driver.session() as s:
            return dict(
                s.run(
                    "MATCH (o:Object {map_id: $m}) RETURN count(CASE WHEN o:IndexPending THEN 1 END) AS queued, "
                    "count(o.embedding_indexed) AS copies, count(o) AS n",
                    m=map_id,
                ).single()
            )

    return state


@pytest.fixture
def cli_env(
    neo4j_server: tuple[str, tuple[str, str] | None], monkeypatch: pytest.MonkeyPatch
) -> Iterator[None]:
    """The test Neo4j in the environment the ``ssg`` commands read (``NEO4J_URI`` and its credentials), with
    the settings cache cleared before and after."""
    from service.config import get_settings

    uri, auth = neo4j_server
    monkeypatch.setenv("NEO4J_URI", uri)
    if auth:
        monkeypatch.setenv("NEO4J_USER", auth[0])
        monkeypatch.setenv("NEO4J_PASSWORD", auth[1])
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


@pytest.fixture
def map_id() -> str:
    """A map id unique to the test, so that tests sharing a database never see each other's data."""
    return f"test-{uuid.uuid4().hex[:12]}"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def runtime(driver: Any) -> Any:
    """The service's composition root on the session's driver (default settings, database ``neo4j``)."""
    from service.config import Settings
    from service.runtime import Runtime

    return Runtime(Settings(), driver)


@pytest.fixture
def reader(runtime: Any) -> Iterator[Any]:
    """The read side (``MapReader``) over one READ session, as a request gets it."""
    with runtime.reader() as r:
        yield r
