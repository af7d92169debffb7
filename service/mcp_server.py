"""MCP server for LLM agents (stdio): ``get_schema``, ``read_cypher``, ``text_query``, ``get_object``.

The tools use the same code as the HTTP API (``MapReader``, the Cypher guard, ``service.api.queries``), over
the process's ``Runtime`` (its driver, READ-session options and text encoders from the model settings) and one
READ session per tool call. Start with ``ssg mcp``.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

from service.api import models, queries, views
from service.api.schema import compact_schema, schema_limits
from service.errors import SSGError
from service.runtime import Runtime


class AgentTools:
    """The tool implementations, callable directly (tests) or through the MCP server.

    Args:
        runtime: the process's runtime: its driver, database, READ-session options and text encoders.
    """

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime

    def get_schema(self) -> dict[str, Any]:
        """The graph model: labels, relationship types, properties with units and meaning, example queries."""
        return compact_schema(schema_limits(self.runtime.settings)).model_dump()

    def read_cypher(self, query: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        """Run one read-only Cypher query (guarded, READ transaction, timeout, row limit)."""
        r = self.runtime.cypher(query, params or {})
        return models.CypherResponse(
            columns=r.columns,
            rows=r.rows,
            truncated=r.truncated,
            row_limit=self.runtime.settings.api.cypher_row_limit,
        ).model_dump()

    def text_query(self, map_id: str, text: str, top_k: int = 5, as_of: int | None = None) -> dict[str, Any]:
        """Objects of a map ranked by cosine similarity to a text (open-vocabulary query)."""
        q = models.TextQuery(text=text, top_k=top_k, as_of=as_of)
        with self.runtime.reader() as reader:
            return queries.text_query(reader, self.runtime.text_encoders, map_id, q).model_dump()

    def get_object(self, object_id: str) -> dict[str, Any]:
        """One object: geometry summary, features, relations, merges, observations."""
        with self.runtime.reader() as reader:
            return views.object_detail(reader.object_detail(object_id)).model_dump()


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
        call.__signature__ = inspect.signature(fn)  # type: ignore[attr-defined]
        return call

    for fn in (tools.get_schema, tools.read_cypher, tools.text_query, tools.get_object):
        server.tool(name=fn.__name__, description=fn.__doc__)(guarded(fn))
    return server


def serve_stdio(runtime: Runtime) -> None:
    """Run the MCP server on stdio until the client disconnects."""
    build_server(AgentTools(runtime)).run("stdio")
