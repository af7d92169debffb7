"""Admin: API keys (metadata only) and the spool's state."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request

from service.api import models
from service.api.deps import AdminAuth, RuntimeDep, SpoolDep
from service.api.routes.maps import MapIdPath
from service.errors import NotFound
from service.spool import SpoolRemoval

router = APIRouter(
    prefix="/admin", tags=["admin"], dependencies=[AdminAuth], responses=models.error_responses(401, 403)
)
maps_router = APIRouter(tags=["admin"], dependencies=[AdminAuth], responses=models.error_responses(401, 403))


@router.get("/keys", summary="API keys (ids, names, roles; never the keys)")
def list_keys(request: Request) -> list[models.KeyPublic]:
    return [
        models.KeyPublic(
            key_id=k.key_id, name=k.name, role=k.role.value, created_at=k.created_at, revoked_at=k.revoked_at
        )
        for k in request.app.state.verifier.store.load()
    ]


@router.get("/spool", summary="Frames waiting in the ingest spool per map, and those in dead letter")
def spool_status(spool: SpoolDep) -> models.SpoolPublic:
    st = spool.status()
    dead = [
        models.DeadLetterPublic(
            map_id=e.map_id, frame_idx=e.frame_idx, reason=e.reason, at=e.at, path=str(e.path)
        )
        for e in spool.dead_letters()[:1000]
    ]
    return models.SpoolPublic(
        pending=dict(st.pending), total=st.total, max_frames=spool.max_frames, dead_letter=dead
    )


@maps_router.delete(
    "/maps/{map_id}",
    summary="Delete a map with its frames, segments, objects, history and ingest spool, in batches; says what "
    "was deleted",
    responses={
        **models.error_responses(404, 422, s404="no such map"),
        409: {"model": models.ErrorBody, "description": "a live worker holds the map's writer lease"},
    },
)
def delete_map(
    map_id: MapIdPath,
    runtime: RuntimeDep,
    spool: SpoolDep,
    keep_spool: Annotated[
        bool, Query(description="keep the map's spool folder (frames not mapped yet, dead letter)")
    ] = False,
) -> models.MapDeletedPublic:
    deleted = runtime.store().delete_map(map_id)  # LeaseHeld (409) before anything is deleted: spool kept too
    spooled = SpoolRemoval(map_id=map_id, existed=False) if keep_spool else spool.remove_map(map_id)
    in_store = deleted.existed or deleted.frames or deleted.segments or deleted.objects
    if not in_store and not spooled.existed:
        raise NotFound(f"no map with id {map_id!r}")
    return models.MapDeletedPublic(
        map_id=map_id,
        frames=deleted.frames,
        segments=deleted.segments,
        objects=deleted.objects,
        object_versions=deleted.object_versions,
        spool_frames=spooled.pending,
        dead_letter_frames=spooled.dead_letter,
    )
