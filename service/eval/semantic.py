"""Open-vocabulary semantic segmentation on points: mAcc and F-mIoU (ConceptGraphs' Replica protocol)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int


@dataclass(frozen=True)
class SemanticMetrics:
    """Scores over the classes present in the (non-background) ground truth."""

    macc: float
    """Mean over present classes of the fraction of their points labelled correctly."""
    fmiou: float
    """Frequency-weighted mean IoU: IoU per present class weighted by its share of the points."""
    miou: float
    """Unweighted mean IoU over present classes."""
    n_classes: int
    n_points: int
    per_class: tuple[tuple[str, float, float, int], ...]
    """(class, accuracy, IoU, ground-truth points) per present class."""

    def as_dict(self) -> dict[str, float | int]:
        return {
            "mAcc": self.macc,
            "F-mIoU": self.fmiou,
            "mIoU": self.miou,
            "n_classes": self.n_classes,
            "n_points": self.n_points,
        }


def semantic_scores(
    gt_points: Float[np.ndarray, "N 3"],
    gt_labels: Int[np.ndarray, "N"],  # noqa: F821 (jaxtyping dimension names)
    pred_points: Float[np.ndarray, "M 3"],
    pred_labels: Int[np.ndarray, "M"],  # noqa: F821 (jaxtyping dimension names)
    class_names: Sequence[str],
    background: Sequence[str] = ("wall", "floor", "ceiling"),
    max_distance: float | None = None,
) -> SemanticMetrics:
    """Score predicted point labels against ground-truth point labels.

    Each ground-truth point takes the label of its nearest predicted point (nearest-neighbour transfer);
    ground-truth points of background classes are left out; classes absent from the remaining ground
    truth are not scored. A ground-truth point farther than ``max_distance`` from every prediction (or
    with no prediction at all) counts as wrong.

    Args:
        gt_points: ground-truth points.
        gt_labels: index into ``class_names`` per ground-truth point.
        pred_points: points of the map (e.g. voxel centres of its objects).
        pred_labels: index into ``class_names`` per predicted point (-1: unlabelled).
        class_names: the label vocabulary, background classes included.
        background: class names excluded from scoring.
        max_distance: optional transfer radius in metres (``None``: the protocol's unbounded transfer).

    Shapes:
        gt_points: (N, 3), gt_labels: (N,), pred_points: (M, 3), pred_labels: (M,)
    """
    from scipy.spatial import cKDTree

    gt_labels = np.asarray(gt_labels, dtype=np.int64)
    bg = np.array([c in set(background) for c in class_names], dtype=bool)
    keep = ~bg[gt_labels]
    gp, gl = np.asarray(gt_points, np.float64)[keep], gt_labels[keep]
    if len(pred_points):
        d, j = cKDTree(np.asarray(pred_points, np.float64)).query(gp)
        transferred = np.asarray(pred_labels, np.int64)[j]
        if max_distance is not None:
            transferred[d > max_distance] = -1
    else:
        transferred = np.full(len(gl), -1, np.int64)
    present = np.unique(gl)
    accs, ious, rows = [], [], []
    weights = []
    for c in present:
        is_c, pred_c = gl == c, transferred == c
        tp = int((is_c & pred_c).sum())
        n = int(is_c.sum())
        union = int((is_c | pred_c).sum())
        acc, iou = tp / n, tp / union if union else 0.0
        accs.append(acc)
        ious.append(iou)
        weights.append(n)
        rows.append((class_names[int(c)], acc, iou, n))
    w = np.asarray(weights, np.float64)
    return SemanticMetrics(
        macc=float(np.mean(accs)) if accs else 0.0,
        fmiou=float((w * np.asarray(ious)).sum() / w.sum()) if accs else 0.0,
        miou=float(np.mean(ious)) if ious else 0.0,
        n_classes=len(present),
        n_points=len(gl),
        per_class=tuple(rows),
    )
