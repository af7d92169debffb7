"""MCP server for LLM agents (stdio), at parity with the HTTP API's reads.

Tools: ``list_maps``, ``get_map``, ``list_objects`` (now or ``as_of`` a frame, in a box or near a point),
``get_object``, ``text_query``, ``label_objects``, ``read_cypher`` (with ``embed``), ``frame_changes``,
``object_lineage``, ``get_schema`` (compact) and ``get_full_schema``. Each returns the HTTP endpoint's response model as structured output
(its JSON schema is the tool's output schema) and describes every input field. The tools use the same code
as the HTTP API (``MapReader``, the Cypher guard, ``service.api.queries`` and ``views``) over the process's
``Runtime`` and one READ session per call. ``ssg mcp`` starts it; the text encoders of the database's maps are
loaded on a background thread at start, so the first text query does not pay for it.
"""

from __future__ import annotations

import inspect
import threading
import typing
from collections.abc import Callable
from typing import Annotated, Any, Literal

from pydantic import Field

from service import __version__
from service.api import models, queries, views
from service.api.schema import compact_schema, full_schema, schema_limits
from service.errors import SSGError
from service.runtime import Runtime

MapId = Annotated[str, Field(min_length=1, max_length=200, description="map id, from list_maps")]
ObjectId = Annotated[
    str, Field(min_length=1, max_length=300, description="object id '<map_id>:O<n>', from list_objects")
]
AsOf = Annotated[
    int | None,
    Field(default=None, ge=0, le=2**62, description="frame index: the map as of that frame; null: now"),
]
Point = Annotated[
    list[float] | None,
    Field(default=None, min_length=3, max_length=3, description="[x, y, z] in metres, world frame"),
]


class AgentTools:
    """The tool implementations, callable directly (tests) or through the MCP server.

    Args:
        runtime: the process's runtime: its driver, database, READ-session options and text encoders.
    """

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime

    def list_maps(self) -> models.MapsPublic:
        """Every map with its encoder, last committed frame and number of alive objects."""
        with self.runtime.reader() as reader:
            return views.maps_public(reader.list_maps())

    def get_map(self, map_id: MapId) -> models.MapPublic:
        """One map: its encoder, embedding dimension, voxel size, last frame and number of alive objects."""
        with self.runtime.reader() as reader:
            return views.map_public(reader.map_info(map_id))

    def list_objects(
        self,
        map_id: MapId,
        as_of: AsOf = None,
        box_min: Annotated[
            Point, Field(description="[x, y, z] m: lower corner of a box on the centroid")
        ] = None,
        box_max: Annotated[Point, Field(description="[x, y, z] m: upper corner of that box")] = None,
        near: Annotated[Point, Field(description="[x, y, z] m: objects within radius of this point")] = None,
        radius: Annotated[float | None, Field(gt=0, le=1e6, description="metres, with near")] = None,
        include_retired: Annotated[
            bool, Field(description="also objects merged into others (now only)")
        ] = False,
        skip: Annotated[int, Field(ge=0, le=1_000_000, description="objects to skip (paging)")] = 0,
        limit: Annotated[int, Field(ge=1, le=10_000, description="objects at most")] = 100,
    ) -> models.ObjectsPublic:
        """Objects of a map with labels, kind, size and box: now or as of a frame, in a box or near a point.

        In id order (O2 before O10), or nearest first around a point."""

        def vec(v: list[float] | None) -> tuple[float, float, float] | None:
            return None if v is None else (float(v[0]), float(v[1]), float(v[2]))

        q = queries.object_query(
            as_of, vec(box_min), vec(box_max), vec(near), radius, include_retired, skip, limit
        )
        with self.runtime.reader() as reader:
            return views.objects_public(map_id, q, reader.objects_page(map_id, q))

    def get_object(self, object_id: ObjectId) -> models.ObjectDetail:
        """One object: labels, kind, size, geometry, features, relations both ways, merges, observations."""
        with self.runtime.reader() as reader:
            return views.object_detail(reader.object_detail(object_id))

    def text_query(
        self,
        map_id: MapId,
        text: Annotated[
            str, Field(min_length=1, max_length=1000, description="what to look for, e.g. 'a red mug'")
        ],
        top_k: Annotated[int, Field(ge=1, le=100, description="hits at most")] = 5,
        as_of: AsOf = None,
    ) -> models.TextQueryResult:
        """Objects of a map ranked by the cosine similarity (-1..1) of their embedding to a text's."""
        q = models.TextQuery(text=text, top_k=top_k, as_of=as_of)
        with self.runtime.reader() as reader:
            return queries.text_query(reader, self.runtime.text_encoders, map_id, q)

    def label_objects(
        self,
        map_id: MapId,
        labels: Annotated[
            list[str] | None,
            Field(
                default=None,
                min_length=1,
                max_length=1000,
                description="label prompts, e.g. ['mug', 'table']",
            ),
        ] = None,
        label_set: Annotated[
            Literal["scannet200", "nyu40"] | None,
            Field(default=None, description="a named label set instead of labels"),
        ] = None,
        as_of: AsOf = None,
    ) -> models.LabelResult:
        """Every object of a map labelled with its most similar label of a list or a named set (per query)."""
        q = models.LabelQuery(labels=labels, label_set=label_set, as_of=as_of)
        with self.runtime.reader() as reader:
            return queries.label_query(reader, self.runtime.text_encoders, map_id, q)

    def read_cypher(
        self,
        query: Annotated[
            str, Field(min_length=1, max_length=20000, description="read-only Cypher; values as $parameters")
        ],
        params: Annotated[
            dict[str, Any] | None,
            Field(default=None, description="query parameters, e.g. {'map_id': 'demo'}"),
        ] = None,
        embed: Annotated[
            dict[str, str] | None,
            Field(
                default=None,
                description=(
                    "parameter name -> text, e.g. {'q': 'a red mug'}: $q becomes the text's embedding in the map's "
                    "encoder. Rank with vector.similarity.cosine(o.embedding, $q), which returns (1 + cos) / 2 in "
                    "[0, 1] (1 same, 0.5 unrelated, 0 opposite)"
                ),
            ),
        ] = None,
        map: Annotated[
            str | None,
            Field(default=None, description="the map whose encoder embeds `embed`; default params.map_id"),
        ] = None,
    ) -> models.CypherResponse:
        """Run one read-only Cypher query (EXPLAIN-checked, READ transaction, timeout, row limit); call
        get_schema first. Example: query "MATCH (o:Object {map_id: $map_id}) RETURN o.id, o.label,
        vector.similarity.cosine(o.embedding, $q) AS score ORDER BY score DESC LIMIT 5", params
        {"map_id": "demo"}, embed {"q": "a red mug"}."""
        request = models.CypherRequest(query=query, params=params or {}, embed=embed or {}, map=map)
        bound: dict[str, object] = dict(request.params)
        if request.embed:
            with self.runtime.reader() as reader:
                bound = queries.cypher_params(reader, self.runtime.text_encoders, request)
        r = self.runtime.cypher(request.query, bound)
        return models.CypherResponse(
            columns=r.columns,
            rows=r.rows,
            truncated=r.truncated,
            row_limit=self.runtime.settings.api.cypher_row_limit,
        )

    def frame_changes(
        self, map_id: MapId, frame_idx: Annotated[int, Field(ge=0, le=2**62, description="a committed frame")]
    ) -> models.FrameChangesPublic:
        """What one committed frame changed: objects created, updated, merged; predicates added and retired."""
        with self.runtime.reader() as reader:
            return views.frame_changes_public(map_id, reader.frame_changes(map_id, frame_idx))

    def object_lineage(self, object_id: ObjectId) -> models.LineagePublic:
        """An object's history: its observations per frame (own or through merged objects) and its merges."""
        with self.runtime.reader() as reader:
            return views.lineage_public(reader.lineage(object_id))

    def get_schema(self) -> models.SchemaCompact:
        """The graph model, compact (<= 6,000 characters): labels, properties with type and unit,
        relationships, the as-of pattern, five worked example queries, the Cypher limits. Call it first."""
        return compact_schema(schema_limits(self.runtime.settings))

    def get_full_schema(self) -> models.SchemaPublic:
        """The whole graph model: also the internal properties, the types seen in the database, the indexes, the
        allowed procedures, every example query and the model document."""
        with self.runtime.reader() as reader:
            return full_schema(reader.introspect(), schema_limits(self.runtime.settings))

    def warm(self) -> list[str]:
        """Load the text encoders of the database's maps (``queries.warm_text_encoders``); returns their names."""
        with self.runtime.reader() as reader:
            return queries.warm_text_encoders(reader, self.runtime.text_encoders)

    def tools(self) -> tuple[Callable[..., Any], ...]:
        return (
            self.list_maps,
            self.get_map,
            self.list_objects,
            self.get_object,
            self.text_query,
            self.label_objects,
            self.read_cypher,
            self.frame_changes,
            self.object_lineage,
            self.get_schema,
            self.get_full_schema,
        )


def build_server(tools: AgentTools) -> Any:
    """An ``MCPServer`` exposing the tools with structured output; domain errors become tool errors."""
    from mcp.server.mcpserver import MCPServer
    from mcp.server.mcpserver.exceptions import ToolError
    from mcp_types import ToolAnnotations

    server = MCPServer(
        name="ssg-scene-graph",
        title="Scene-graph semantic map",
        version=__version__,
        instructions=(
            "Query 3D scene graphs stored in Neo4j. Call get_schema first; list_maps for the maps; list_objects, "
            "text_query and label_objects for objects (labels, kind, size); read_cypher for read-only Cypher "
            "(always filter on map_id; embed texts as $parameters); frame_changes and object_lineage for history."
        ),
    )

    def guarded(fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            try:
                return fn(*args, **kwargs)
            except SSGError as exc:
                raise ToolError(f"{type(exc).__name__}: {exc}") from exc

        call.__name__ = fn.__name__
        call.__doc__ = fn.__doc__
        # Resolved types (this module postpones annotations): the tool's input and output schemas come from them.
        call.__annotations__ = typing.get_type_hints(fn, include_extras=True)
        call.__signature__ = inspect.signature(fn, eval_str=True)  # type: ignore[attr-defined]
        return call

    read_only = ToolAnnotations(
        read_only_hint=True, destructive_hint=False, idempotent_hint=True, open_world_hint=False
    )
    for fn in tools.tools():
        doc = inspect.cleandoc(fn.__doc__ or "")
        server.tool(name=fn.__name__, description=doc, annotations=read_only, structured_output=True)(
            guarded(fn)
        )
    return server


def serve_stdio(runtime: Runtime) -> None:
    """Run the MCP server on stdio until the client disconnects, warming the text encoders meanwhile."""
    tools = AgentTools(runtime)
    threading.Thread(target=tools.warm, name="warm-text-encoders", daemon=True).start()
    build_server(tools).run("stdio")
