"""3D instance matching by voxel IoU."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

THRESHOLDS: tuple[float, ...] = (0.25, 0.5)


def voxelize(points: Float[np.ndarray, "N 3"], voxel_size: float) -> Int[np.ndarray, "M 3"]:
    """Unique occupied cells ``floor(p / voxel_size)`` (int32), as the mapper voxelizes.

    Shapes:
        points: (N, 3) -> (M, 3)
    """
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    cells = np.floor(np.asarray(points, dtype=np.float64) / voxel_size).astype(np.int64)
    return np.unique(cells, axis=0).astype(np.int32) if len(cells) else np.zeros((0, 3), np.int32)


def _keys(cells: np.ndarray) -> np.ndarray:
    """One int64 per cell (21 bits per axis, offset so that negative cells work)."""
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 3) + (1 << 20)
    return np.unique((c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2])


def _cells(keys: np.ndarray) -> np.ndarray:
    """The cells of ``_keys`` values, (M, 3) int64."""
    mask = np.int64((1 << 21) - 1)
    return np.stack([(keys >> 42) & mask, (keys >> 21) & mask, keys & mask], axis=1) - np.int64(1 << 20)


def intersection_matrix(
    pred: Sequence[np.ndarray], gt: Sequence[np.ndarray]
) -> tuple[Int[np.ndarray, "P G"], Int[np.ndarray, "P"], Int[np.ndarray, "G"]]:  # noqa: F821 (jaxtyping dimension names)
    """Shared cells of every (prediction, ground truth) pair, and the cell count of each.

    Shapes:
        pred: P arrays (Mi, 3); gt: G arrays (Mj, 3) -> (P, G), (P,), (G,)
    """
    pk = [_keys(v) for v in pred]
    gk = [_keys(v) for v in gt]
    inter = np.zeros((len(pk), len(gk)), dtype=np.int64)
    if gk and pk:
        all_g = np.concatenate(gk)
        owner = np.concatenate([np.full(len(k), j) for j, k in enumerate(gk)])
        order = np.argsort(all_g, kind="stable")
        all_g, owner = all_g[order], owner[order]
        for i, k in enumerate(pk):
            # Ground-truth cells can belong to two objects where they touch, so count every owner.
            lo, hi = np.searchsorted(all_g, k, "left"), np.searchsorted(all_g, k, "right")
            hit = np.concatenate(
                [owner[a:b] for a, b in zip(lo, hi, strict=True) if b > a] or [np.zeros(0, int)]
            )
            inter[i] = np.bincount(hit, minlength=len(gk))
    return inter, np.array([len(k) for k in pk], np.int64), np.array([len(k) for k in gk], np.int64)


def voxel_iou_matrix(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray]) -> Float[np.ndarray, "P G"]:
    """IoU of the occupied cells of every (prediction, ground truth) pair.

    Shapes:
        pred: P arrays (Mi, 3); gt: G arrays (Mj, 3) -> (P, G)
    """
    inter, n_p, n_g = intersection_matrix(pred, gt)
    union = n_p[:, None] + n_g[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


@dataclass(frozen=True)
class InstanceMetrics:
    """Instance segmentation scores; ``precision[k]`` belongs to ``thresholds[k]``."""

    thresholds: tuple[float, ...]
    precision: tuple[float, ...]
    recall: tuple[float, ...]
    f1: tuple[float, ...]
    true_positives: tuple[int, ...]
    n_pred: int
    n_gt: int
    over_segmented: int
    """Ground-truth objects of which two or more predictions each lie mostly (>= ``cover``) inside."""
    under_segmented: int
    """Predictions that each contain most (>= ``cover``) of two or more ground-truth objects."""
    mean_iou: float
    """Mean over ground-truth objects of the IoU of their best prediction."""

    def as_dict(self) -> dict[str, float | int]:
        out: dict[str, float | int] = {}
        for t, p, r, f, tp in zip(
            self.thresholds, self.precision, self.recall, self.f1, self.true_positives, strict=True
        ):
            out[f"precision@{t:g}"] = p
            out[f"recall@{t:g}"] = r
            out[f"f1@{t:g}"] = f
            out[f"tp@{t:g}"] = tp
        out.update(
            n_pred=self.n_pred,
            n_gt=self.n_gt,
            over_segmented=self.over_segmented,
            under_segmented=self.under_segmented,
            mean_iou=self.mean_iou,
        )
        return out


def match_instances(
    pred: Sequence[np.ndarray],
    gt: Sequence[np.ndarray],
    *,
    thresholds: Sequence[float] = THRESHOLDS,
    cover: float = 0.5,
) -> InstanceMetrics:
    """One-to-one matching of predicted and ground-truth instances by voxel IoU.

    The assignment maximises the total IoU (Hungarian); a matched pair counts as a true positive at a
    threshold when its IoU reaches it. Above 0.5 a match is unique anyway, below it the one-to-one
    assignment stops one prediction from counting for two objects.

    Args:
        pred: occupied cells of each predicted object.
        gt: occupied cells of each ground-truth object (same voxel size).
        thresholds: IoU thresholds.
        cover: fraction of a prediction inside one object (over-segmentation) or of an object inside one
            prediction (under-segmentation) that counts as "mostly".

    Shapes:
        pred: P arrays (Mi, 3) int; gt: G arrays (Mj, 3) int
    """
    inter, n_p, n_g = intersection_matrix(pred, gt)
    return match_counts(inter, n_p, n_g, thresholds=thresholds, cover=cover)


def match_counts(
    inter: Float[np.ndarray, "P G"],
    n_p: Float[np.ndarray, "P"],  # noqa: F821 (jaxtyping dimension name)
    n_g: Float[np.ndarray, "G"],  # noqa: F821
    *,
    thresholds: Sequence[float] = THRESHOLDS,
    cover: float = 0.5,
) -> InstanceMetrics:
    """``match_instances`` from the element counts: shared elements per pair and the size of each set.

    The elements are voxels (``match_instances``) or ground-truth surface points (``transfer_to_points``),
    counted or weighted by the surface area they stand for.
    """
    from scipy.optimize import linear_sum_assignment

    inter = np.asarray(inter, np.float64).reshape(len(n_p), len(n_g))
    n_p, n_g = np.asarray(n_p, np.float64), np.asarray(n_g, np.float64)
    union = n_p[:, None] + n_g[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1e-300), 0.0)
    P, G = iou.shape
    if P and G:
        rows, cols = linear_sum_assignment(-iou)
        matched = iou[rows, cols]
    else:
        matched = np.zeros(0)
    prec, rec, f1, tps = [], [], [], []
    for t in thresholds:
        tp = int((matched >= t).sum())
        p = tp / P if P else 0.0
        r = tp / G if G else 0.0
        prec.append(p)
        rec.append(r)
        f1.append(2 * p * r / (p + r) if p + r > 0 else 0.0)
        tps.append(tp)
    pred_inside = inter / np.maximum(n_p[:, None], 1e-300) >= cover  # prediction mostly inside gt
    gt_inside = inter / np.maximum(n_g[None, :], 1e-300) >= cover  # gt mostly inside prediction
    return InstanceMetrics(
        thresholds=tuple(float(t) for t in thresholds),
        precision=tuple(prec),
        recall=tuple(rec),
        f1=tuple(f1),
        true_positives=tuple(tps),
        n_pred=P,
        n_gt=G,
        over_segmented=int((pred_inside.sum(axis=0) >= 2).sum()) if P else 0,
        under_segmented=int((gt_inside.sum(axis=1) >= 2).sum()) if G else 0,
        mean_iou=float(iou.max(axis=0).mean()) if P and G else 0.0,
    )


def transfer_to_points(
    obj_cells: Sequence[np.ndarray],
    points: Float[np.ndarray, "N 3"],
    voxel_size: float,
    max_dist: float,
) -> list[Int[np.ndarray, "K"]]:  # noqa: F821 (jaxtyping dimension name)
    """The ground-truth points each map object claims: ScanNet's protocol of scoring on the reference surface.

    Every point takes the object(s) owning the map voxel whose centre is nearest to it, if that centre is
    within ``max_dist``; a voxel shared by two objects gives the point to both. Depth noise that thickens a
    surface over several voxel layers then costs nothing, while a segment that bleeds into its support claims
    the support's points and loses IoU, as it should.

    Shapes:
        obj_cells: P arrays (Mi, 3) int; points: (N, 3) -> P sorted arrays of point indices
    """
    from scipy.spatial import cKDTree

    P = len(obj_cells)
    if not P or not len(points):
        return [np.zeros(0, np.int64) for _ in range(P)]
    keys = [_keys(c) for c in obj_cells]
    all_k = np.concatenate(keys)
    owner = np.concatenate([np.full(len(k), i, np.int64) for i, k in enumerate(keys)])
    order = np.argsort(all_k, kind="stable")
    all_k, owner = all_k[order], owner[order]
    cells, start = np.unique(all_k, return_index=True)
    if not len(cells):
        return [np.zeros(0, np.int64) for _ in range(P)]
    stop = np.append(start[1:], len(all_k))
    dist, near = cKDTree((_cells(cells) + 0.5) * voxel_size).query(np.asarray(points, np.float64), k=1)
    hit = np.flatnonzero(dist <= max_dist)
    cell = near[hit]
    # Expand each hit point over the owners of its cell (CSR over the sorted owner list).
    counts = (stop - start)[cell]
    pt = np.repeat(hit, counts)
    first = np.repeat(start[cell] - np.cumsum(counts) + counts, counts) + np.arange(int(counts.sum()))
    own = owner[first]
    order = np.lexsort((pt, own))
    pt, own = pt[order], own[order]
    bounds = np.searchsorted(own, np.arange(P + 1))
    return [pt[bounds[i] : bounds[i + 1]] for i in range(P)]


def area_per_point(points: Float[np.ndarray, "N 3"]) -> float:
    """Surface area one sample of a uniformly sampled surface stands for: ``pi * mean(d^2)``.

    ``d`` is each sample's distance to its nearest other sample; for a Poisson sampling of density ``rho``
    ``E[d^2] = 1 / (pi * rho)``. Objects sampled at different densities (floor and walls hit the cap on
    samples) then weigh by their area, not by their sample count.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) < 2:
        return 0.0
    d, _ = cKDTree(pts).query(pts, k=2)
    return float(np.pi * np.mean(np.square(d[:, 1])))
