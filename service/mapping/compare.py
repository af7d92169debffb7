"""Exact comparison of mapping records (they hold arrays, so dataclass equality is off): states and deltas.

Used by the tests (determinism, resume) and by the worker's check that a re-run agrees with what is stored.
Each function returns the list of differences found, empty when equal.
"""

from __future__ import annotations

import numpy as np

from service.records import FrameDelta, MapState, ObjectState, Predicate, SegmentRecord

_OBJECT_ARRAYS = ("centroid", "bbox_min", "bbox_max", "descriptor", "dense", "semantic")


def _arr_eq(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and bool(np.array_equal(a, b))


def _voxels_eq(a: np.ndarray, b: np.ndarray) -> bool:
    # Voxel sets: the order of the rows carries no meaning.
    a = np.asarray(a).reshape(-1, 3)
    b = np.asarray(b).reshape(-1, 3)
    if a.shape != b.shape:
        return False
    return bool(np.array_equal(np.unique(a, axis=0), np.unique(b, axis=0)))


def object_diffs(a: ObjectState, b: ObjectState) -> list[str]:
    """Differences between two object states."""
    out = []
    for name in ("id", "first_frame", "last_frame", "n_obs", "retired_frame", "retired_reason", "observed"):
        if getattr(a, name) != getattr(b, name):
            out.append(f"{a.id}.{name}: {getattr(a, name)!r} != {getattr(b, name)!r}")
    if abs(float(a.weight) - float(b.weight)) > 1e-9 * max(1.0, abs(float(a.weight))):
        out.append(f"{a.id}.weight: {a.weight!r} != {b.weight!r}")
    for name in _OBJECT_ARRAYS:
        if not _arr_eq(
            np.asarray(getattr(a, name), dtype=np.float32), np.asarray(getattr(b, name), dtype=np.float32)
        ):
            out.append(f"{a.id}.{name} differs")
    if not _voxels_eq(a.voxels, b.voxels):
        out.append(f"{a.id}.voxels differ ({len(a.voxels)} vs {len(b.voxels)} cells)")
    return out


def _pred_key(p: Predicate) -> tuple[str, str, str]:
    return (p.subject, p.predicate, p.object)


def predicate_diffs(a: tuple[Predicate, ...], b: tuple[Predicate, ...]) -> list[str]:
    """Differences between two predicate sets (order-free)."""
    da = {_pred_key(p): p for p in a}
    db = {_pred_key(p): p for p in b}
    out = [f"predicate {k} only on the left" for k in sorted(set(da) - set(db))]
    out += [f"predicate {k} only on the right" for k in sorted(set(db) - set(da))]
    for k in sorted(set(da) & set(db)):
        if abs(da[k].score - db[k].score) > 1e-9 or da[k].source != db[k].source:
            out.append(f"predicate {k}: {da[k].score}/{da[k].source} != {db[k].score}/{db[k].source}")
    return out


def state_diffs(a: MapState, b: MapState) -> list[str]:
    """Differences between two map states (object order does not matter)."""
    out = []
    if a.spec.map_id != b.spec.map_id:
        out.append(f"map_id {a.spec.map_id} != {b.spec.map_id}")
    if a.last_frame != b.last_frame:
        out.append(f"last_frame {a.last_frame} != {b.last_frame}")
    if a.next_object_seq != b.next_object_seq:
        out.append(f"next_object_seq {a.next_object_seq} != {b.next_object_seq}")
    if a.up != b.up:
        out.append(f"up {a.up} != {b.up}")
    oa = {o.id: o for o in a.objects}
    ob = {o.id: o for o in b.objects}
    out += [f"object {k} only on the left" for k in sorted(set(oa) - set(ob))]
    out += [f"object {k} only on the right" for k in sorted(set(ob) - set(oa))]
    for k in sorted(set(oa) & set(ob)):
        out += object_diffs(oa[k], ob[k])
    return out + predicate_diffs(a.predicates, b.predicates)


def _segment_diffs(a: SegmentRecord, b: SegmentRecord) -> list[str]:
    out = []
    for name in ("id", "object_id", "n_points", "view_score", "pixel_box"):
        if getattr(a, name) != getattr(b, name):
            out.append(f"{a.id}.{name}: {getattr(a, name)!r} != {getattr(b, name)!r}")
    for name in ("centroid", "bbox_min", "bbox_max", "descriptor", "dense", "semantic", "voxels"):
        if not _arr_eq(getattr(a, name), getattr(b, name)):
            out.append(f"{a.id}.{name} differs")
    return out


def delta_diffs(a: FrameDelta, b: FrameDelta) -> list[str]:
    """Differences between two frame deltas (timings ignored)."""
    out = []
    if a.frame.frame_idx != b.frame.frame_idx:
        return [f"frame {a.frame.frame_idx} != {b.frame.frame_idx}"]
    if len(a.segments) != len(b.segments):
        out.append(f"{len(a.segments)} != {len(b.segments)} segments")
    else:
        for sa, sb in zip(a.segments, b.segments, strict=True):
            out += _segment_diffs(sa, sb)
    if a.created != b.created:
        out.append(f"created {a.created} != {b.created}")
    if a.merges != b.merges:
        out.append(f"merges {a.merges} != {b.merges}")
    if [o.id for o in a.objects] != [o.id for o in b.objects]:
        out.append("objects differ in ids")
    else:
        for x, y in zip(a.objects, b.objects, strict=True):
            out += object_diffs(x, y)
    out += predicate_diffs(a.predicates, b.predicates)
    if tuple(sorted(a.predicates_removed)) != tuple(sorted(b.predicates_removed)):
        out.append("predicates_removed differ")
    if a.up != b.up:
        out.append(f"up {a.up} != {b.up}")
    return out
