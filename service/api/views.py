"""Store records -> the API's response models: the one place that shapes what clients see."""

from __future__ import annotations

from typing import Any

from service.api import models
from service.records import ObjectDescription, Predicate
from service.store.models import (
    FrameChanges,
    Lineage,
    MapExport,
    MapInfo,
    MapSummary,
    MergeEvent,
    ObjectDetail,
    ObjectPage,
    ObjectQuery,
    ObjectSummary,
)


def map_public(info: MapInfo) -> models.MapPublic:
    spec = info.spec
    return models.MapPublic(
        map_id=spec.map_id,
        name=spec.name,
        encoder=spec.encoder,
        semantic_dim=spec.semantic_dim,
        voxel_size=spec.voxel_size,
        last_frame=info.last_frame,
        n_objects=info.n_objects,
        up=None if info.up is None else list(info.up.axis),
        up_source=None if info.up is None else info.up.source,
    )


def maps_public(maps: list[MapSummary]) -> models.MapsPublic:
    out = [
        models.MapPublic(
            map_id=m.map_id,
            name=m.name,
            encoder=m.encoder,
            semantic_dim=m.semantic_dim,
            voxel_size=m.voxel_size,
            last_frame=m.last_frame,
            n_objects=m.n_objects,
            up=None if m.up is None else list(m.up.axis),
            up_source=None if m.up is None else m.up.source,
        )
        for m in maps
    ]
    return models.MapsPublic(maps=out, count=len(out))


def labels_public(d: ObjectDescription | None) -> dict[str, Any]:
    """The ``ObjectLabels`` fields of a stored description (none: all null)."""
    if d is None:
        return {}
    return {
        "label": d.labels[0] if d.labels else None,
        "label_score": d.label_scores[0] if d.label_scores else None,
        "labels": [
            models.LabelScore(label=a, score=b) for a, b in zip(d.labels, d.label_scores, strict=True)
        ],
        "vocabulary": d.vocabulary or None,
        "kind": d.kind,
        "size": list(d.size),
        "height": d.size[2],
        "bottom": d.bottom,
        "top": d.top,
    }


def object_public(o: ObjectSummary) -> models.ObjectPublic:
    return models.ObjectPublic.model_validate(o).model_copy(update=labels_public(o.about))


def objects_public(map_id: str, q: ObjectQuery, page: ObjectPage) -> models.ObjectsPublic:
    return models.ObjectsPublic(
        map_id=map_id,
        as_of=q.as_of,
        count=len(page.objects),
        total=page.total,
        skip=q.skip,
        limit=q.limit,
        objects=[object_public(o) for o in page.objects],
    )


def object_detail(d: ObjectDetail) -> models.ObjectDetail:
    return models.ObjectDetail(
        **labels_public(d.about),
        id=d.id,
        map_id=d.map_id,
        first_frame=d.first_frame,
        last_frame=d.last_frame,
        retired_frame=d.retired_frame,
        retired_reason=d.retired_reason,
        n_obs=d.n_obs,
        geometry=models.Geometry.model_validate(d),
        features=models.Features.model_validate(d),
        relations=[models.Relation(**x) for x in d.relations],
        merged_into=models.MergeRef(**d.merged_into) if d.merged_into else None,
        merged_from=[models.MergeRef(**x) for x in d.merged_from],
        observations=[models.ObservationPublic(**x) for x in d.observations],
    )


def predicate_public(p: Predicate) -> models.PredicatePublic:
    return models.PredicatePublic(
        subject=p.subject, predicate=p.predicate, object=p.object, score=p.score, source=p.source
    )


def export_public(e: MapExport, as_of: int | None = None, uncapped: bool = False) -> models.MapExport:
    return models.MapExport(
        as_of=as_of,
        voxels="stored" if as_of is None and not uncapped else "observed",
        map=map_public(e.info),
        objects=[models.ExportObject.model_validate(o) for o in e.objects],
        predicates=[predicate_public(p) for p in e.predicates],
    )


def frame_changes_public(map_id: str, c: FrameChanges) -> models.FrameChangesPublic:
    return models.FrameChangesPublic(
        map_id=map_id,
        frame_idx=c.frame_idx,
        created=list(c.created),
        updated=list(c.updated),
        merged=[models.MergePublic(absorbed=m.absorbed, into=m.into) for m in c.merged],
        predicates_added=[predicate_public(p) for p in c.predicates_added],
        predicates_retired=[
            models.TriplePublic(subject=s, predicate=p, object=o) for s, p, o in c.predicates_retired
        ],
        segments=[
            models.SegmentRefPublic(segment_id=s.segment_id, frame_idx=s.frame_idx, object_id=s.object_id)
            for s in c.segments
        ],
    )


def _merge_event(m: MergeEvent) -> models.MergeEventPublic:
    return models.MergeEventPublic(absorbed=m.absorbed, into=m.into, frame=m.frame)


def lineage_public(ln: Lineage) -> models.LineagePublic:
    return models.LineagePublic(
        object_id=ln.object_id,
        map_id=ln.map_id,
        first_frame=ln.first_frame,
        retired_frame=ln.retired_frame,
        retired_reason=ln.retired_reason,
        observations=[
            models.LineageObservation(frame_idx=o.frame_idx, segment_id=o.segment_id, via=o.via)
            for o in ln.observations
        ],
        absorbed=[_merge_event(m) for m in ln.absorbed],
        merged_into=_merge_event(ln.merged_into) if ln.merged_into else None,
    )
