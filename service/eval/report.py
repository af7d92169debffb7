"""``evaluate_map``: instances, semantics and predicates of a map against a generated scene's ground truth.

Background rule (instances). Floor and walls (the ground truth's ``background`` objects) are not instances:
as in ScanNet's and ConceptGraphs' protocols they are left out of instance scoring, and so is every map
object that is background. Whether a map object is background is decided *geometrically*, not by shared
cells with the ground-truth samples (floor and walls are sampled far too sparsely for the eval grid: a
map floor shares only ~10% of its cells with them). A map voxel (its centre) is a background voxel when it
lies within ``bg_margin`` of a background object's box (floor and walls are boxes; their ``bbox_min`` /
``bbox_max`` are exact) *and* no foreground ground-truth surface sample is nearer to it than that box,
so the bottom layer of a book lying on the floor stays the book's. A map object is background when at
least ``cover`` of its voxels are background voxels. ``bg_margin`` defaults to
``max(0.03 m, 1.5 * voxel_size)``: depth noise, pose jitter and voxel quantisation keep a map floor within
it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from jaxtyping import Bool, Float, Int

from service.eval.instances import (
    InstanceMetrics,
    area_per_point,
    match_counts,
    match_instances,
    transfer_to_points,
    voxelize,
)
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
    """On the ground-truth surface points (ScanNet's protocol, ``transfer_to_points``): the headline scores."""
    voxel_instances: InstanceMetrics
    """The same matching by IoU of occupied voxels: strict, since sensor noise that thickens a surface over
    several voxel layers lowers it even for a perfect segmentation."""
    semantic: SemanticMetrics | None
    predicates: PredicateMetrics
    object_to_gt: tuple[tuple[str, int], ...]
    """Map object id -> ground-truth id it is matched to one to one (``predicate_matching``: the instance
    metric's assignment over all objects, floor and walls included); predicates are scored through it."""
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
            "voxel_instances": self.voxel_instances.as_dict(),
            "semantic": self.semantic.as_dict() if self.semantic is not None else None,
            "predicates": self.predicates.as_dict(),
            "per_predicate": self.predicates.per_predicate_dict(),
            "predicate_confusion": self.predicates.confusion_dict(),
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


def background_objects(
    obj_cells: Sequence[np.ndarray],
    gt: SceneGroundTruth,
    voxel_size: float,
    *,
    margin: float,
    cover: float = 0.5,
) -> Bool[np.ndarray, "P"]:  # noqa: F821 (jaxtyping dimension name)
    """Which map objects are background (floor, walls) by the module docstring's geometric rule.

    Shapes:
        obj_cells: P arrays (Mi, 3) int cells -> (P,) bool
    """
    from scipy.spatial import cKDTree

    bg = [o for o in gt.objects if o.background]
    out = np.zeros(len(obj_cells), bool)
    if not bg or not len(obj_cells):
        return out
    lo = np.stack([np.asarray(o.bbox_min, np.float64) for o in bg])
    hi = np.stack([np.asarray(o.bbox_max, np.float64) for o in bg])
    fg = [o.points for o in gt.objects if not o.background and len(o.points)]
    tree = cKDTree(np.concatenate(fg).astype(np.float64)) if fg else None
    for i, cells in enumerate(obj_cells):
        if not len(cells):
            continue
        c = (np.asarray(cells, np.float64) + 0.5) * voxel_size
        # Distance from each centre to each box (0 inside), then to the nearest box.
        gap = np.maximum(np.maximum(lo[None] - c[:, None], c[:, None] - hi[None]), 0.0)
        d_bg = np.linalg.norm(gap, axis=2).min(axis=1)
        near = d_bg <= margin
        if tree is not None and near.any():
            d_fg, _ = tree.query(c[near], distance_upper_bound=margin)
            near[np.flatnonzero(near)[d_fg < d_bg[near]]] = False
        out[i] = near.mean() >= cover
    return out


PREDICATE_MATCH_IOU = 0.25
"""The instance metric's lower threshold: a map object matched to a ground-truth object at this surface IoU
stands for it in the predicate scores (a table seen from one side is still the table the mug stands on)."""


def predicate_matching(
    claimed: Sequence[np.ndarray],
    pt_owner: np.ndarray,
    pt_w: np.ndarray,
    sizes: Sequence[int],
    w_obj: np.ndarray,
    gt: SceneGroundTruth,
    unseen: set[int],
    min_iou: float,
) -> dict[int, int]:
    """Map object -> ground-truth id, one to one, for the predicate scores.

    The instance metric's matching (``match_counts``: area-weighted IoU of the ground-truth surface points
    each map object claims, Hungarian assignment maximising the total IoU), over *all* seen ground-truth
    objects, floor and walls included: structure takes part in relations. A pair counts from ``min_iou``;
    a map object without such a match (a fragment, a duplicate, a merge of two objects that lost the
    assignment) has no ground-truth id, and its predicates are wrong predictions.

    Returns:
        row of ``claimed`` (the map object's index) -> ground-truth id.
    """
    from scipy.optimize import linear_sum_assignment

    cols = [k for k, o in enumerate(gt.objects) if o.id not in unseen]
    col = np.full(len(gt.objects), -1)
    col[cols] = np.arange(len(cols))
    inter = np.zeros((len(claimed), len(cols)), np.float64)
    for r, idx in enumerate(claimed):
        c = col[pt_owner[idx]]
        ok = c >= 0
        inter[r] = np.bincount(c[ok], weights=pt_w[idx][ok], minlength=len(cols))
    n_p = np.array([pt_w[c].sum() for c in claimed], np.float64)
    n_g = np.array([sizes[k] * w_obj[k] for k in cols], np.float64)
    union = n_p[:, None] + n_g[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1e-300), 0.0)
    out: dict[int, int] = {}
    if iou.size:
        rows, cs = linear_sum_assignment(-iou)
        for r, c in zip(rows.tolist(), cs.tolist(), strict=True):
            if iou[r, c] >= min_iou:
                out[r] = gt.objects[cols[c]].id
    return out


def _gt_id(mapping: dict[str, int], oid: str) -> object:
    return mapping.get(oid, f"unmatched:{oid}")


def evaluate_map(
    objects: Sequence[_MapObject],
    predicates: Sequence[_MapPredicate],
    gt: SceneGroundTruth,
    voxel_size: float,
    label_fn: LabelFn | None = None,
    *,
    cover: float = 0.5,
    min_visible_frames: int = 1,
    bg_margin: float | None = None,
    point_tol: float | None = None,
    predicate_match_iou: float = PREDICATE_MATCH_IOU,
) -> EvalReport:
    """Score a map's objects and predicates against ground truth.

    Instances are matched twice: on the ground-truth surface points each map object claims (the headline
    ``instances``, ScanNet's protocol: ``transfer_to_points``) and by IoU of occupied voxels
    (``voxel_instances``), ground-truth objects voxelized from their surface points at the map's voxel size.
    Background objects (floor, walls) are excluded from instance matching, and map objects that are background by
    the geometric rule of the module docstring (``background_objects``) are left out of it too. Predicates are
    scored through a second one-to-one matching of the same kind over all objects, floor and walls included
    (``predicate_matching``); predicates of unmatched map objects count as wrong predictions. With ``label_fn``, each object's embedding is labelled among the ground-truth class names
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
        bg_margin: distance (metres) from a background box within which a map voxel can be background
            (module docstring); default ``max(0.03, 1.5 * voxel_size)``.
        point_tol: a ground-truth point is claimed by the map voxel whose centre is nearest within this
            distance (metres; ``transfer_to_points``); default one voxel: a voxel centre lies within
            0.87 voxel of the surface it samples, and a looser tolerance lets an object claim the surface of
            a neighbour the map lacks (the table under a mug).
        predicate_match_iou: surface IoU from which a one-to-one matched (map object, ground-truth object)
            pair carries predicates (``predicate_matching``).
    """
    # Instances are scored on the surface some frame shows (all of it when visibility was not recorded).
    unseen = {o.id for o in gt.objects if 0 <= o.frames_visible < min_visible_frames}
    gt_pts = [o.seen_points if o.id not in unseen else o.points[:0] for o in gt.objects]
    gt_cells = [voxelize(p, voxel_size) for p in gt_pts]
    fg_idx = [k for k, o in enumerate(gt.objects) if not o.background and o.id not in unseen]
    obj_cells = [np.asarray(o.voxels, np.int64).reshape(-1, 3) for o in objects]
    margin = max(0.03, 1.5 * voxel_size) if bg_margin is None else float(bg_margin)
    on_bg = background_objects(obj_cells, gt, voxel_size, margin=margin, cover=cover)
    kept = [i for i in range(len(objects)) if not on_bg[i]]
    voxel_inst = match_instances([obj_cells[i] for i in kept], [gt_cells[k] for k in fg_idx], cover=cover)
    # The headline protocol: IoU over the ground-truth surface points each object claims.
    sizes = [len(p) for p in gt_pts]
    pts = np.concatenate(gt_pts) if sum(sizes) else np.zeros((0, 3))
    pt_owner = np.repeat(np.arange(len(gt.objects)), sizes)
    tol = float(voxel_size) if point_tol is None else float(point_tol)
    # Every map object competes for the points (background ones too); only the kept ones are scored.
    every = transfer_to_points(obj_cells, pts, voxel_size, tol)
    # Each point weighs the area it stands for, so a segment bleeding into the sparsely sampled floor pays.
    w_obj = np.array([area_per_point(o.points) for o in gt.objects], np.float64)
    pt_w = np.repeat(w_obj, sizes)
    inst = _point_instances([every[i] for i in kept], fg_idx, pt_owner, pt_w, sizes, w_obj, cover)
    # Predicates: every map object (floor and walls too: a table stands on the floor) is matched one to one to
    # every seen ground-truth object, by the same area-weighted surface IoU and Hungarian assignment as the
    # instance metric (``match_counts``), a pair counting from ``predicate_match_iou``.
    rows = predicate_matching(every, pt_owner, pt_w, sizes, w_obj, gt, unseen, predicate_match_iou)
    mapping = {str(objects[r].id): g for r, g in rows.items()}
    pr = _predicate_scores(objects, predicates, gt, unseen, mapping)
    sem = None if label_fn is None else _semantic(objects, obj_cells, gt, unseen, voxel_size, label_fn)
    return EvalReport(
        instances=inst,
        voxel_instances=voxel_inst,
        semantic=sem,
        predicates=pr,
        object_to_gt=tuple(sorted(mapping.items())),
        ignored_objects=int(on_bg.sum()),
        unseen_gt=len(unseen),
        voxel_size=float(voxel_size),
    )


def _point_instances(
    claimed: list[np.ndarray],
    fg_idx: list[int],
    pt_owner: np.ndarray,
    pt_w: np.ndarray,
    sizes: list[int],
    w_obj: np.ndarray,
    cover: float,
) -> InstanceMetrics:
    """Instance matching on area-weighted ground-truth surface points: ``claimed[r]`` are the points map
    object r claims, ``fg_idx`` the ground-truth objects scored."""
    col = np.full(len(sizes), -1)
    col[fg_idx] = np.arange(len(fg_idx))
    p_inter = np.zeros((len(claimed), len(fg_idx)), np.float64)
    for r, idx in enumerate(claimed):
        c = col[pt_owner[idx]]
        ok = c >= 0
        p_inter[r] = np.bincount(c[ok], weights=pt_w[idx][ok], minlength=len(fg_idx))
    return match_counts(
        p_inter,
        np.array([pt_w[c].sum() for c in claimed], np.float64),
        np.array([sizes[k] * w_obj[k] for k in fg_idx], np.float64),
        cover=cover,
    )


def _predicate_scores(
    objects: Sequence[_MapObject],
    predicates: Sequence[_MapPredicate],
    gt: SceneGroundTruth,
    unseen: set[int],
    mapping: dict[str, int],
) -> PredicateMetrics:
    """Predicate recall of the map's predicates, their objects renamed to the matched ground-truth ids."""
    gt_triplets = [
        (r.subject_id, r.predicate, r.object_id)
        for r in gt.relations
        if r.subject_id not in unseen and r.object_id not in unseen
    ]
    # A predicate of an unmatched map object keeps its rank under an id no ground truth has: it takes a
    # place in the top k like any wrong prediction, instead of silently leaving the ranking.
    ids = {str(o.id) for o in objects}
    pred_triplets = [
        (_gt_id(mapping, p.subject), p.predicate, _gt_id(mapping, p.object), float(p.score))
        for p in predicates
        if p.subject in ids and p.object in ids and p.subject != p.object
    ]
    return predicate_recall(gt_triplets, pred_triplets)


def _semantic(
    objects: Sequence[_MapObject],
    obj_cells: list[np.ndarray],
    gt: SceneGroundTruth,
    unseen: set[int],
    voxel_size: float,
    label_fn: LabelFn,
) -> SemanticMetrics:
    """mAcc / F-mIoU of the objects' labels (``label_fn`` over the ground-truth class names) on the points."""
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
    return semantic_scores(gp, gl, pp, pl, class_names, background=gt.background_classes)
