"""Open-vocabulary queries: rank objects by a text, label objects against a prompt set."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.api import models, queries
from service.api.deps import EncodersDep, ReadAuth, ReaderDep
from service.api.routes.maps import MapIdPath

router = APIRouter(tags=["queries"], dependencies=[ReadAuth], responses=models.error_responses(401, 422))
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": models.ErrorBody, "description": "no such map"},
    409: {"model": models.ErrorBody, "description": "the map's encoder has no matching text encoder here"},
    422: {"model": models.ErrorBody, "description": "invalid body"},
    503: {"model": models.ErrorBody, "description": "the text encoder cannot be loaded"},
}


@router.post(
    "/maps/{map_id}/query/text", summary="Objects ranked by cosine similarity to a text", responses=_ERRORS
)
def text_query(
    map_id: MapIdPath, body: models.TextQuery, reader: ReaderDep, encoders: EncodersDep
) -> models.TextQueryResult:
    return queries.text_query(reader, encoders, map_id, body)


@router.post(
    "/maps/{map_id}/query/label",
    summary="Label every object with the most similar prompt of a label set",
    responses=_ERRORS,
)
def label_query(
    map_id: MapIdPath, body: models.LabelQuery, reader: ReaderDep, encoders: EncodersDep
) -> models.LabelResult:
    return queries.label_query(reader, encoders, map_id, body)
