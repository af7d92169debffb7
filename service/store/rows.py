"""The one mapping between records and graph rows, both ways.

Writing: a delta's frame, objects, segments, merges and predicates become the parameter rows of the commit
statements (arrays through ``service.store.codec``). Reading: the records the statements return become
``service.records`` and ``service.store.models`` records (``MapSpec``, ``ObjectState`` bit-exact, the object
views, predicates). Nothing else in the service reads a property name of a stored node.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from jaxtyping import Int
from neo4j.spatial import CartesianPoint

from service.errors import InvalidInput
from service.ids import ObjectId
from service.records import (
    FrameDelta,
    MapSpec,
    MapUp,
    ObjectDescription,
    ObjectState,
    Predicate,
    SegmentRecord,
    UpSource,
)
from service.store import codec
from service.store.models import ObjectSnapshot, ObjectSummary

Row = dict[str, Any]
"""One parameter row of a commit statement."""
Rec = Mapping[str, Any]
"""One record a statement returned (``neo4j.Record`` or a dict)."""


# ---------------------------------------------------------------------- records -> rows


def object_row(map_id: str, frame_idx: int, o: ObjectState, about: ObjectDescription | None = None) -> Row:
    """The ``$commit.objects`` row of an object's new state (written by ``store/commit_layers``).

    ``about`` (labels, kind, size) adds its properties; without it the stored ones are kept as they are.
    """
    c = np.asarray(o.centroid, dtype=np.float32).reshape(3)
    row = _object_row(map_id, frame_idx, o, c)
    if about is not None:
        row["props"].update(description_props(about))
    return row


def description_props(d: ObjectDescription) -> Row:
    """An object's agent-facing properties: labels with scores, kind, gravity-aligned size."""
    return {
        "label": d.labels[0] if d.labels else None,
        "label_score": float(d.label_scores[0]) if d.label_scores else None,
        "labels": list(d.labels),
        "label_scores": [float(x) for x in d.label_scores],
        "vocabulary": d.vocabulary or None,
        "kind": d.kind,
        "size": [float(x) for x in d.size],
        "height": float(d.size[2]),
        "bottom": float(d.bottom),
        "top": float(d.top),
    }


def _object_row(map_id: str, frame_idx: int, o: ObjectState, c: np.ndarray) -> Row:
    return {
        "id": o.id,
        "cx": float(c[0]),
        "cy": float(c[1]),
        "cz": float(c[2]),
        "props": {
            "map_id": map_id,
            "first_frame": int(o.first_frame),
            "last_frame": int(o.last_frame),
            "retired_frame": None if o.retired_frame is None else int(o.retired_frame),
            "retired_reason": None if o.retired_frame is None else o.retired_reason,
            "n_obs": int(o.n_obs),
            "weight": float(o.weight),
            "bbox_min": codec.floats(o.bbox_min),
            "bbox_max": codec.floats(o.bbox_max),
            "descriptor": codec.floats(o.descriptor),
            "embedding": codec.floats(o.semantic),
            "state": state_bytes(o),
            "dense": None,  # now in `state`; removed from nodes written before it (schema 3's first layout)
            "voxels": codec.voxels_to_bytes(o.voxels),
            "n_voxels": _n_cells(o.voxels),
            "observed_runs": _flat_runs(o.observed),
            "updated_frame": frame_idx,
        },
        # The state as of this frame, kept when later frames change the object (``store/object_states_as_of``).
        "version": {
            "map_id": map_id,
            "first_frame": int(o.first_frame),
            "last_frame": int(o.last_frame),
            "n_obs": int(o.n_obs),
            "centroid": codec.floats(c),
            "bbox_min": codec.floats(o.bbox_min),
            "bbox_max": codec.floats(o.bbox_max),
            "n_voxels": _n_cells(o.voxels),
            "embedding": codec.f32_to_bytes(o.semantic),
        },
    }


def segment_row(map_id: str, frame_idx: int, s: SegmentRecord) -> Row:
    """The ``$commit.segments`` row of one observation (features as float16 history)."""
    c = np.asarray(s.centroid, dtype=np.float32).reshape(3)
    return {
        "id": s.id,
        "object_id": s.object_id,
        "cx": float(c[0]),
        "cy": float(c[1]),
        "cz": float(c[2]),
        "props": {
            "map_id": map_id,
            "frame_idx": frame_idx,
            "bbox_min": codec.floats(s.bbox_min),
            "bbox_max": codec.floats(s.bbox_max),
            "descriptor": codec.floats(s.descriptor),
            "n_points": int(s.n_points),
            "view_score": float(s.view_score),
            "pixel_box": [int(v) for v in s.pixel_box],
            "dense": codec.f16_to_bytes(s.dense),
            "semantic": codec.f16_to_bytes(s.semantic),
            "voxels": codec.voxels_to_bytes(s.voxels),
            "n_voxels": _n_cells(s.voxels),
        },
    }


def frame_props(map_id: str, delta: FrameDelta) -> Row:
    """The properties of the delta's ``:Frame`` node."""
    fr = delta.frame
    created = set(delta.created)
    return {
        "map_id": map_id,
        "idx": int(fr.frame_idx),
        "t": float(fr.timestamp),
        "pose": np.asarray(fr.T_world_cam, dtype=np.float64).reshape(16).tolist(),
        "position": CartesianPoint(np.asarray(fr.T_world_cam, dtype=np.float64)[:3, 3].tolist()),
        "K": np.asarray(fr.K, dtype=np.float64).reshape(9).tolist(),
        "width": int(fr.width),
        "height": int(fr.height),
        "n_segments": len(delta.segments),
        "created": list(delta.created),
        "updated": [o.id for o in delta.objects if o.id not in created],
    }


def merge_rows(delta: FrameDelta) -> list[Row]:
    return [{"absorbed": m.absorbed, "into": m.into} for m in delta.merges]


def predicate_rows(delta: FrameDelta) -> list[Row]:
    """``k`` is the row's position: ``store/commit_relations`` creates the rows it did not refresh."""
    return [
        {
            "k": k,
            "subject": p.subject,
            "predicate": p.predicate,
            "object": p.object,
            "score": float(p.score),
            "source": p.source,
        }
        for k, p in enumerate(delta.predicates)
    ]


def removed_predicate_rows(delta: FrameDelta) -> list[Row]:
    return [{"subject": a, "predicate": t, "object": b} for a, t, b in delta.predicates_removed]


def _n_cells(voxels: Int[np.ndarray, "M 3"]) -> int:
    return int(np.asarray(voxels).reshape(-1, 3).shape[0])


# ---------------------------------------------------------------------- rows -> records


def map_spec(r: Rec) -> MapSpec:
    return MapSpec(
        map_id=r["map_id"],
        encoder=r["encoder"],
        semantic_dim=int(r["semantic_dim"]),
        dense_dim=int(r["dense_dim"]),
        voxel_size=float(r["voxel_size"]),
        name=r["name"] or "",
    )


def map_up(r: Rec) -> MapUp | None:
    """The up axis stored on a map (``store/get_map``), or ``None`` before a frame set it."""
    if r["up"] is None:
        return None
    ax = [float(v) for v in r["up"]]
    source: UpSource = "given" if r["up_source"] == "given" else "estimated"  # the two values a commit writes
    return MapUp((ax[0], ax[1], ax[2]), source, int(r["up_frame"]))


STATE_OWN_PROPERTIES = ("id", "voxels")
"""The ``ObjectState`` fields stored as properties of their own (the key; the cells, which the API's readers
decode too); every other field travels in ``Object.state`` (``state_bytes``)."""
STATE_FIELDS = tuple(f.name for f in dataclasses.fields(ObjectState) if f.name not in STATE_OWN_PROPERTIES)
"""The fields ``Object.state`` holds: all the others, whatever ``ObjectState`` gains."""
_DEFAULTS = {
    f.name: f.default for f in dataclasses.fields(ObjectState) if f.default is not dataclasses.MISSING
}


def state_bytes(o: ObjectState) -> bytes:
    """An object's working state but its id and cells, packed (``codec.state_to_bytes``): what the mapper reads
    back in one property instead of a list of floats per vector. Float arrays as float32 (the mapper's
    precision, as ``load_state`` always returned them: bit-exact for its states)."""
    return codec.state_to_bytes([(name, _packable(getattr(o, name))) for name in STATE_FIELDS])


def _packable(v: Any) -> Any:
    if isinstance(v, np.ndarray) and v.dtype.kind == "f":
        return v.astype(np.float32, copy=False)
    return v


def object_state(r: Rec) -> ObjectState:
    """An alive object's working state, bit-exact as committed (``store/load_state_objects``): from ``state``
    and ``voxels``, or for a node written before ``state`` existed from its ``legacy`` columns.

    Raises:
        InvalidInput: the state bytes are malformed, lack a field that has no default, or hold a field this
            version does not know (written by a newer one).
    """
    if r["state"] is None:
        return _legacy_state(r["id"], r["voxels"], r["legacy"])
    fields = codec.state_from_bytes(r["state"])
    unknown = sorted(fields.keys() - set(STATE_FIELDS))
    missing = sorted(set(STATE_FIELDS) - fields.keys() - _DEFAULTS.keys())
    if unknown or missing:
        raise InvalidInput(
            f"object {r['id']}: its stored state has fields {unknown} this version does not know and lacks "
            f"{missing} (written by another version of the service)"
        )
    return ObjectState(id=r["id"], voxels=codec.voxels_from_bytes(r["voxels"]), **fields)


def _legacy_state(oid: str, voxels: bytes | None, r: Rec) -> ObjectState:
    """An alive object's state from the columns a node written before ``Object.state`` has (a list of floats per
    vector, ``dense`` bytes); what ``object_state`` read for every node until then."""
    return ObjectState(
        id=oid,
        first_frame=int(r["first_frame"]),
        last_frame=int(r["last_frame"]),
        n_obs=int(r["n_obs"]),
        weight=float(r["weight"]),
        centroid=np.asarray(r["centroid"], dtype=np.float32),
        bbox_min=np.asarray(r["bbox_min"], dtype=np.float32),
        bbox_max=np.asarray(r["bbox_max"], dtype=np.float32),
        descriptor=np.asarray(r["descriptor"], dtype=np.float32),
        dense=codec.f32_from_bytes(r["dense"]),
        semantic=np.asarray(r["embedding"], dtype=np.float32),
        voxels=codec.voxels_from_bytes(voxels),
        retired_frame=None,
        observed=_runs(r.get("observed_runs")),
    )


def _flat_runs(runs: tuple[tuple[int, int], ...] | None) -> list[int] | None:
    """An object's observation runs (``ObjectState.observed``) as stored: ``[first, last, first, last, ...]``;
    None (a map that keeps none) writes no property."""
    return None if runs is None else [int(v) for r in runs for v in r]


def _runs(values: Sequence[int] | None) -> tuple[tuple[int, int], ...] | None:
    """The stored ``observed_runs`` as runs; absent (a map that keeps none, or one stored before) is None."""
    if values is None:
        return None
    return tuple((int(values[i]), int(values[i + 1])) for i in range(0, len(values) - 1, 2))


def predicate_list(v: Sequence[Any]) -> Predicate:
    """A predicate from ``[subject, predicate, object, score, source]`` (``store/load_objects``)."""
    return Predicate(v[0], v[1], v[2], float(v[3]), v[4])


def predicate(r: Rec) -> Predicate:
    return Predicate(r["subject"], r["predicate"], r["object"], float(r["score"]), r["source"])


def object_summary(r: Rec) -> ObjectSummary:
    """The listing view of an object (``api/objects_*``); ``distance`` only from a query around a point."""
    return ObjectSummary(
        id=r["id"],
        first_frame=r["first_frame"],
        last_frame=r["last_frame"],
        retired_frame=r.get("retired_frame"),
        retired_reason=r.get("retired_reason"),
        n_obs=r["n_obs"],
        centroid=_floats(r["centroid"]),
        bbox_min=_floats(r["bbox_min"]),
        bbox_max=_floats(r["bbox_max"]),
        n_voxels=int(r["n_voxels"]),
        distance=r.get("distance"),
        about=description(r["id"], r.get("about")),
    )


def description(object_id: str, about: Rec | None) -> ObjectDescription | None:
    """An object's description from its stored properties (``description_props``); None before the first."""
    if about is None or about.get("kind") is None:
        return None
    size = about.get("size") or (0.0, 0.0, 0.0)
    return ObjectDescription(
        object_id=object_id,
        labels=tuple(about.get("labels") or ()),
        label_scores=tuple(float(x) for x in about.get("label_scores") or ()),
        vocabulary=about.get("vocabulary") or "",
        kind=about["kind"],
        size=(float(size[0]), float(size[1]), float(size[2])),
        bottom=float(about.get("bottom") or 0.0),
        top=float(about.get("top") or 0.0),
    )


def _floats(v: Sequence[float]) -> tuple[float, ...]:
    return tuple(float(x) for x in v)


def snapshot_now(r: Rec) -> ObjectSnapshot:
    """An alive object's stored state as a snapshot (``store/objects_current``)."""
    return ObjectSnapshot(
        id=r["id"],
        first_frame=r["first_frame"],
        last_frame=r["last_frame"],
        n_obs=r["n_obs"],
        centroid=np.asarray(r["centroid"], dtype=np.float32),
        bbox_min=np.asarray(r["bbox_min"], dtype=np.float32),
        bbox_max=np.asarray(r["bbox_max"], dtype=np.float32),
        voxels=sorted_cells(codec.voxels_from_bytes(r["voxels"])),
        embedding=np.asarray(r["embedding"], dtype=np.float32),
        absorbed=tuple(sorted(r["absorbed"], key=ObjectId.sort_key)),
    )


def snapshot_state(r: Rec) -> ObjectSnapshot:
    """An object's state as of a frame from its version (``store/object_states_as_of``), without its cells."""
    emb = r["embedding"]
    return ObjectSnapshot(
        id=r["id"],
        first_frame=int(r["first_frame"]),
        last_frame=int(r["last_frame"]),
        n_obs=int(r["n_obs"]),
        centroid=np.asarray(r["centroid"], dtype=np.float32),
        bbox_min=np.asarray(r["bbox_min"], dtype=np.float32),
        bbox_max=np.asarray(r["bbox_max"], dtype=np.float32),
        voxels=np.zeros((0, 3), dtype=np.int32),
        embedding=np.asarray(emb, dtype=np.float32)
        if emb is not None
        else codec.f32_from_bytes(r["embedding_bytes"]),
        absorbed=tuple(sorted(r["absorbed"], key=ObjectId.sort_key)),
        n_voxels=int(r["n_voxels"]),
    )


def snapshot_as_of(r: Rec) -> ObjectSnapshot | None:
    """An object as of a frame, aggregated from its segments (``store/objects_as_of``); None without any.

    centroid = point-weighted mean of segment centroids, box = union of segment boxes, voxels = union of
    segment voxels, embedding = view-score-weighted mean of segment embeddings (float16 history), normalised.
    """
    segs: Sequence[Any] = r["segments"]
    if not segs:
        return None
    frames = np.array([s[0] for s in segs], dtype=np.int64)
    n_points = np.array([s[1] for s in segs], dtype=np.float64)
    views = np.array([s[2] for s in segs], dtype=np.float64)
    cents = np.array([[s[3], s[4], s[5]] for s in segs], dtype=np.float64)
    wsum = n_points.sum()
    centroid = (cents * n_points[:, None]).sum(0) / wsum if wsum > 0 else cents.mean(0)
    bmin = np.min(np.array([s[6] for s in segs], dtype=np.float64), axis=0)
    bmax = np.max(np.array([s[7] for s in segs], dtype=np.float64), axis=0)
    sem = np.stack([codec.f16_from_bytes(s[8]).astype(np.float64) for s in segs])
    emb = (sem * views[:, None]).sum(0) if views.sum() > 0 else sem.mean(0)
    norm = np.linalg.norm(emb)
    if norm > 0:
        emb = emb / norm
    voxels = sorted_cells(np.concatenate([codec.voxels_from_bytes(s[9]) for s in segs]))
    return ObjectSnapshot(
        id=r["id"],
        first_frame=int(r["first_frame"]),
        last_frame=int(frames.max()),
        n_obs=len(segs),
        centroid=centroid.astype(np.float32),
        bbox_min=bmin.astype(np.float32),
        bbox_max=bmax.astype(np.float32),
        voxels=voxels,
        embedding=emb.astype(np.float32),
        absorbed=tuple(sorted(r["absorbed"], key=ObjectId.sort_key)),
    )


def sorted_cells(cells: Int[np.ndarray, "M 3"]) -> Int[np.ndarray, "M 3"]:
    """Unique cells in lexicographic order (int32)."""
    if len(cells) == 0:
        return cells
    return np.unique(cells, axis=0).astype(np.int32)
