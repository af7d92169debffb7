"""MCP server for LLM agents (stdio): ``get_schema``, ``read_cypher``, ``text_query``, ``get_object``.

The tools use the same code as the HTTP API (``QueryRepository``, the Cypher guard, the text-query route's
logic), over one process-wide Neo4j driver and one READ session per tool call. Start with ``ssg mcp``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from neo4j import READ_ACCESS

from service.api import models
from service.api.deps import READ_RETRY_S, EncoderCache, ReadOnlyDriver
from service.api.repository import QueryRepository, SizeCache
from service.api.routes.query import run_text_query
from service.api.schema import build_schema
from service.config import Settings
from service.errors import SSGError
from service.pipeline.protocols import TextEncoder
from service.store.repository import MapStore


class AgentTools:
    """The tool implementations, callable directly (tests) or through the MCP server."""

    def __init__(
        self,
        driver: Any,
        settings: Settings,
        text_encoder_factory: Callable[[str], TextEncoder] | None = None,
    ) -> None:
        self.driver = driver
        self.settings = settings
        self.store = MapStore(ReadOnlyDriver(driver), database=settings.neo4j.database)
        self.encoders = EncoderCache(text_encoder_factory)
        self.sizes = SizeCache()

    @contextmanager
    def _repo(self) -> Iterator[QueryRepository]:
        with self.driver.session(
            database=self.settings.neo4j.database,
            default_access_mode=READ_ACCESS,
            max_transaction_retry_time=READ_RETRY_S,
        ) as s:
            yield QueryRepository(
                s,
                self.store,
                cypher_timeout_s=self.settings.api.cypher_timeout_s,
                cypher_row_limit=self.settings.api.cypher_row_limit,
                sizes=self.sizes,
            )

    def get_schema(self) -> dict[str, Any]:
        """The graph model: labels, relationship types, properties with units and meaning, example queries."""
        with self._repo() as repo:
            limits = {
                "cypher_timeout_s": self.settings.api.cypher_timeout_s,
                "cypher_row_limit": float(self.settings.api.cypher_row_limit),
            }
            return build_schema(repo.introspect(), limits).model_dump()

    def read_cypher(self, query: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        """Run one read-only Cypher query (guarded, READ transaction, timeout, row limit)."""
        with self._repo() as repo:
            r = repo.cypher(query, params or {})
            return models.CypherResponse(
                columns=r.columns, rows=r.rows, truncated=r.truncated, row_limit=repo.cypher_row_limit
            ).model_dump()

    def text_query(self, map_id: str, text: str, top_k: int = 5, as_of: int | None = None) -> dict[str, Any]:
        """Objects of a map ranked by cosine similarity to a text (open-vocabulary query)."""
        q = models.TextQuery(text=text, top_k=top_k, as_of=as_of)
        with self._repo() as repo:
            return run_text_query(repo, self.encoders, map_id, q).model_dump()

    def get_object(self, object_id: str) -> dict[str, Any]:
        """One object: geometry summary, features, relations, merges, observations."""
        with self._repo() as repo:
            return repo.get_object(object_id).model_dump()


def build_server(tools: AgentTools) -> Any:
    """An ``MCPServer`` exposing the four tools; domain errors become tool errors carrying their message."""
    from mcp.server.mcpserver import MCPServer
    from mcp.server.mcpserver.exceptions import ToolError

    server = MCPServer(
        name="ssg-scene-graph",
        instructions=(
            "Query a 3D scene graph stored in Neo4j. Call get_schema first; then read_cypher for read-only "
            "Cypher (always filter on map_id), text_query for open-vocabulary object search, get_object for details."
        ),
    )

    def guarded(fn: Callable[..., dict[str, Any]]) -> Callable[..., dict[str, Any]]:
        def call(*args: Any, **kwargs: Any) -> dict[str, Any]:
            try:
                return fn(*args, **kwargs)
            except SSGError as exc:
                raise ToolError(f"{type(exc).__name__}: {exc}") from exc

        call.__name__ = fn.__name__
        call.__doc__ = fn.__doc__
        call.__annotations__ = fn.__annotations__
        import inspect

        call.__signature__ = inspect.signature(fn)  # type: ignore[attr-defined]
        return call

    for fn in (tools.get_schema, tools.read_cypher, tools.text_query, tools.get_object):
        server.tool(name=fn.__name__, description=fn.__doc__)(guarded(fn))
    return server


def serve_stdio(settings: Settings) -> None:
    """Run the MCP server on stdio until the client disconnects."""
    from service.store.driver import create_driver

    driver = create_driver(settings)
    try:
        build_server(AgentTools(driver, settings)).run("stdio")
    finally:
        driver.close()
