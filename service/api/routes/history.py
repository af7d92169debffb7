"""History for operators: what a frame changed and an object's lineage (the map as of n is GET objects?as_of=n)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path

from service.api import models, views
from service.api.deps import ReadAuth, ReaderDep
from service.api.routes.maps import MapIdPath, ObjectIdPath

router = APIRouter(tags=["history"], dependencies=[ReadAuth], responses=models.error_responses(401, 422))
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": models.ErrorBody, "description": "no such map, frame or object"}
}


@router.get(
    "/maps/{map_id}/frames/{frame_idx}/changes", summary="What one committed frame changed", responses=_ERRORS
)
def frame_changes(
    map_id: MapIdPath, frame_idx: Annotated[int, Path(ge=0, le=2**62)], reader: ReaderDep
) -> models.FrameChangesPublic:
    return views.frame_changes_public(map_id, reader.frame_changes(map_id, frame_idx))


@router.get(
    "/objects/{object_id}/lineage", summary="An object's observations and merges over time", responses=_ERRORS
)
def lineage(object_id: ObjectIdPath, reader: ReaderDep) -> models.LineagePublic:
    return views.lineage_public(reader.lineage(object_id))
