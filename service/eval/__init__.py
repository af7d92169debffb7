"""Evaluation of maps against ground truth, following the field's protocols so that numbers compare.

- ``instances``: 3D instance matching (precision, recall, F1 at 0.25 and 0.5; over- and under-segmentation
  counts) on the seen ground-truth surface: each map object claims the surface samples its voxels are
  nearest to (ScanNet's protocol of scoring on the reference surface, area-weighted), and, beside it, by IoU
  of occupied voxels (``voxel_instances``), which sensor noise that thickens surfaces lowers even for a
  perfect segmentation;
- ``semantic``: open-vocabulary semantic segmentation on points (mAcc, F-mIoU) with nearest-neighbour
  transfer, background classes excluded, only present classes scored (ConceptGraphs' Replica protocol);
- ``predicates``: triplet recall@k and predicate recall@k with their mean over predicates (3DSSG);
- ``report.evaluate_map``: all three for a map's objects and predicates against a ``SceneGroundTruth``.

Metrics are fractions in [0, 1] (published tables print percentages). Pure numpy (scipy for the k-d tree
and the assignment); nothing here touches the store or the models.
"""

from service.eval.instances import (
    InstanceMetrics,
    area_per_point,
    match_counts,
    match_instances,
    transfer_to_points,
    voxel_iou_matrix,
    voxelize,
)
from service.eval.predicates import PredicateMetrics, predicate_recall
from service.eval.report import EvalReport, cosine_label_fn, evaluate_map
from service.eval.semantic import SemanticMetrics, semantic_scores

__all__ = [
    "EvalReport",
    "InstanceMetrics",
    "PredicateMetrics",
    "SemanticMetrics",
    "area_per_point",
    "cosine_label_fn",
    "evaluate_map",
    "match_counts",
    "match_instances",
    "predicate_recall",
    "semantic_scores",
    "transfer_to_points",
    "voxel_iou_matrix",
    "voxelize",
]
