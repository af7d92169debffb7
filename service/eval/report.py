"""``evaluate_map``: instances, semantics and predicates of a map against a generated scene's ground truth."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from jaxtyping import Float, Int

from service.eval.instances import InstanceMetrics, intersection_matrix, match_instances, voxelize
from service.eval.predicates import PredicateMetrics, predicate_recall
from service.eval.semantic import SemanticMetrics, semantic_scores
from service.sources.sim import SceneGroundTruth

LabelFn = Callable[[Float[np.ndarray, "N E"], Sequence[str]], Int[np.ndarray, "N"]]  # noqa: F821
"""(object embeddings, class names) -> index of the chosen class per object."""


class _MapObject(Protocol):
    @property
    def id(self) -> str: ...
    @property
    def voxels(self) -> np.ndarray: ...
    @property
    def semantic(self) -> np.ndarray: ...


class _MapPredicate(Protocol):
    @property
    def subject(self) -> str: ...
    @property
    def predicate(self) -> str: ...
    @property
    def object(self) -> str: ...
    @property
    def score(self) -> float: ...


@dataclass(frozen=True)
class EvalReport:
    """All scores of one map; ``as_dict`` groups them as ``ssg eval --json`` prints them."""

    instances: InstanceMetrics
    semantic: SemanticMetrics | None
    predicates: PredicateMetrics
    object_to_gt: tuple[tuple[str, int], ...]
    """Map object id -> ground-truth id it lies mostly inside (the correspondence predicates are scored with)."""
    ignored_objects: int
    """Map objects lying mostly on background (floor, walls), left out of the instance scores."""
    unseen_gt: int
    """Ground-truth objects left out because the sequence shows them in too few frames."""
    voxel_size: float

    def as_dict(self) -> dict[str, object]:
        inst = self.instances.as_dict()
        inst["ignored_background_objects"] = self.ignored_objects
        inst["unseen_gt_objects"] = self.unseen_gt
        return {
            "instances": inst,
            "semantic": self.semantic.as_dict() if self.semantic is not None else None,
            "predicates": self.predicates.as_dict(),
            "voxel_size": self.voxel_size,
        }


def cosine_label_fn(text_embeddings: Float[np.ndarray, "C E"]) -> LabelFn:
    """A label function choosing the class whose (normalised) text embedding is nearest by cosine."""
    T = np.asarray(text_embeddings, np.float64)
    T = T / np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-12)

    def label(emb: np.ndarray, class_names: Sequence[str]) -> np.ndarray:
        if len(class_names) != len(T):
            raise ValueError(f"{len(class_names)} class names but {len(T)} text embeddings")
        E = np.asarray(emb, np.float64)
        E = E / np.maximum(np.linalg.norm(E, axis=1, keepdims=True), 1e-12)
        return np.argmax(E @ T.T, axis=1)

    return label


def evaluate_map(
    objects: Sequence[_MapObject],
    predicates: Sequence[_MapPredicate],
    gt: SceneGroundTruth,
    voxel_size: float,
    label_fn: LabelFn | None = None,
    *,
    cover: float = 0.5,
    min_visible_frames: int = 1,
) -> EvalReport:
    """Score a map's objects and predicates against ground truth.

    Ground-truth objects are voxelized from their surface points at the map's voxel size; background
    objects (floor, walls) are excluded from instance matching, and map objects lying mostly
    (>= ``cover`` of their cells) on background are left out of it too. Each remaining map object is
    assigned to the ground-truth object it lies mostly inside; predicates are scored through that
    assignment. With ``label_fn``, each object's embedding is labelled among the ground-truth class names
    (background included) and mAcc / F-mIoU are computed on the ground-truth points.

    Args:
        objects: map objects (``ObjectState``-like: ``id``, ``voxels`` int cells, ``semantic``).
        predicates: map predicates (``Predicate``-like: ``subject``, ``predicate``, ``object``, ``score``).
        gt: the scene's ground truth.
        voxel_size: the map's voxel size in metres.
        label_fn: optional labelling of embeddings for the semantic scores.
        cover: fraction that counts as "mostly".
        min_visible_frames: ground-truth objects shown in fewer frames of the sequence are left out of
            every score (with their relations and points): a map cannot hold what was never seen.
    """
    gt_cells = [voxelize(o.points, voxel_size) for o in gt.objects]
    unseen = {o.id for o in gt.objects if 0 <= o.frames_visible < min_visible_frames}
    fg_idx = [k for k, o in enumerate(gt.objects) if not o.background and o.id not in unseen]
    obj_cells = [np.asarray(o.voxels, np.int64).reshape(-1, 3) for o in objects]
    inter, n_p, _ = intersection_matrix(obj_cells, gt_cells)
    share = inter / np.maximum(n_p[:, None], 1)
    bg_cols = [k for k, o in enumerate(gt.objects) if o.background]
    on_bg = (
        share[:, bg_cols].sum(axis=1) >= cover if bg_cols and len(objects) else np.zeros(len(objects), bool)
    )
    kept = [i for i in range(len(objects)) if not on_bg[i]]
    inst = match_instances([obj_cells[i] for i in kept], [gt_cells[k] for k in fg_idx], cover=cover)
    # Each map object goes to a ground-truth object it lies mostly inside; where several qualify (small
    # objects share cells with what they stand on), the one it overlaps best by IoU.
    union = n_p[:, None] + np.array([len(c) for c in gt_cells])[None, :] - inter
    iou = inter / np.maximum(union, 1)
    mapping: dict[str, int] = {}
    for i, o in enumerate(objects):
        ok = np.flatnonzero(share[i] >= cover) if share.shape[1] else np.zeros(0, int)
        if len(ok):
            mapping[str(o.id)] = gt.objects[int(ok[np.argmax(iou[i, ok])])].id
    gt_triplets = [
        (r.subject_id, r.predicate, r.object_id)
        for r in gt.relations
        if r.subject_id not in unseen and r.object_id not in unseen
    ]
    pred_triplets = [
        (mapping[p.subject], p.predicate, mapping[p.object], float(p.score))
        for p in predicates
        if p.subject in mapping and p.object in mapping and mapping[p.subject] != mapping[p.object]
    ]
    pr = predicate_recall(gt_triplets, pred_triplets)
    sem = None
    if label_fn is not None:
        class_names = sorted({o.class_name for o in gt.objects})
        cidx = {c: i for i, c in enumerate(class_names)}
        scored = [o for o in gt.objects if o.id not in unseen]
        gp = np.concatenate([o.points for o in scored]) if scored else np.zeros((0, 3))
        gl = (
            np.concatenate([np.full(len(o.points), cidx[o.class_name]) for o in scored])
            if scored
            else np.zeros(0, int)
        )
        if objects:
            labels = np.asarray(
                label_fn(np.stack([np.asarray(o.semantic, np.float32) for o in objects]), class_names)
            )
            pp = np.concatenate([(c + 0.5) * voxel_size for c in obj_cells])
            pl = np.concatenate([np.full(len(c), labels[i]) for i, c in enumerate(obj_cells)])
        else:
            pp, pl = np.zeros((0, 3)), np.zeros(0, int)
        sem = semantic_scores(gp, gl, pp, pl, class_names, background=gt.background_classes)
    return EvalReport(
        instances=inst,
        semantic=sem,
        predicates=pr,
        object_to_gt=tuple(sorted(mapping.items())),
        ignored_objects=int(on_bg.sum()),
        unseen_gt=len(unseen),
        voxel_size=float(voxel_size),
    )
