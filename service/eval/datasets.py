"""Ground truth of public benchmarks as ``SceneGroundTruth``, so that ``ssg eval`` scores maps of them with the
same code as generated scenes:

- **ScanNet** (a scan's directory as distributed): ``<scene>_vh_clean_2.ply`` (the reconstructed mesh, its
  vertices are the reference surface), ``<scene>_vh_clean_2.0.010000.segs.json`` (``segIndices``: the
  over-segment of each vertex) and ``<scene>.aggregation.json`` (``segGroups``: the annotated instances, each a
  ``label`` and the over-segments it groups). An instance's points are the vertices of its segments. The mesh
  is in the frame of the scan's exported camera poses (``pose/N.txt``), so a map of the exported frames lines
  up with it. Floor, wall and ceiling are background, as in ScanNet's instance benchmark.
- **Replica as ConceptGraphs evaluates it** (``eval_replica_semseg.py``): the ground-truth point cloud of a
  Replica-semantic sequence, ``saved-maps-gt/pointclouds/pc_points.h5`` and ``pc_embeddings.h5`` (one score per
  class, the class is the argmax), in the first camera's frame: world = first pose of ``traj_w_c.txt``
  (camera-to-world rows) applied to it. Class names come from a file, one per line in column order of the
  embeddings (ConceptGraphs' ``REPLICA_CLASSES``). Only semantics are scored (the points carry no instances):
  mAcc and F-mIoU over the classes present, "other" excluded (ConceptGraphs' ``n_exclude=1``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from jaxtyping import Float, Int

from service.errors import InvalidInput
from service.sources.sim import GTObject, SceneGroundTruth

SCANNET_BACKGROUND = ("floor", "wall", "ceiling")
"""ScanNet labels left out of instance scores (its instance benchmark evaluates neither floor nor wall)."""
REPLICA_EXCLUDED = ("other",)
"""Replica classes ConceptGraphs leaves out of its headline semantic scores (``n_exclude=1``)."""


def _one(directory: Path, pattern: str, what: str) -> Path:
    found = sorted(directory.glob(pattern))
    if len(found) != 1:
        listing = ", ".join(p.name for p in found) or "none"
        raise InvalidInput(f"{directory}: expected one {pattern} ({what}), found {listing}")
    return found[0]


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InvalidInput(f"{path}: not readable JSON ({exc})") from exc


def _vertices(path: Path) -> Float[np.ndarray, "N 3"]:
    from plyfile import PlyData, PlyParseError

    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
        return np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    except (OSError, KeyError, ValueError, PlyParseError) as exc:
        raise InvalidInput(f"{path}: not a PLY with vertex x, y, z ({exc})") from exc


def load_scannet_ground_truth(scene_dir: str | Path) -> SceneGroundTruth:
    """Instances and labels of one ScanNet scan (module docstring).

    Raises:
        InvalidInput: a file is missing, unreadable or inconsistent (segment indices past the mesh, no
            instance).
    """
    root = Path(scene_dir)
    if not root.is_dir():
        raise InvalidInput(f"{root}: no such directory; expected a ScanNet scan directory")
    mesh = _one(root, "*_vh_clean_2.ply", "the reconstructed mesh")
    segs_path = _one(root, "*_vh_clean_2.0.010000.segs.json", "the over-segmentation")
    agg_path = _one(root, "*.aggregation.json", "the instance annotation")
    points = _vertices(mesh)
    seg_of_vertex = np.asarray(_json(segs_path).get("segIndices", []), dtype=np.int64)
    if len(seg_of_vertex) != len(points):
        raise InvalidInput(
            f"{segs_path}: {len(seg_of_vertex)} segIndices for the {len(points)} vertices of {mesh.name}"
        )
    groups = _json(agg_path).get("segGroups")
    if not isinstance(groups, list) or not groups:
        raise InvalidInput(f"{agg_path}: no segGroups (annotated instances)")
    objects = []
    for g in groups:
        try:
            oid, label, segments = int(g["objectId"]), str(g["label"]), [int(s) for s in g["segments"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInput(f"{agg_path}: a segGroup lacks objectId, label or segments ({exc})") from exc
        pts = points[np.isin(seg_of_vertex, segments)]
        if not len(pts):
            raise InvalidInput(f"{agg_path}: instance {oid} ({label}) has no vertex in {mesh.name}")
        objects.append(_object(oid, label, pts, label in SCANNET_BACKGROUND))
    return SceneGroundTruth(objects=tuple(objects), relations=(), background_classes=SCANNET_BACKGROUND)


def _object(oid: int, label: str, pts: np.ndarray, background: bool) -> GTObject:
    return GTObject(
        id=oid,
        class_name=label,
        asset="",
        background=background,
        bbox_min=pts.min(0).astype(np.float64),
        bbox_max=pts.max(0).astype(np.float64),
        points=pts,
    )


@dataclass(frozen=True)
class LabelledPoints:
    """A semantic ground truth: points with a class each."""

    points: Float[np.ndarray, "N 3"]
    labels: Int[np.ndarray, "N"]  # noqa: F821 (jaxtyping dimension name)
    """Index into ``class_names`` per point."""
    class_names: tuple[str, ...]
    excluded: tuple[str, ...]
    """Classes left out of the scores."""


def read_class_names(path: str | Path) -> tuple[str, ...]:
    """Class names, one per line (blank lines and ``#`` comments skipped), or a JSON list of strings.

    Raises:
        InvalidInput: missing, empty, or a JSON value that is not a list of strings.
    """
    p = Path(path)
    if not p.is_file():
        raise InvalidInput(f"{p}: no such file; expected the class names, one per line")
    text = p.read_text()
    if p.suffix == ".json":
        names = _json(p)
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise InvalidInput(f"{p}: expected a JSON list of class names")
    else:
        names = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not names:
        raise InvalidInput(f"{p}: no class names")
    return tuple(str(n).lower() for n in names)


def _h5(path: Path, key: str) -> np.ndarray:
    import h5py

    if not path.is_file():
        raise InvalidInput(
            f"{path}: file is missing (a gradslam point cloud of ConceptGraphs' Replica ground truth)"
        )
    try:
        with h5py.File(path, "r") as f:
            return np.asarray(f[key][:])
    except (OSError, KeyError) as exc:
        raise InvalidInput(f"{path}: no dataset {key!r} ({exc})") from exc


def load_replica_ground_truth(sequence_dir: str | Path, class_names: tuple[str, ...]) -> LabelledPoints:
    """ConceptGraphs' Replica semantic ground truth of one sequence (module docstring).

    Args:
        sequence_dir: ``<Replica-semantic>/<scene>/Sequence_1``.
        class_names: the classes in column order of ``pc_embeddings``.

    Raises:
        InvalidInput: a file is missing or the shapes disagree.
    """
    root = Path(sequence_dir)
    pc = root / "saved-maps-gt" / "pointclouds"
    xyz = _h5(pc / "pc_points.h5", "pc_points").reshape(-1, 3).astype(np.float64)
    emb = _h5(pc / "pc_embeddings.h5", "pc_embeddings")
    if emb.ndim != 2 or len(emb) != len(xyz):
        raise InvalidInput(f"{pc}: pc_embeddings is {emb.shape}, expected ({len(xyz)}, classes)")
    if emb.shape[1] != len(class_names):
        raise InvalidInput(
            f"{pc}: pc_embeddings has {emb.shape[1]} classes but the class names are {len(class_names)}"
        )
    traj = root / "traj_w_c.txt"
    try:
        first = np.loadtxt(traj, max_rows=1, dtype=np.float64).reshape(4, 4)
    except (OSError, ValueError) as exc:
        raise InvalidInput(f"{traj}: expected 4x4 camera-to-world poses, 16 numbers a line ({exc})") from exc
    world = xyz @ first[:3, :3].T + first[:3, 3]
    labels = emb.argmax(axis=1).astype(np.int64)
    return LabelledPoints(world.astype(np.float32), labels, class_names, REPLICA_EXCLUDED)


def semantic_on_points(objects: Any, gt: LabelledPoints, voxel_size: float, label_fn: Any) -> Any:
    """mAcc and F-mIoU of a map's objects against labelled points (``semantic.semantic_scores``).

    Each object is labelled among the classes present in the ground truth less the excluded ones (ConceptGraphs
    suppresses the others' logits), and its voxel centres carry that label.

    Args:
        objects: map objects (``id``, ``voxels`` int cells, ``semantic``).
        gt: the labelled points.
        voxel_size: the map's voxel size, metres.
        label_fn: ``(embeddings (N, E), class names) -> index per object`` (``ssg eval``'s text labelling).
    """
    from service.eval.semantic import semantic_scores

    present = sorted(set(np.unique(gt.labels).tolist()))
    candidates = [i for i in present if gt.class_names[i] not in gt.excluded]
    cells = [np.asarray(o.voxels, np.int64).reshape(-1, 3) for o in objects]
    if objects and candidates:
        emb = np.stack([np.asarray(o.semantic, np.float32) for o in objects])
        picked = np.asarray(label_fn(emb, [gt.class_names[i] for i in candidates]), np.int64)
        labels = np.asarray(candidates, np.int64)[picked]
        pp = np.concatenate([(c + 0.5) * voxel_size for c in cells])
        pl = np.concatenate([np.full(len(c), labels[k]) for k, c in enumerate(cells)])
    else:
        pp, pl = np.zeros((0, 3)), np.zeros(0, np.int64)
    return semantic_scores(gt.points, gt.labels, pp, pl, list(gt.class_names), background=gt.excluded)
