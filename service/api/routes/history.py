"""History for operators: what a frame changed and an object's lineage (the map as of n is GET objects?as_of=n)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path

from service.api import models
from service.api.deps import ReadAuth, RepoDep
from service.api.routes.maps import MapIdPath, ObjectIdPath

router = APIRouter(tags=["history"], dependencies=[ReadAuth])
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": models.ErrorBody, "description": "no such map, frame or object"}
}


@router.get(
    "/maps/{map_id}/frames/{frame_idx}/changes", summary="What one committed frame changed", responses=_ERRORS
)
def frame_changes(
    map_id: MapIdPath, frame_idx: Annotated[int, Path(ge=0, le=2**62)], repo: RepoDep
) -> models.FrameChangesPublic:
    c = repo.frame_changes(map_id, frame_idx)
    return models.FrameChangesPublic(
        map_id=map_id,
        frame_index=c.frame_index,
        created=list(c.created),
        updated=list(c.updated),
        merged=[models.MergePublic(absorbed=m.absorbed, into=m.into) for m in c.merged],
        predicates_added=[
            models.PredicatePublic(
                subject=p.subject, predicate=p.predicate, object=p.object, score=p.score, source=p.source
            )
            for p in c.predicates_added
        ],
        predicates_retired=[
            models.TriplePublic(subject=s, predicate=p, object=o) for s, p, o in c.predicates_retired
        ],
        segments=[
            models.SegmentRefPublic(segment_id=s.segment_id, frame_idx=s.frame_idx, object_id=s.object_id)
            for s in c.segments
        ],
    )


@router.get(
    "/objects/{object_id}/lineage", summary="An object's observations and merges over time", responses=_ERRORS
)
def lineage(object_id: ObjectIdPath, repo: RepoDep) -> models.LineagePublic:
    ln = repo.lineage(object_id)

    def ev(m: object) -> models.MergeEventPublic:
        return models.MergeEventPublic(absorbed=m.absorbed, into=m.into, frame=m.frame)  # type: ignore[attr-defined]

    return models.LineagePublic(
        object_id=ln.object_id,
        map_id=ln.map_id,
        first_frame=ln.first_frame,
        retired_frame=ln.retired_frame,
        observations=[
            models.LineageObservation(frame_idx=o.frame_idx, segment_id=o.segment_id, via=o.via)
            for o in ln.observations
        ],
        absorbed=[ev(m) for m in ln.absorbed],
        merged_into=ev(ln.merged_into) if ln.merged_into else None,
    )
