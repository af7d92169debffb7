"""``evaluate_map`` on maps made from the committed sample's ground truth, perfect and degraded."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.eval import evaluate_map, voxelize
from service.eval.report import cosine_label_fn
from service.records import ObjectState, Predicate
from service.sources.sim import SceneGroundTruth, load_ground_truth

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
VS = 0.02
DIM = 384


def one_hot(i: int, dim: int = DIM) -> np.ndarray:
    v = np.zeros(dim, np.float32)
    v[i] = 1.0
    return v


class OneHotText:
    """Text encoder stand-in: class name -> one-hot row in the order of ``vocabulary``."""

    name = "one-hot"
    dim = DIM

    def __init__(self, vocabulary: list[str]) -> None:
        self.vocabulary = vocabulary

    def encode_text(self, texts: list[str]) -> np.ndarray:
        return np.stack([one_hot(self.vocabulary.index(t)) for t in texts])


def state(oid: str, cells: np.ndarray, emb: np.ndarray) -> ObjectState:
    lo, hi = cells.min(0) * VS, (cells.max(0) + 1) * VS
    return ObjectState(
        id=oid,
        first_frame=0,
        last_frame=0,
        n_obs=1,
        weight=1.0,
        centroid=((lo + hi) / 2).astype(np.float32),
        bbox_min=lo.astype(np.float32),
        bbox_max=hi.astype(np.float32),
        descriptor=np.zeros(11, np.float32),
        dense=one_hot(0, 16),
        semantic=emb,
        voxels=cells.astype(np.int32),
    )


def perfect_map(gt: SceneGroundTruth) -> tuple[list[ObjectState], list[Predicate], list[str]]:
    classes = sorted({o.class_name for o in gt.objects})
    objs = [
        state(f"m:O{o.id}", voxelize(o.points, VS), one_hot(classes.index(o.class_name))) for o in gt.objects
    ]
    preds = [Predicate(f"m:O{r.subject_id}", r.predicate, f"m:O{r.object_id}", 1.0) for r in gt.relations]
    return objs, preds, classes


@pytest.fixture(scope="module")
def seen_gt() -> SceneGroundTruth:
    return load_ground_truth(SAMPLE)


@pytest.fixture(scope="module")
def gt(seen_gt: SceneGroundTruth) -> SceneGroundTruth:
    """The sample's ground truth with every surface sample counted (no visibility): voxel arithmetic."""
    import dataclasses

    return dataclasses.replace(
        seen_gt, objects=tuple(dataclasses.replace(o, seen=None) for o in seen_gt.objects)
    )


def test_perfect_map_scores_one(gt: SceneGroundTruth) -> None:
    objs, preds, classes = perfect_map(gt)
    label = cosine_label_fn(OneHotText(classes).encode_text(classes))
    rep = evaluate_map(objs, preds, gt, VS, label)
    d = rep.as_dict()
    n_fg = sum(not o.background for o in gt.objects)
    assert d["instances"]["f1@0.5"] == 1.0 and d["instances"]["f1@0.25"] == 1.0
    assert d["instances"]["n_pred"] == n_fg == d["instances"]["n_gt"]
    assert d["instances"]["ignored_background_objects"] == 5  # floor and four walls
    assert d["instances"]["under_segmented"] == 0
    assert d["predicates"]["R@100"] == 1.0 and d["predicates"]["predicate_mR@1"] == 1.0
    assert dict(rep.object_to_gt) == {f"m:O{o.id}": o.id for o in gt.objects}
    # Nearest-neighbour transfer from voxel centres: only points where objects touch can flip.
    assert d["semantic"]["mAcc"] > 0.95 and d["semantic"]["F-mIoU"] > 0.9
    assert d["semantic"]["n_classes"] == len({o.class_name for o in gt.objects if not o.background})


def test_missing_merged_and_split_objects(gt: SceneGroundTruth) -> None:
    objs, _preds, _classes = perfect_map(gt)
    fg = [o for o in objs if not gt.by_id(int(o.id.split("O")[1])).background]
    # Drop two objects, merge two others into one, split a fifth into its lower and upper half.
    dropped, (m1, m2), split = fg[:2], fg[2:4], fg[4]
    merged = state("m:merged", np.concatenate([m1.voxels, m2.voxels]), m1.semantic)
    z = split.voxels[:, 2]
    lower = state("m:lower", split.voxels[z <= np.median(z)], split.semantic)
    upper = state("m:upper", split.voxels[z > np.median(z)], split.semantic)
    keep = [o for o in objs if o not in (*dropped, m1, m2, split)]
    rep = evaluate_map([*keep, merged, lower, upper], [], gt, VS)
    inst = rep.voxel_instances.as_dict()
    n_fg = len(fg)
    assert inst["n_gt"] == n_fg and inst["n_pred"] == n_fg - 2 - 1 + 1
    # By voxels the merged object still matches one of its two parts (their IoUs sum to 1), a half still
    # matches the split object: 3 objects are lost in all.
    assert inst["recall@0.5"] == pytest.approx((n_fg - 3) / n_fg)
    assert inst["precision@0.5"] == pytest.approx((n_fg - 3) / (n_fg - 2))
    assert (inst["under_segmented"], inst["over_segmented"]) == (1, 1)
    # On surface area the halves and parts need not split at 50 %: 3 or 4 objects are lost.
    pts = rep.instances.as_dict()
    assert (pts["n_gt"], pts["n_pred"]) == (inst["n_gt"], inst["n_pred"])
    assert (n_fg - 4) / n_fg <= pts["recall@0.5"] <= (n_fg - 3) / n_fg
    assert (pts["under_segmented"], pts["over_segmented"]) == (1, 1)
    assert rep.semantic is None
    assert rep.predicates.as_dict()["R@100"] == 0.0


def test_objects_never_seen_are_left_out(gt: SceneGroundTruth) -> None:
    import dataclasses

    objs, preds, _classes = perfect_map(gt)
    hidden = next(o for o in gt.objects if not o.background)
    gt2 = dataclasses.replace(
        gt,
        objects=tuple(
            dataclasses.replace(o, frames_visible=0) if o.id == hidden.id else o for o in gt.objects
        ),
    )
    rest = [o for o in objs if o.id != f"m:O{hidden.id}"]
    rep = evaluate_map(rest, preds, gt2, VS).as_dict()
    assert rep["instances"]["unseen_gt_objects"] == 1
    assert rep["instances"]["f1@0.5"] == 1.0
    assert rep["predicates"]["R@100"] == 1.0
    counted = evaluate_map(rest, preds, gt2, VS, min_visible_frames=0).as_dict()
    assert counted["instances"]["recall@0.5"] < 1.0


def test_wrong_labels_lower_semantic_scores(gt: SceneGroundTruth) -> None:
    objs, _, classes = perfect_map(gt)
    # Every object called "mug": only mug points are right.
    mug = classes.index("mug")
    wrong = [state(o.id, o.voxels, one_hot(mug)) for o in objs]
    label = cosine_label_fn(OneHotText(classes).encode_text(classes))
    sem = evaluate_map(wrong, [], gt, VS, label).semantic
    assert sem is not None
    n_present = sem.n_classes
    assert sem.macc == pytest.approx(
        dict((c, a) for c, a, _, _ in sem.per_class)["mug"] / n_present, abs=1e-9
    )
    assert sem.macc < 1.0 / n_present + 1e-9


def _thicken(cells: np.ndarray) -> np.ndarray:
    """Cells plus their six face neighbours: a surface blurred over three layers by depth noise."""
    steps = [np.zeros(3, int), *np.eye(3, dtype=int), *(-np.eye(3, dtype=int))]
    return np.unique(np.concatenate([cells + d for d in steps]), axis=0)


def test_noise_thickened_surfaces_cost_voxel_iou_but_not_point_iou(gt: SceneGroundTruth) -> None:
    objs, _preds, _classes = perfect_map(gt)
    thick = [state(o.id, _thicken(o.voxels), o.semantic) for o in objs]
    rep = evaluate_map(thick, [], gt, VS)
    # Nearly every surface sample still has its own object's voxel nearest: the headline scores hold...
    assert rep.instances.f1[1] >= 0.9
    # ...while three layers of cells where the truth has about one sink the voxel IoU under 0.5.
    assert rep.voxel_instances.f1[1] < 0.5


def test_a_segment_bleeding_into_its_support_loses_point_iou(gt: SceneGroundTruth) -> None:
    objs, _preds, _classes = perfect_map(gt)
    by_id = {o.id: o for o in objs}
    rel = next(
        r
        for r in gt.relations
        if r.predicate in ("STANDING_ON", "LYING_ON") and not gt.by_id(r.object_id).background
    )
    small, support = by_id[f"m:O{rel.subject_id}"], by_id[f"m:O{rel.object_id}"]
    # The small object takes every support cell within 20 cm of its centre.
    centre = small.voxels.mean(0)
    near = support.voxels[np.linalg.norm(support.voxels - centre, axis=1) * VS < 0.2]
    assert len(near) > len(small.voxels) // 2
    bled = state(small.id, np.unique(np.concatenate([small.voxels, near]), axis=0), small.semantic)
    rest = [o for o in objs if o.id != small.id]
    iou = {
        k: evaluate_map([*rest, o], [], gt, VS).instances.mean_iou
        for k, o in (("clean", small), ("bled", bled))
    }
    # Its IoU falls by more than half (mean over the ground-truth objects).
    assert iou["bled"] < iou["clean"] - 0.5 / len(objs)


def test_seen_surface_is_what_instances_are_scored_on(seen_gt: SceneGroundTruth) -> None:
    objs, _preds, _classes = perfect_map(seen_gt)
    # A map of exactly the seen surface is perfect; one of the whole surfaces too (it holds the seen part).
    seen_only = [
        state(o.id, voxelize(seen_gt.by_id(int(o.id.split("O")[1])).seen_points, VS), o.semantic)
        for o in objs
    ]
    assert evaluate_map(seen_only, [], seen_gt, VS).instances.f1 == (1.0, 1.0)
    assert evaluate_map(objs, [], seen_gt, VS).instances.f1 == (1.0, 1.0)


def test_relations_with_the_floor_and_walls_are_scored(gt: SceneGroundTruth) -> None:
    objs, preds, _classes = perfect_map(gt)
    floor = next(o for o in gt.objects if o.class_name == "floor")
    with_floor = [r for r in gt.relations if floor.id in (r.subject_id, r.object_id)]
    assert with_floor, "the sample has objects standing on the floor"
    full = evaluate_map(objs, preds, gt, VS).predicates
    assert full.n_gt == len(gt.relations) and full.as_dict()["R@100"] == 1.0
    # Without a floor object in the map, its relations are missed (not left out of the count).
    no_floor = [o for o in objs if o.id != f"m:O{floor.id}"]
    rep = evaluate_map(no_floor, preds, gt, VS).predicates
    assert rep.n_gt == len(gt.relations)
    assert rep.as_dict()["R@100"] == pytest.approx(1 - len(with_floor) / len(gt.relations))


def test_predicate_matching_is_one_to_one(gt: SceneGroundTruth) -> None:
    objs, preds, _classes = perfect_map(gt)
    # A duplicate of an object with a copy of its predicates: only one of the two stands for the object,
    # the other's predicates are wrong predictions that take ranks.
    target = next(o for o in gt.objects if not o.background and o.class_name != "floor")
    orig = next(o for o in objs if o.id == f"m:O{target.id}")
    dup = state("m:dup", orig.voxels, orig.semantic)
    dup_preds = [
        Predicate(
            "m:dup" if p.subject == orig.id else p.subject,
            p.predicate,
            "m:dup" if p.object == orig.id else p.object,
            1.0,
        )
        for p in preds
        if orig.id in (p.subject, p.object)
    ]
    assert dup_preds
    rep = evaluate_map([*objs, dup], [*preds, *dup_preds], gt, VS)
    matched = dict(rep.object_to_gt)
    assert sorted(matched.values()) == sorted(o.id for o in gt.objects)
    assert sum(v == target.id for v in matched.values()) == 1
    assert rep.predicates.n_pred == len(preds) + len(dup_preds)
    assert rep.predicates.as_dict()["R@100"] == 1.0
