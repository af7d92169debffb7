"""For LLM agents: the graph schema and safe read-only Cypher."""

from __future__ import annotations

from fastapi import APIRouter

from service.api import models
from service.api.deps import ReadAuth, ReaderDep, RuntimeDep, SettingsDep
from service.api.schema import build_schema

router = APIRouter(tags=["agents"], dependencies=[ReadAuth])


@router.get(
    "/schema", summary="Labels, relationship types, properties with units and meaning, example queries"
)
def schema(reader: ReaderDep, settings: SettingsDep) -> models.SchemaPublic:
    return build_schema(
        reader.introspect(),
        {
            "cypher_timeout_s": settings.api.cypher_timeout_s,
            "cypher_row_limit": float(settings.api.cypher_row_limit),
        },
    )


@router.post(
    "/cypher",
    summary="Run one read-only Cypher query (refused unless EXPLAIN says read-only; timeout and row limit)",
    responses={
        400: {
            "model": models.ErrorBody,
            "description": "refused by a guard (too long, nested too deep, not read-only), Neo4j's error "
            "message, or an answer past the byte bound",
        },
        429: {"model": models.ErrorBody, "description": "the concurrent Cypher queries are at their bound"},
        504: {"model": models.ErrorBody, "description": "the query ran past its time limit"},
    },
)
def run_cypher(body: models.CypherRequest, runtime: RuntimeDep) -> models.CypherResponse:
    result = runtime.cypher(body.query, body.params)
    return models.CypherResponse(
        columns=result.columns,
        rows=result.rows,
        truncated=result.truncated,
        row_limit=runtime.settings.api.cypher_row_limit,
    )
