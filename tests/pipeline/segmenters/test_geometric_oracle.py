"""The weights-free geometric segmenter and the oracle segmenter."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.errors import InvalidInput
from service.pipeline.segmenters import GeometricConfig, GeometricSegmenter, OracleConfig, OracleSegmenter
from service.records import Frame
from service.sources import open_source
from service.sources.sim import load_ground_truth

SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample"
VISIBLE_FRACTION = 200 / (320 * 240)
"""An instance is visible when it covers at least 200 pixels at 320x240 (0.26 % of the image)."""


def best_iou(masks: np.ndarray, gt: np.ndarray) -> float:
    if len(masks) == 0:
        return 0.0
    inter = (masks & gt[None]).sum(axis=(1, 2))
    union = (masks | gt[None]).sum(axis=(1, 2))
    return float((inter / np.maximum(union, 1)).max())


def coverage(directory: Path, segmenter: GeometricSegmenter) -> tuple[float, int]:
    """Fraction of visible non-background ground-truth objects matched by one mask at IoU >= 0.5."""
    gt = load_ground_truth(directory)
    background = {o.id for o in gt.objects if o.background}
    hits = []
    for frame in open_source(f"sim:{directory}"):
        assert frame.instances is not None
        masks = segmenter.segment(frame).masks
        ids, counts = np.unique(frame.instances, return_counts=True)
        for i, c in zip(ids.tolist(), counts.tolist(), strict=True):
            if i == 0 or i in background or c < VISIBLE_FRACTION * frame.instances.size:
                continue
            hits.append(best_iou(masks, frame.instances == i) >= 0.5)
    return float(np.mean(hits)), len(hits)


def test_geometric_covers_80_percent_of_visible_objects_on_the_sample() -> None:
    cov, n = coverage(SAMPLE, GeometricSegmenter())
    assert n >= 20
    assert cov >= 0.8, f"coverage {cov:.3f} over {n} visible objects"


def _scene() -> Frame:
    """A camera looking down at a floor (z = 2 m) with a 20 cm cube standing on it."""
    h, w = 120, 160
    K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
    depth = np.full((h, w), 2.0, np.float32)
    depth[40:80, 60:100] = 1.8  # the cube's top face, 20 cm above the floor
    rgb = np.full((h, w, 3), 120, np.uint8)
    inst = np.ones((h, w), np.int32)
    inst[40:80, 60:100] = 2
    return Frame(3, 0.1, rgb, depth, K, np.eye(4), inst)


def test_geometric_separates_an_object_from_its_support() -> None:
    frame = _scene()
    m = GeometricSegmenter().segment(frame)
    assert m.masks.dtype == np.bool_ and m.masks.shape[1:] == frame.depth.shape
    assert m.scores.shape == (len(m.masks),)
    assert np.all((m.scores > 0) & (m.scores <= 1))
    assert best_iou(m.masks, frame.instances == 2) >= 0.9
    assert best_iou(m.masks, frame.instances == 1) >= 0.9
    # Masks do not overlap (a label image) and sizes match at full resolution after down-sampling.
    assert m.masks.sum(axis=0).max() == 1
    m2 = GeometricSegmenter(GeometricConfig(max_width=80)).segment(frame)
    assert best_iou(m2.masks, frame.instances == 2) >= 0.8


def test_geometric_on_bad_frames() -> None:
    f = _scene()
    nan = Frame(0, 0.0, f.rgb, np.full(f.depth.shape, np.nan, np.float32), f.K, f.T_world_cam)
    assert len(GeometricSegmenter().segment(nan).masks) == 0
    tiny = Frame(0, 0.0, np.zeros((1, 1, 3), np.uint8), np.ones((1, 1), np.float32), f.K, f.T_world_cam)
    assert GeometricSegmenter().segment(tiny).masks.shape == (0, 1, 1)
    with pytest.raises(InvalidInput, match="sizes differ"):
        GeometricSegmenter().segment(Frame(0, 0.0, f.rgb[:10], f.depth, f.K, f.T_world_cam))


def test_oracle_returns_one_mask_per_instance() -> None:
    frame = _scene()
    m = OracleSegmenter().segment(frame)
    assert len(m.masks) == 2
    np.testing.assert_array_equal(m.masks[1], frame.instances == 2)
    np.testing.assert_array_equal(m.scores, [1.0, 1.0])
    only = OracleSegmenter(OracleConfig(ignore_ids=(1,))).segment(frame)
    assert len(only.masks) == 1 and only.masks[0].sum() == 1600
    assert len(OracleSegmenter(OracleConfig(min_pixels=2000)).segment(frame).masks) == 1


def test_oracle_without_instances_is_an_error() -> None:
    f = _scene()
    with pytest.raises(InvalidInput, match="no ground-truth instances"):
        OracleSegmenter().segment(Frame(0, 0.0, f.rgb, f.depth, f.K, f.T_world_cam))
