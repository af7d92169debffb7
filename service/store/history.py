"""History reads: what a frame changed, and an object's lineage (its observations and merges).

Functions over one transaction or record, used by ``MapReader.frame_changes`` and ``MapReader.lineage``.
"""

from __future__ import annotations

from neo4j import ManagedTransaction, Record

import cypher
from service.errors import NotFound
from service.ids import FrameUid, ObjectId, SegmentId
from service.records import PREDICATES, Merge, Predicate
from service.store import rows
from service.store.models import FrameChanges, Lineage, MergeEvent, Observation, SegmentRef


def read_frame_changes(tx: ManagedTransaction, map_id: str, frame_idx: int) -> FrameChanges:
    """What frame ``frame_idx`` of the map changed. Raises NotFound (the frame is not committed)."""
    uid = str(FrameUid(map_id, frame_idx))
    info = tx.run(cypher.load("store/frame_info"), frame_uid=uid).single()
    if info is None:
        raise NotFound(f"map {map_id} has no committed frame {frame_idx}")
    segs = tx.run(cypher.load("store/frame_segments"), map_id=map_id, frame_idx=frame_idx)
    segments = sorted(
        (SegmentRef(r["segment_id"], r["frame_idx"], r["object_id"]) for r in segs),
        key=lambda s: SegmentId.sort_key(s.segment_id),
    )
    merges = [
        Merge(r["absorbed"], r["into"]) for r in tx.run(cypher.load("store/frame_merges"), frame_uid=uid)
    ]
    added: list[Predicate] = []
    retired: list[tuple[str, str, str]] = []
    found = tx.run(
        cypher.load("store/frame_predicates"),
        map_id=map_id,
        frame_idx=frame_idx,
        predicate_types=list(PREDICATES),
    )
    for r in found:
        if r["added"]:
            added.append(rows.predicate(r))
        if r["retired"]:
            retired.append((r["subject"], r["predicate"], r["object"]))
    return FrameChanges(
        frame_idx=frame_idx,
        created=tuple(info["created"] or ()),
        updated=tuple(info["updated"] or ()),
        merged=tuple(merges),
        predicates_added=tuple(sorted(added, key=lambda p: (p.subject, p.predicate, p.object))),
        predicates_retired=tuple(sorted(retired)),
        segments=tuple(segments),
    )


def lineage_of(object_id: str, rec: Record) -> Lineage:
    """An object's lineage from its ``store/lineage`` record."""
    obs = sorted(
        (Observation(frame_idx=int(f), segment_id=s, via=v) for f, s, v in rec["observations"]),
        key=lambda o: (o.frame_idx, SegmentId.sort_key(o.segment_id)),
    )
    absorbed = sorted(
        (MergeEvent(absorbed=a, into=b, frame=int(f)) for a, b, f in rec["absorbed"]),
        key=lambda m: (m.frame, ObjectId.sort_key(m.absorbed)),
    )
    merged_into = (
        MergeEvent(absorbed=object_id, into=rec["merged_into"], frame=int(rec["merged_frame"]))
        if rec["merged_into"] is not None
        else None
    )
    return Lineage(
        object_id=object_id,
        map_id=rec["map_id"],
        first_frame=rec["first_frame"],
        retired_frame=rec["retired_frame"],
        retired_reason=rec["retired_reason"],
        observations=tuple(obs),
        absorbed=tuple(absorbed),
        merged_into=merged_into,
    )
