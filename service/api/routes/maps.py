"""Maps and objects: list and filter, object detail, export as JSON and PLY."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Response

from service.api import models, queries, views
from service.api.deps import ReadAuth, ReaderDep, parse_vec3
from service.api.export import map_ply
from service.spool import MAP_ID_PATTERN

router = APIRouter(tags=["maps"], dependencies=[ReadAuth], responses=models.error_responses(401, 422))
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": models.ErrorBody, "description": "no such map or object"},
    422: {"model": models.ErrorBody, "description": "invalid parameters"},
}

MapIdPath = Annotated[str, Path(pattern=MAP_ID_PATTERN, description="map id")]
ObjectIdPath = Annotated[str, Path(min_length=1, max_length=300, description="object id '<map_id>:O<n>'")]


@router.get("/maps", summary="Every map with its last frame and number of alive objects")
def list_maps(reader: ReaderDep) -> models.MapsPublic:
    return views.maps_public(reader.list_maps())


@router.get("/maps/{map_id}", summary="One map's spec", responses=_ERRORS)
def get_map(map_id: MapIdPath, reader: ReaderDep) -> models.MapPublic:
    return views.map_public(reader.map_info(map_id))


@router.get(
    "/maps/{map_id}/objects",
    summary="Objects of a map: now or as of a frame, optionally inside a box or within a radius of a point",
    responses=_ERRORS,
)
def list_objects(
    map_id: MapIdPath,
    reader: ReaderDep,
    as_of: Annotated[
        int | None, Query(ge=0, le=2**62, description="frame index; objects alive after it")
    ] = None,
    box_min: Annotated[
        str | None, Query(description="'x,y,z' (m): lower corner of a box on the centroid")
    ] = None,
    box_max: Annotated[str | None, Query(description="'x,y,z' (m): upper corner")] = None,
    near: Annotated[
        str | None, Query(description="'x,y,z' (m): keep objects within radius of this point")
    ] = None,
    radius: Annotated[float | None, Query(gt=0, le=1e6, description="metres, with near")] = None,
    include_retired: Annotated[
        bool, Query(description="also list objects merged into others (now only)")
    ] = False,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 100,
) -> models.ObjectsPublic:
    q = queries.object_query(
        as_of,
        parse_vec3(box_min, "box_min"),
        parse_vec3(box_max, "box_max"),
        parse_vec3(near, "near"),
        radius,
        include_retired,
        skip,
        limit,
    )
    return views.objects_public(map_id, q, reader.objects_page(map_id, q))


@router.get(
    "/objects/{object_id}",
    summary="Object detail: geometry, features, relations, observations",
    responses=_ERRORS,
)
def get_object(object_id: ObjectIdPath, reader: ReaderDep) -> models.ObjectDetail:
    return views.object_detail(reader.object_detail(object_id))


UncappedQuery = Annotated[
    bool,
    Query(
        description="Every observed voxel of each object instead of the mapper's stored sample of at most "
        "mapping.max_voxels cells (slower: read from the segments)."
    ),
]
"""The exports' ``uncapped`` flag (JSON and PLY)."""


@router.get(
    "/maps/{map_id}/export.json",
    summary="The map now or as of a frame as JSON (objects with voxels, predicates)",
    responses={**_ERRORS, 409: {"model": models.ErrorBody, "description": "no object versions for as_of"}},
)
def export_json(
    map_id: MapIdPath,
    reader: ReaderDep,
    as_of: Annotated[
        int | None,
        Query(
            ge=0,
            description="A committed frame index: each object as the mapper had it after that frame, with every "
            "voxel observed by then (uncapped) and no descriptor; the predicates live then, scored as now.",
        ),
    ] = None,
    uncapped: UncappedQuery = False,
) -> models.MapExport:
    return views.export_public(reader.export(map_id, as_of=as_of, uncapped=uncapped), as_of, uncapped)


@router.get(
    "/maps/{map_id}/export.ply",
    summary="The map now or as of a frame as a PLY point cloud (voxel centres); instance = object number",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}}}, **_ERRORS},
)
def export_ply(
    map_id: MapIdPath,
    reader: ReaderDep,
    as_of: Annotated[
        int | None,
        Query(
            ge=0, description="A committed frame index: the map as it was after that frame (uncapped voxels)."
        ),
    ] = None,
    uncapped: UncappedQuery = False,
) -> Response:
    body = map_ply(reader, map_id, as_of=as_of, uncapped=uncapped)
    return Response(
        body,
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="{map_id}.ply"'},
    )
