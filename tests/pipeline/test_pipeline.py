"""The assembled pipeline: local graphs from frames, bad frames, flying pixels, presets and config files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.errors import InvalidInput
from service.pipeline.config import PipelineConfig, preset
from service.pipeline.pipeline import Pipeline
from service.pipeline.segmenters import GeometricSegmenter, OracleConfig, OracleSegmenter
from service.records import DESCRIPTOR_DIM, Frame, LocalGraph
from service.sources import open_source
from service.sources.sim import load_ground_truth

from .fakes import ColourEncoder, FakeVL

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"
STAGES = [
    "segment",
    "filter",
    "refine",
    "split",
    "view",
    "dense",
    "semantic",
    "backproject",
    "dbscan",
    "voxelize",
    "geometry",
    "total",
]


def _pipeline(cfg: PipelineConfig | None = None, segmenter=None) -> Pipeline:
    cfg = cfg or preset("oracle")
    seg = segmenter or (
        OracleSegmenter(cfg.segmenter)
        if isinstance(cfg.segmenter, OracleConfig)
        else GeometricSegmenter(cfg.segmenter)
    )
    return Pipeline(cfg, seg, ColourEncoder(), FakeVL())


def _check_graph(g: LocalGraph, voxel: float) -> None:
    for s in g.segments:
        assert s.points.dtype == np.float32 and s.points.ndim == 2 and s.points.shape[1] == 3
        assert s.voxels.dtype == np.int32
        np.testing.assert_array_equal(np.floor(s.points / voxel).astype(np.int32), s.voxels)
        assert len(np.unique(s.voxels, axis=0)) == len(s.voxels)
        np.testing.assert_allclose(s.centroid, s.points.mean(axis=0), atol=1e-5)
        assert np.all(s.bbox_min <= s.points.min(axis=0) + 1e-6) and np.all(
            s.bbox_max >= s.points.max(axis=0) - 1e-6
        )
        assert s.descriptor.shape == (DESCRIPTOR_DIM,)
        assert s.descriptor[9] == pytest.approx(s.descriptor[6:9].max())
        assert np.linalg.norm(s.dense) == pytest.approx(1.0, abs=1e-5)
        assert np.linalg.norm(s.semantic) == pytest.approx(1.0, abs=1e-5)
        assert 0 < s.view_score <= 1
        assert s.n_pixels == int(s.mask.sum())
        u0, v0, u1, v1 = s.pixel_box
        vs, us = np.nonzero(s.mask)
        assert (u0, v0, u1, v1) == (us.min(), vs.min(), us.max(), vs.max())
    assert g.touching.dtype == np.int64 and g.touching.ndim == 2
    assert all(0 <= i < j < len(g.segments) for i, j in g.touching.tolist())
    names = [k for k, _ in g.timings_ms]
    assert names == [n for n in STAGES if n in names] and names[-1] == "total"
    assert all(v >= 0 for _, v in g.timings_ms)


def test_oracle_segments_lie_on_their_ground_truth_surfaces() -> None:
    from scipy.spatial import cKDTree

    gt = load_ground_truth(SAMPLE)
    surfaces = np.load(SAMPLE / "gt" / "points.npz")
    pipe = _pipeline()
    frame = next(iter(open_source(f"sim:{SAMPLE}")))
    g = pipe.process(frame)
    _check_graph(g, pipe.voxel_size)
    assert g.frame_idx == frame.frame_idx and (g.width, g.height) == (320, 240)
    assert len(g.segments) >= 5
    for s in g.segments:
        ids, counts = np.unique(frame.instances[s.mask], return_counts=True)
        obj = gt.by_id(int(ids[np.argmax(counts)]))
        if obj.background:
            continue  # floor and walls hit the generator's cap on surface samples: too sparse to compare
        dist, _ = cKDTree(surfaces[f"obj_{obj.id}"]).query(s.points)
        # Voxel means of a 2 cm grid lie within about a voxel of the (sampled) surface.
        assert np.median(dist) < 0.02 and np.percentile(dist, 95) < 0.05, (
            obj.class_name,
            np.percentile(dist, [50, 95]),
        )
    assert len(g.touching) >= 1
    # The oracle preset does not split supports: ground-truth masks never hold an object inside another.
    assert [k for k, _ in g.timings_ms] == [n for n in STAGES if n != "split"]


def test_geometric_pipeline_on_the_sample() -> None:
    pipe = _pipeline(preset("offline"))
    frames = list(open_source(f"sim:{SAMPLE}"))[:2]
    for frame in frames:
        g = pipe.process(frame)
        _check_graph(g, pipe.voxel_size)
        assert len(g.segments) >= 5
    assert pipe.dense.passes == 2 and pipe.semantic.passes == 2  # one pass per frame each


def _plane_frame(depth: np.ndarray, rgb: np.ndarray | None = None) -> Frame:
    h, w = depth.shape
    K = np.array([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]])
    rgb = np.full((h, w, 3), 128, np.uint8) if rgb is None else rgb
    inst = np.ones((h, w), np.int32)
    inst[20:60, 30:70] = 2
    return Frame(0, 0.0, rgb, depth.astype(np.float32), K, np.eye(4), inst)


def test_flying_pixels_are_dropped_by_dbscan() -> None:
    depth = np.full((80, 100), 3.0, np.float32)
    depth[20:60, 30:70] = 1.5
    depth[30, 40] = 2.4  # flying pixels inside the object's mask, far behind it
    depth[45, 50] = 0.6
    g = _pipeline().process(_plane_frame(depth))
    obj = next(s for s in g.segments if s.mask[40, 50])
    assert np.all(np.abs(obj.points[:, 2] - 1.5) < 0.02)
    cfg = preset("oracle").model_copy(
        update={"dbscan": preset("oracle").dbscan.model_copy(update={"min_points": 1, "keep_ratio": 1e-6})}
    )
    raw = _pipeline(cfg).process(_plane_frame(depth))
    obj_raw = next(s for s in raw.segments if s.mask[40, 50])
    assert np.abs(obj_raw.points[:, 2] - 1.5).max() > 0.8  # without the filter they are there


def test_bad_frames_give_empty_graphs_or_clear_errors() -> None:
    pipe = _pipeline(preset("offline"))
    good = _plane_frame(np.full((80, 100), 2.0, np.float32))
    nan = _plane_frame(np.full((80, 100), np.nan, np.float32))
    g = pipe.process(nan)
    assert g.segments == () and g.touching.shape == (0, 2) and g.timings_ms[-1][0] == "total"
    black = _plane_frame(good.depth, np.zeros((80, 100, 3), np.uint8))
    _check_graph(pipe.process(black), pipe.voxel_size)
    tiny = Frame(0, 0.0, np.zeros((1, 1, 3), np.uint8), np.ones((1, 1), np.float32), good.K, good.T_world_cam)
    with pytest.raises(InvalidInput, match="too small"):
        pipe.process(tiny)
    with pytest.raises(InvalidInput, match="does not match"):
        pipe.process(Frame(0, 0.0, good.rgb, good.depth[:10], good.K, good.T_world_cam))
    with pytest.raises(InvalidInput, match="4x4"):
        pipe.process(Frame(0, 0.0, good.rgb, good.depth, good.K, np.full((4, 4), np.nan)))
    far = _plane_frame(np.full((80, 100), 50.0, np.float32))  # beyond max_depth
    assert pipe.process(far).segments == ()


def test_properties_and_text_encoder() -> None:
    pipe = _pipeline()
    assert (pipe.encoder_name, pipe.semantic_dim, pipe.dense_dim, pipe.voxel_size) == ("fake-vl", 3, 4, 0.02)
    assert pipe.text_encoder().encode_text(["a", "bb"]).shape == (2, 3)


def test_presets_and_config_files(tmp_path: Path) -> None:
    assert preset("offline").segmenter.type == "geometric"
    assert preset("oracle").segmenter.type == "oracle"
    assert preset("offline").dense.type == "efficientnet" and preset("offline").semantic.type == "conse"
    paper = preset("paper")
    assert (paper.segmenter.type, paper.dense.type, paper.semantic.type, paper.device) == (
        "fastsam",
        "dinov2",
        "maskclip",
        "cuda",
    )
    with pytest.raises(InvalidInput, match="unknown pipeline preset"):
        preset("fast")
    (tmp_path / "p.yaml").write_text("segmenter: {type: oracle}\nvoxel_size: 0.05\ndbscan: {eps: 0.1}\n")
    cfg = PipelineConfig.from_file(tmp_path / "p.yaml")
    assert cfg.segmenter.type == "oracle" and cfg.voxel_size == 0.05 and cfg.dbscan.eps == 0.1
    (tmp_path / "p.json").write_text(json.dumps(preset("offline").model_dump(mode="json")))
    assert PipelineConfig.from_file(tmp_path / "p.json") == preset("offline")
    (tmp_path / "bad.yaml").write_text("segmenter: {type: magic}\n")
    with pytest.raises(InvalidInput, match="segmenter"):
        PipelineConfig.from_file(tmp_path / "bad.yaml")
    (tmp_path / "extra.json").write_text('{"voxel_sise": 0.1}')
    with pytest.raises(InvalidInput, match="voxel_sise"):
        PipelineConfig.from_file(tmp_path / "extra.json")
    with pytest.raises(InvalidInput, match="does not exist"):
        PipelineConfig.from_file(tmp_path / "nope.yaml")


def test_offline_preset_runs_efficientnet_once_per_frame() -> None:
    pipe = Pipeline.from_config(preset("offline"))
    frames = list(open_source(f"sim:{SAMPLE}"))[:2]
    graphs = [pipe.process(f) for f in frames]
    backbone = pipe.dense.backbone  # type: ignore[attr-defined]
    assert backbone is pipe.semantic.backbone  # type: ignore[attr-defined]
    assert backbone.passes == 2
    assert (
        pipe.encoder_name == "conse-effnetlite0-minilm"
        and pipe.semantic_dim == 384
        and pipe.dense_dim == 1280
    )
    for g in graphs:
        _check_graph(g, pipe.voxel_size)
        assert g.segments[0].dense.shape == (1280,) and g.segments[0].semantic.shape == (384,)
