"""Maps and objects: list and filter, object detail, export as JSON and PLY."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Path, Query, Response

from service.api import models
from service.api.deps import ReadAuth, RepoDep, parse_vec3
from service.api.export import ply_bytes
from service.api.repository import snapshot_public
from service.errors import InvalidInput
from service.spool import MAP_ID_PATTERN

router = APIRouter(tags=["maps"], dependencies=[ReadAuth])
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": models.ErrorBody, "description": "no such map or object"},
    422: {"model": models.ErrorBody, "description": "invalid parameters"},
}

MapIdPath = Annotated[str, Path(pattern=MAP_ID_PATTERN, description="map id")]
ObjectIdPath = Annotated[str, Path(min_length=1, max_length=300, description="object id '<map_id>:O<n>'")]


@router.get("/maps", summary="Every map with its last frame and number of alive objects")
def list_maps(repo: RepoDep) -> models.MapsPublic:
    maps = [
        models.MapPublic(
            map_id=m.map_id, name=m.name, encoder=m.encoder, last_frame=m.last_frame, n_objects=m.n_objects
        )
        for m in repo.list_maps()
    ]
    return models.MapsPublic(maps=maps, count=len(maps))


@router.get("/maps/{map_id}", summary="One map's spec", responses=_ERRORS)
def get_map(map_id: MapIdPath, repo: RepoDep) -> models.MapPublic:
    return repo.map_public(map_id)


def _inside(o: models.ObjectPublic, lo: list[float], hi: list[float]) -> bool:
    c = o.centroid or [float("nan")] * 3
    return all(a <= v <= b for v, a, b in zip(c, lo, hi, strict=True))


@router.get(
    "/maps/{map_id}/objects",
    summary="Objects of a map: now or as of a frame, optionally inside a box or within a radius of a point",
    responses=_ERRORS,
)
def list_objects(
    map_id: MapIdPath,
    repo: RepoDep,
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
    lo, hi = parse_vec3(box_min, "box_min"), parse_vec3(box_max, "box_max")
    center = parse_vec3(near, "near")
    if (lo is None) != (hi is None):
        raise InvalidInput("box_min and box_max go together; expected both corners 'x,y,z' or neither")
    if lo is not None and hi is not None and any(a > b for a, b in zip(lo, hi, strict=True)):
        raise InvalidInput(f"box_min {lo} must be <= box_max {hi} on every axis")
    if (center is None) != (radius is None):
        raise InvalidInput(
            "near and radius go together; expected near='x,y,z' and radius in metres, or neither"
        )
    if center is not None and lo is not None:
        raise InvalidInput("give either a box (box_min, box_max) or a sphere (near, radius), not both")
    if as_of is None:
        objects = repo.list_objects(
            map_id,
            box=(lo, hi) if lo is not None and hi is not None else None,
            near=(center, float(radius)) if center is not None and radius is not None else None,
            include_retired=include_retired,
            skip=skip,
            limit=limit,
        )
    else:
        if include_retired:
            raise InvalidInput(
                "include_retired applies to the map now; with as_of the alive objects of that frame are listed"
            )
        objects = [snapshot_public(s) for s in repo.objects_as_of(map_id, as_of)]
        if lo is not None and hi is not None:
            objects = [o for o in objects if _inside(o, lo, hi)]
        if center is not None and radius is not None:
            c = np.asarray(center)
            with_d = [(float(np.linalg.norm(np.asarray(o.centroid) - c)), o) for o in objects]
            objects = [
                o.model_copy(update={"distance": d})
                for d, o in sorted(with_d, key=lambda t: (t[0], t[1].id))
                if d <= radius
            ]
        objects = objects[skip : skip + limit]
    return models.ObjectsPublic(map_id=map_id, as_of=as_of, count=len(objects), objects=objects)


@router.get(
    "/objects/{object_id}",
    summary="Object detail: geometry, features, relations, observations",
    responses=_ERRORS,
)
def get_object(object_id: ObjectIdPath, repo: RepoDep) -> models.ObjectDetail:
    return repo.get_object(object_id)


@router.get(
    "/maps/{map_id}/export.json",
    summary="The map now as JSON (objects with voxels, predicates)",
    responses=_ERRORS,
)
def export_json(map_id: MapIdPath, repo: RepoDep) -> models.MapExport:
    _spec, objects, predicates = repo.export(map_id)
    summary = repo.map_public(map_id)
    return models.MapExport(
        map=summary,
        objects=[models.ExportObject(**{**o, "voxels": o["voxels"].tolist()}) for o in objects],
        predicates=[models.PredicatePublic(**p) for p in predicates],
    )


@router.get(
    "/maps/{map_id}/export.ply",
    summary="The map now as a PLY point cloud (voxel centres) coloured by instance",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}}}, **_ERRORS},
)
def export_ply(map_id: MapIdPath, repo: RepoDep) -> Response:
    spec, objects, _ = repo.export(map_id)
    body = ply_bytes([o["voxels"] for o in objects], spec.voxel_size)
    return Response(
        body,
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="{map_id}.ply"'},
    )
