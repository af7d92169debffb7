"""``ssg eval`` on public benchmarks' ground truth: a ScanNet scan (mesh, over-segmentation, aggregation) and
Replica as ConceptGraphs scores it (gradslam h5 point cloud, class scores, first pose), on tiny fixtures the
tests write in those formats."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from service.cli.eval import detect_gt_format, run_eval
from service.errors import InvalidInput
from service.eval.datasets import load_replica_ground_truth, load_scannet_ground_truth

VOXEL = 0.05
CLASSES = ("other", "wall", "chair", "table")


def _box(lo: tuple[float, float, float], n: int) -> np.ndarray:
    """Points on an n x n x n grid of 2.5 cm spacing from ``lo`` (inside one object's voxels)."""
    g = (np.arange(n) + 0.5) * VOXEL / 2
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + np.asarray(lo)


def _cells(points: np.ndarray) -> np.ndarray:
    return np.unique(np.floor(points / VOXEL).astype(np.int64), axis=0)


@dataclass
class _Obj:
    id: str
    voxels: np.ndarray
    semantic: np.ndarray


def _onehot(name: str) -> np.ndarray:
    v = np.zeros(len(CLASSES), np.float32)
    v[CLASSES.index(name)] = 1.0
    return v


class _Encoder:
    name = "onehot"

    def encode_text(self, texts: list[str]) -> np.ndarray:
        return np.stack([_onehot(t) for t in texts])


@dataclass
class _Runtime:
    """What ``run_eval`` asks of a runtime: the map's state and its text encoder."""

    objects: list[_Obj]

    def store(self) -> Any:
        spec = type("Spec", (), {"voxel_size": VOXEL, "encoder": "onehot"})()
        state = type("State", (), {"objects": self.objects, "predicates": (), "spec": spec})()
        return type("Store", (), {"load_state": lambda _self, map_id: state})()

    @property
    def text_encoders(self) -> Any:
        return type("Encoders", (), {"get": lambda _self, name: _Encoder()})()


def _scannet(root: Path) -> dict[str, np.ndarray]:
    """scene0000_00 with a chair (segments 0, 1), a table (segment 2) and a wall (segment 3)."""
    parts = {"chair": _box((0.0, 0.0, 0.0), 4), "table": _box((1.0, 0.0, 0.0), 4), "wall": _box((0, 2, 0), 4)}
    chair_a, chair_b = parts["chair"][:32], parts["chair"][32:]
    verts = np.concatenate([chair_a, chair_b, parts["table"], parts["wall"]]).astype(np.float32)
    seg = np.concatenate([np.full(32, 10), np.full(32, 11), np.full(64, 12), np.full(64, 13)])
    root.mkdir(parents=True)
    v = np.empty(
        len(verts),
        dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")],
    )
    v["x"], v["y"], v["z"] = verts.T
    v["red"] = v["green"] = v["blue"] = 128
    PlyData([PlyElement.describe(v, "vertex")]).write(str(root / "scene0000_00_vh_clean_2.ply"))
    (root / "scene0000_00_vh_clean_2.0.010000.segs.json").write_text(json.dumps({"segIndices": seg.tolist()}))
    groups = [
        {"id": 0, "objectId": 0, "label": "chair", "segments": [10, 11]},
        {"id": 1, "objectId": 1, "label": "table", "segments": [12]},
        {"id": 2, "objectId": 2, "label": "wall", "segments": [13]},
    ]
    (root / "scene0000_00.aggregation.json").write_text(
        json.dumps({"sceneId": "scene0000_00", "segGroups": groups})
    )
    return parts


def test_scannet_ground_truth_instances_labels_and_scores(tmp_path: Path) -> None:
    root = tmp_path / "scene0000_00"
    parts = _scannet(root)
    gt = load_scannet_ground_truth(root)
    assert [(o.id, o.class_name, o.background, len(o.points)) for o in gt.objects] == [
        (0, "chair", False, 64),
        (1, "table", False, 64),
        (2, "wall", True, 64),
    ]
    np.testing.assert_allclose(gt.objects[1].bbox_min, parts["table"].min(0), atol=1e-6)
    assert detect_gt_format(root) == "scannet"
    # The chair and the table mapped exactly; the table's object labelled "chair" by its embedding.
    objects = [
        _Obj("m:O0", _cells(parts["chair"]), _onehot("chair")),
        _Obj("m:O1", _cells(parts["table"]), _onehot("chair")),
    ]
    report = run_eval(_Runtime(objects), "m", root)
    d = report.as_dict()
    assert d["instances"]["f1@0.5"] == pytest.approx(1.0)
    assert d["semantic"]["mAcc"] == pytest.approx(0.5)  # chair right, table wrong (wall is background)
    assert d["predicates"]["n_gt"] == 0


def test_scannet_ground_truth_errors(tmp_path: Path) -> None:
    root = tmp_path / "scene0000_00"
    _scannet(root)
    segs = root / "scene0000_00_vh_clean_2.0.010000.segs.json"
    segs.write_text(json.dumps({"segIndices": [10, 11]}))
    with pytest.raises(InvalidInput, match="2 segIndices for the 192 vertices"):
        load_scannet_ground_truth(root)
    segs.unlink()
    with pytest.raises(InvalidInput, match=r"expected one \*_vh_clean_2.0.010000.segs.json"):
        load_scannet_ground_truth(root)


def _replica(root: Path, T: np.ndarray) -> dict[str, np.ndarray]:
    """A Replica-semantic sequence: points of a chair, a table, a wall and "other" in the first camera's frame."""
    parts = {"chair": _box((0.0, 0.0, 1.0), 4), "table": _box((1.0, 0.0, 1.0), 6), "wall": _box((0, 2, 1), 4)}
    parts["other"] = _box((3.0, 0.0, 1.0), 4)
    xyz = np.concatenate([parts[c] for c in ("chair", "table", "wall", "other")])
    labels = np.concatenate(
        [np.full(len(parts[c]), CLASSES.index(c)) for c in ("chair", "table", "wall", "other")]
    )
    emb = np.eye(len(CLASSES), dtype=np.float32)[labels] * 0.9 + 0.01
    pc = root / "saved-maps-gt" / "pointclouds"
    pc.mkdir(parents=True)
    with h5py.File(pc / "pc_points.h5", "w") as f:
        f["pc_points"] = xyz.astype(np.float32)
    with h5py.File(pc / "pc_embeddings.h5", "w") as f:
        f["pc_embeddings"] = emb
    np.savetxt(root / "traj_w_c.txt", np.stack([T.reshape(-1), np.eye(4).reshape(-1)]))
    # World coordinates: the first pose applied to the camera-frame points.
    return {c: p @ T[:3, :3].T + T[:3, 3] for c, p in parts.items()}


def test_replica_as_conceptgraphs_scores_it(tmp_path: Path) -> None:
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [2.0, -1.0, 0.5]
    root = tmp_path / "room0" / "Sequence_1"
    world = _replica(root, T)
    (tmp_path / "classes.txt").write_text("# Replica classes\n" + "\n".join(CLASSES) + "\n")
    gt = load_replica_ground_truth(root, CLASSES)
    assert gt.class_names == CLASSES and gt.excluded == ("other",)
    np.testing.assert_allclose(gt.points[: len(world["chair"])], world["chair"], atol=1e-5)
    assert detect_gt_format(root) == "replica"
    # The chair right, the table labelled "chair", the wall right; "other" is not scored.
    objects = [
        _Obj("m:O0", _cells(world["chair"]), _onehot("chair")),
        _Obj("m:O1", _cells(world["table"]), _onehot("chair")),
        _Obj("m:O2", _cells(world["wall"]), _onehot("wall")),
    ]
    sem = run_eval(_Runtime(objects), "m", root, classes=tmp_path / "classes.txt")
    n_chair, n_table, n_wall = (len(world[c]) for c in ("chair", "table", "wall"))
    assert sem.n_classes == 3 and sem.n_points == n_chair + n_table + n_wall
    assert sem.macc == pytest.approx(2 / 3)
    iou_chair = n_chair / (n_chair + n_table)
    total = n_chair + n_table + n_wall
    assert sem.fmiou == pytest.approx((n_chair * iou_chair + n_wall * 1.0) / total)
    with pytest.raises(InvalidInput, match="needs --classes FILE"):
        run_eval(_Runtime(objects), "m", root)
    with pytest.raises(InvalidInput, match="pc_embeddings has 4 classes but the class names are 3"):
        load_replica_ground_truth(root, CLASSES[:3])
