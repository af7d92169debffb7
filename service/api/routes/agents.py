"""For LLM agents: the graph schema and safe read-only Cypher."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from service.api import models, queries
from service.api.deps import ReadAuth, ReaderDep, RuntimeDep, SettingsDep
from service.api.schema import compact_schema, full_schema, schema_limits

router = APIRouter(tags=["agents"], dependencies=[ReadAuth], responses=models.error_responses(401, 422))


@router.get(
    "/schema",
    summary="The graph model for agents: compact by default (at most 6,000 characters), ?full=true for all",
    response_model=models.SchemaCompact | models.SchemaPublic,
)
def schema(
    reader: ReaderDep,
    settings: SettingsDep,
    full: Annotated[
        bool,
        Query(
            description="the full form: internal properties, live types, indexes, procedures, all examples"
        ),
    ] = False,
) -> models.SchemaCompact | models.SchemaPublic:
    limits = schema_limits(settings)
    return full_schema(reader.introspect(), limits) if full else compact_schema(limits)


@router.post(
    "/cypher",
    summary="Run one read-only Cypher query (refused unless EXPLAIN says read-only; timeout and row limit)",
    responses={
        400: {
            "model": models.ErrorBody,
            "description": "refused by a guard (too long, nested too deep, not read-only), Neo4j's error "
            "message, or an answer past the byte bound",
        },
        404: {"model": models.ErrorBody, "description": "`embed` names a map that does not exist"},
        409: {"model": models.ErrorBody, "description": "`embed`: no text encoder for the map's encoder"},
        422: {
            "model": models.ErrorBody,
            "description": "an invalid body (`embed` without a map, a name clash)",
        },
        429: {"model": models.ErrorBody, "description": "the concurrent Cypher queries are at their bound"},
        504: {"model": models.ErrorBody, "description": "the query ran past its time limit"},
    },
)
def run_cypher(body: models.CypherRequest, runtime: RuntimeDep) -> models.CypherResponse:
    params: dict[str, object] = dict(body.params)
    if body.embed:
        with runtime.reader() as reader:
            params = queries.cypher_params(reader, runtime.text_encoders, body)
    result = runtime.cypher(body.query, params)
    return models.CypherResponse(
        columns=result.columns,
        rows=result.rows,
        truncated=result.truncated,
        row_limit=runtime.settings.api.cypher_row_limit,
    )
