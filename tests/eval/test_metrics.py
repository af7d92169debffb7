"""Metric functions on hand-made cases with answers worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from service.eval import match_instances, predicate_recall, semantic_scores, voxel_iou_matrix, voxelize


def _block(x0: int, x1: int, y0: int = 0, y1: int = 3, z0: int = 0, z1: int = 3) -> np.ndarray:
    g = np.mgrid[x0:x1, y0:y1, z0:z1].reshape(3, -1).T
    return g.astype(np.int32)


A = _block(0, 3)  # 27 cells
B = _block(10, 13)  # 27 cells


def test_voxelize_floors_and_deduplicates() -> None:
    pts = np.array([[0.01, 0.01, 0.01], [0.04, 0.0, 0.0], [-0.01, 0.0, 0.0], [0.049, 0.02, 0.03]])
    cells = voxelize(pts, 0.05)
    assert cells.dtype == np.int32
    assert sorted(map(tuple, cells.tolist())) == [(-1, 0, 0), (0, 0, 0)]


def test_iou_matrix() -> None:
    iou = voxel_iou_matrix([A, B[:18]], [A, B])
    np.testing.assert_allclose(iou, [[1.0, 0.0], [0.0, 18 / 27]])


def test_precision_recall_f1_with_a_false_positive() -> None:
    far = _block(50, 52)
    m = match_instances([A, B[:18], far], [A, B])
    d = m.as_dict()
    assert d["tp@0.5"] == 2 and d["tp@0.25"] == 2
    assert d["precision@0.5"] == pytest.approx(2 / 3)
    assert d["recall@0.5"] == pytest.approx(1.0)
    assert d["f1@0.5"] == pytest.approx(0.8)
    assert d["over_segmented"] == 0 and d["under_segmented"] == 0
    assert d["mean_iou"] == pytest.approx((1 + 18 / 27) / 2)


def test_iou_between_thresholds_counts_only_at_025() -> None:
    m = match_instances([A, B[:9]], [A, B])  # one layer of B: IoU 1/3
    d = m.as_dict()
    assert (d["tp@0.25"], d["tp@0.5"]) == (2, 1)
    assert d["f1@0.25"] == pytest.approx(1.0)
    assert d["f1@0.5"] == pytest.approx(0.5)


def test_matching_is_one_to_one() -> None:
    # One prediction covering a third of each of two objects cannot be a match for both.
    both = np.concatenate([A[:9], B[:9]])
    m = match_instances([both], [A, B])
    assert m.true_positives == (1, 0)  # IoU with each: 9 / (18 + 27 - 9) = 0.25
    assert m.recall[0] == pytest.approx(0.5)


def test_over_and_under_segmentation() -> None:
    split = match_instances([A, B[:9], B[9:]], [A, B])
    assert (split.over_segmented, split.under_segmented) == (1, 0)
    merged = match_instances([np.concatenate([A, B])], [A, B])
    assert (merged.over_segmented, merged.under_segmented) == (0, 1)
    assert merged.true_positives == (1, 1)  # IoU 27/54 = 0.5 with one of them


def test_empty_inputs() -> None:
    m = match_instances([], [A])
    assert m.precision == (0.0, 0.0) and m.recall == (0.0, 0.0) and m.n_gt == 1
    assert match_instances([A], []).recall == (0.0, 0.0)


def test_semantic_macc_and_fmiou() -> None:
    names = ["chair", "table", "floor", "lamp"]
    gt_pts = np.array(
        [
            [0, 0, 0],
            [1, 0, 0],
            [2, 0, 0],
            [3, 0, 0],
            [10, 0, 0],
            [11, 0, 0],
            [20, 0, 0],
            [21, 0, 0],
            [22, 0, 0],
        ],
        float,
    )
    gt_lab = np.array([0, 0, 0, 0, 1, 1, 2, 2, 2])
    pred_pts = gt_pts + 0.1
    # chair: 3 of 4 right, one called table; table: both right; floor points called chair (not scored).
    pred_lab = np.array([0, 0, 0, 1, 1, 1, 0, 0, 3])
    m = semantic_scores(gt_pts, gt_lab, pred_pts, pred_lab, names, background=("floor", "wall"))
    assert m.n_classes == 2 and m.n_points == 6  # lamp is absent from the ground truth: not scored
    assert m.macc == pytest.approx((3 / 4 + 2 / 2) / 2)
    assert m.fmiou == pytest.approx((4 * 0.75 + 2 * (2 / 3)) / 6)
    assert m.miou == pytest.approx((0.75 + 2 / 3) / 2)
    assert [c for c, *_ in m.per_class] == ["chair", "table"]


def test_semantic_nearest_neighbour_transfer_and_radius() -> None:
    names = ["cup", "book"]
    gt_pts = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    gt_lab = np.array([0, 1, 1])
    # Two predicted points; the third ground-truth point takes the label of the nearest (book at x=1.2).
    pred_pts = np.array([[0.2, 0, 0], [1.2, 0, 0]])
    pred_lab = np.array([0, 1])
    m = semantic_scores(gt_pts, gt_lab, pred_pts, pred_lab, names, background=())
    assert m.macc == pytest.approx(1.0)
    bounded = semantic_scores(gt_pts, gt_lab, pred_pts, pred_lab, names, background=(), max_distance=1.0)
    assert bounded.macc == pytest.approx((1.0 + 0.5) / 2)
    empty = semantic_scores(gt_pts, gt_lab, np.zeros((0, 3)), np.zeros(0, int), names, background=())
    assert empty.macc == 0.0 and empty.fmiou == 0.0


GT = [(1, "STANDING_ON", 2), (3, "STANDING_ON", 2), (4, "TOUCHING", 5), (6, "INSIDE", 7)]
PRED = [
    (1, "STANDING_ON", 2, 0.9),
    (3, "LYING_ON", 2, 0.8),
    (3, "STANDING_ON", 2, 0.5),
    (5, "TOUCHING", 4, 0.7),  # symmetric: the direction does not matter
    (6, "CLOSE_BY", 7, 0.95),
    (1, "STANDING_ON", 2, 0.1),  # a duplicate keeps its best score
]


def test_triplet_recall_at_k() -> None:
    m = predicate_recall(GT, PRED, triplet_ks=(2, 5), predicate_ks=(1, 3))
    d = m.as_dict()
    # Ranking: CLOSE_BY(6,7) .95, SO(1,2) .9, LO(3,2) .8, T(4,5) .7, SO(3,2) .5
    assert d["R@2"] == pytest.approx(1 / 4)
    assert d["R@5"] == pytest.approx(3 / 4)
    assert d["mR@5"] == pytest.approx((2 / 2 + 1 / 1 + 0 / 1) / 3)
    assert m.n_pred == 5 and m.n_gt == 4


def test_predicate_recall_per_pair() -> None:
    d = predicate_recall(GT, PRED, triplet_ks=(5,), predicate_ks=(1, 3)).as_dict()
    # Top-1 per pair: (1,2) SO hit, (3,2) LO miss, (4,5) T hit, (6,7) CLOSE_BY miss.
    assert d["predicate_R@1"] == pytest.approx(2 / 4)
    assert d["predicate_R@3"] == pytest.approx(3 / 4)
    assert d["predicate_mR@1"] == pytest.approx((1 / 2 + 1 + 0) / 3)


def test_predicate_recall_perfect_and_empty() -> None:
    perfect = predicate_recall(GT, [(*t, 1.0) for t in GT])
    assert perfect.triplet_recall[0][1] == 1.0 and perfect.mean_predicate_recall[0][1] == 1.0
    none = predicate_recall(GT, [])
    assert none.triplet_recall[-1][1] == 0.0


def test_per_predicate_recall_at_k_and_confusion() -> None:
    m = predicate_recall(GT, PRED, triplet_ks=(2, 5), predicate_ks=(1,))
    per = m.per_predicate_dict()
    # Top 2: CLOSE_BY(6,7), SO(1,2); top 5 adds LO(3,2), T(4,5), SO(3,2).
    assert per["STANDING_ON"] == {"n_gt": 2, "R@all": 1.0, "R@2": 0.5, "R@5": 1.0}
    assert per["TOUCHING"]["R@2"] == 0.0 and per["TOUCHING"]["R@5"] == 1.0
    assert per["INSIDE"]["R@5"] == 0.0
    # mR@k is the mean of the per-predicate recalls at k.
    assert m.as_dict()["mR@5"] == pytest.approx(np.mean([per[p]["R@5"] for p in per]))
    # The best prediction of each ground-truth pair: (3,2) is LYING_ON at .8 over STANDING_ON at .5.
    assert m.confusion_dict() == {
        "INSIDE": {"CLOSE_BY": 1},
        "STANDING_ON": {"LYING_ON": 1, "STANDING_ON": 1},
        "TOUCHING": {"TOUCHING": 1},
    }


def test_confusion_names_a_reversed_direction_and_a_missing_pair() -> None:
    m = predicate_recall([(1, "STANDING_ON", 2), (3, "LYING_ON", 4)], [(2, "STANDING_ON", 1, 0.9)])
    assert m.confusion_dict() == {"LYING_ON": {"none": 1}, "STANDING_ON": {"STANDING_ON~reversed": 1}}
    assert m.as_dict()["R@20"] == 0.0
