"""The perception pipeline assembled from its stages: one ``Frame`` in, one ``LocalGraph`` out (Section 3).

Stages, in order, each timed into ``LocalGraph.timings_ms``:

``static_map`` (optional) -> ``segment`` -> ``filter`` -> ``refine`` -> ``split`` -> ``view`` -> ``dense`` ->
``semantic`` -> ``backproject`` -> ``dbscan`` -> ``voxelize`` -> ``geometry`` (descriptors, boxes, touching).

The dense and vision-language encoders are built together by ``service.pipeline.encoders.build_encoders``,
which shares one EfficientNet-Lite0 pass per frame between ``efficientnet`` and ``conse`` (both encoders get
the same ``frame.rgb`` array, which is what the shared backbone caches on).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

import numpy as np
from jaxtyping import Bool

from service.errors import InvalidInput
from service.pipeline.config import PipelineConfig
from service.pipeline.filters import filter_bank, pixel_boxes
from service.pipeline.protocols import DenseEncoder, Masks, Segmenter, TextEncoder, VisionLanguageEncoder
from service.pipeline.refine import refine_masks
from service.pipeline.support_split import split_supports
from service.pipeline.view_quality import view_scores
from service.records import Frame, LocalGraph, LocalSegment

if TYPE_CHECKING:
    import torch

MIN_IMAGE_SIDE = 8
"""Frames smaller than this on either side are refused: no segmenter or encoder can work on them."""


class _Timer:
    def __init__(self) -> None:
        self.rows: list[tuple[str, float]] = []

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.rows.append((name, (time.perf_counter() - t0) * 1000.0))


class Pipeline:
    """Turns frames into local scene graphs; build it with ``Pipeline.from_config``."""

    def __init__(
        self,
        config: PipelineConfig,
        segmenter: Segmenter,
        dense: DenseEncoder,
        semantic: VisionLanguageEncoder,
    ) -> None:
        self.config = config
        self.segmenter = segmenter
        self.dense = dense
        self.semantic = semantic
        self._static = config.static_map.build() if config.static_map is not None else None
        self._device = config.dbscan.device or config.device

    @staticmethod
    def set_threads(config: PipelineConfig) -> None:
        """Set torch's CPU threads once from ``config.torch_threads`` (0: all cores)."""
        import os

        import torch

        torch.set_num_threads(config.torch_threads or os.cpu_count() or 1)

    @classmethod
    def from_config(cls, config: PipelineConfig) -> Pipeline:
        """Build every stage (loads the models the config names)."""
        from service.pipeline.encoders import build_encoders

        cls.set_threads(config)
        segmenter = config.segmenter.build()
        dense, semantic = build_encoders(config.dense, config.semantic)
        return cls(config, segmenter, dense, semantic)

    @property
    def encoder_name(self) -> str:
        """Name of the vision-language embedding space (a map's ``encoder``)."""
        return self.semantic.name

    @property
    def semantic_dim(self) -> int:
        return int(self.semantic.dim)

    @property
    def dense_dim(self) -> int:
        return int(self.dense.dim)

    @property
    def voxel_size(self) -> float:
        return float(self.config.voxel_size)

    def text_encoder(self) -> TextEncoder:
        """The text encoder of this pipeline's embedding space (for queries)."""
        return self.semantic.text_encoder()

    def process(self, frame: Frame) -> LocalGraph:
        """One frame's local graph (empty when nothing in the frame can be segmented).

        Raises:
            InvalidInput: inconsistent array shapes or types, or an image smaller than 8x8.
        """
        _check_frame(frame)
        timer = _Timer()
        t_start = time.perf_counter()
        cfg = self.config

        depth = np.nan_to_num(frame.depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        if self._static is not None:
            with timer.stage("static_map"):
                depth[self._static.static_mask(frame)] = 0.0
        depth[(depth < 0) | (depth > cfg.max_depth)] = 0.0
        clean = Frame(
            frame_idx=frame.frame_idx,
            timestamp=frame.timestamp,
            rgb=frame.rgb,
            depth=depth,
            K=frame.K,
            T_world_cam=frame.T_world_cam,
            instances=frame.instances,
        )
        if not (depth > 0).any():
            return self._graph(frame, (), np.zeros((0, 2), np.int64), timer, t_start)

        with timer.stage("segment"):
            proposed = self.segmenter.segment(clean)
            _check_masks(proposed, depth.shape)
        with timer.stage("filter"):
            keep = filter_bank(proposed, cfg.filters)
            masks = proposed.masks[keep]
            scores = np.asarray(proposed.scores, dtype=np.float32)[keep]
        with timer.stage("refine"):
            masks = refine_masks(masks, depth, cfg.refine)
        if cfg.support_split.enabled and masks.shape[0]:
            with timer.stage("split"):
                masks, parent = split_supports(masks, depth, frame.K, frame.T_world_cam, cfg.support_split)
                scores = scores[parent]  # a split-off object inherits its support's segmenter score
        if masks.shape[0] == 0:
            return self._graph(frame, (), np.zeros((0, 2), np.int64), timer, t_start)
        with timer.stage("view"):
            views = view_scores(masks, depth, cfg.view)

        with timer.stage("dense"):
            from service.pipeline.encoders import pool_masks

            dense = pool_masks(self.dense.encode(frame.rgb).features, masks)
        with timer.stage("semantic"):
            semantic = self.semantic.pool(self.semantic.encode(frame.rgb), masks, views)

        segments, touching = self._lift(clean, masks, scores, views, dense, semantic, timer)
        return self._graph(frame, segments, touching, timer, t_start)

    def _lift(
        self,
        frame: Frame,
        masks: Bool[np.ndarray, "N H W"],
        scores: np.ndarray,
        views: np.ndarray,
        dense: np.ndarray,
        semantic: np.ndarray,
        timer: _Timer,
    ) -> tuple[tuple[LocalSegment, ...], np.ndarray]:
        from service.pipeline.dbscan import cell_dbscan, dbscan, keep_largest_clusters
        from service.pipeline.geometry import descriptor, touching_pairs, voxel_downsample

        cfg = self.config
        with timer.stage("backproject"):
            p, c, s = self._points(frame, masks)
        with timer.stage("dbscan"):
            d = cfg.dbscan
            if d.method == "cells":
                labels = cell_dbscan(p, d.eps, d.min_points, s)
            else:
                labels = dbscan(p, d.eps, d.min_points, s, neighbours=d.neighbours)
            kept = keep_largest_clusters(labels, s, d.keep_ratio)
            p, s = p[kept], s[kept]
            c = c[kept] if c is not None else None
        with timer.stage("voxelize"):
            if c is None or d.pre_voxel != cfg.voxel_size:
                p, c, s = voxel_downsample(p, s, cfg.voxel_size)
            # Otherwise the pre-voxels are the voxels already (same cells, one mean each).
            vp_np, vc_np, sid_np = p.cpu().numpy(), c.cpu().numpy(), s.cpu().numpy()
        with timer.stage("geometry"):
            boxes = pixel_boxes(masks)
            n_pixels = masks.sum(axis=(1, 2))
            bounds = np.searchsorted(sid_np, np.arange(masks.shape[0] + 1))
            segments: list[LocalSegment] = []
            for i in range(masks.shape[0]):
                a, b = bounds[i], bounds[i + 1]
                if b - a < cfg.min_voxels:
                    continue
                points = np.ascontiguousarray(vp_np[a:b])
                segments.append(
                    LocalSegment(
                        mask=masks[i],
                        pixel_box=tuple(int(x) for x in boxes[i]),  # type: ignore[arg-type]
                        points=points,
                        voxels=np.ascontiguousarray(vc_np[a:b]),
                        centroid=points.mean(axis=0).astype(np.float32),
                        bbox_min=points.min(axis=0).astype(np.float32),
                        bbox_max=points.max(axis=0).astype(np.float32),
                        descriptor=descriptor(points),
                        dense=np.ascontiguousarray(dense[i], dtype=np.float32),
                        semantic=np.ascontiguousarray(semantic[i], dtype=np.float32),
                        view_score=float(views[i]),
                        n_pixels=int(n_pixels[i]),
                        confidence=float(scores[i]),
                    )
                )
            if segments:
                lo = np.stack([sg.bbox_min for sg in segments])
                hi = np.stack([sg.bbox_max for sg in segments])
                touching = touching_pairs(lo, hi, cfg.touch_padding)
            else:
                touching = np.zeros((0, 2), np.int64)
        return tuple(segments), touching

    def _points(
        self, frame: Frame, masks: Bool[np.ndarray, "N H W"]
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """Back-projected world points of every mask (pre-voxelized), their cells (``None`` without
        pre-voxelization) and their mask index: DBSCAN's input, sorted by mask then cell."""
        import torch

        from service.pipeline.geometry import voxel_downsample, world_point_map

        # The valid pixels of any mask are back-projected once (not the whole image), then gathered per mask.
        union = masks.any(axis=0) & (frame.depth > 0)
        flat = np.flatnonzero(union)
        world = world_point_map(frame.depth, frame.K, frame.T_world_cam).reshape(-1, 3)[flat]
        m = masks.reshape(masks.shape[0], -1)[:, flat]
        seg_idx, j = np.nonzero(m)
        pts = world[j]
        device = torch.device(self._device)
        p = torch.from_numpy(pts).to(device)
        s = torch.from_numpy(seg_idx.astype(np.int64)).to(device)
        if self.config.dbscan.pre_voxel > 0 and p.shape[0] > 0:
            return voxel_downsample(p, s, self.config.dbscan.pre_voxel)
        return p, None, s

    def dbscan_input(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """The points DBSCAN clusters for ``frame`` and their segment index (benchmarks compare on these).

        Shapes:
            returns (N, 3) float32 and (N,) int64
        """
        _check_frame(frame)
        depth = np.nan_to_num(frame.depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        depth[(depth < 0) | (depth > self.config.max_depth)] = 0.0
        clean = Frame(
            frame.frame_idx, frame.timestamp, frame.rgb, depth, frame.K, frame.T_world_cam, frame.instances
        )
        proposed = self.segmenter.segment(clean)
        keep = filter_bank(proposed, self.config.filters)
        masks = refine_masks(proposed.masks[keep], depth, self.config.refine)
        p, _, s = self._points(clean, masks)
        return p.cpu().numpy(), s.cpu().numpy()

    def _graph(
        self,
        frame: Frame,
        segments: tuple[LocalSegment, ...],
        touching: np.ndarray,
        timer: _Timer,
        t_start: float,
    ) -> LocalGraph:
        timer.rows.append(("total", (time.perf_counter() - t_start) * 1000.0))
        return LocalGraph(
            frame_idx=frame.frame_idx,
            timestamp=frame.timestamp,
            T_world_cam=np.asarray(frame.T_world_cam, dtype=np.float64),
            K=np.asarray(frame.K, dtype=np.float64),
            width=frame.width,
            height=frame.height,
            segments=segments,
            touching=touching.astype(np.int64),
            timings_ms=tuple(timer.rows),
        )


def _check_frame(frame: Frame) -> None:
    rgb, depth = frame.rgb, frame.depth
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InvalidInput(
            f"frame {frame.frame_idx}: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}"
        )
    if depth.shape != rgb.shape[:2]:
        raise InvalidInput(f"frame {frame.frame_idx}: depth {depth.shape} does not match rgb {rgb.shape[:2]}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise InvalidInput(f"frame {frame.frame_idx}: depth must be float metres, got {depth.dtype}")
    h, w = depth.shape
    if h < MIN_IMAGE_SIDE or w < MIN_IMAGE_SIDE:
        raise InvalidInput(
            f"frame {frame.frame_idx}: image {w}x{h} is too small; expected at least {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE}"
        )
    K = np.asarray(frame.K)
    T = np.asarray(frame.T_world_cam)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidInput(f"frame {frame.frame_idx}: K must be a finite 3x3 pinhole matrix with fx, fy > 0")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InvalidInput(f"frame {frame.frame_idx}: T_world_cam must be a finite 4x4 matrix")


def _check_masks(masks: Masks, shape: tuple[int, int]) -> None:
    m = masks.masks
    if m.ndim != 3 or m.shape[1:] != shape or m.dtype != np.bool_:
        raise InvalidInput(
            f"segmenter returned masks {m.shape} {m.dtype}; expected (N, {shape[0]}, {shape[1]}) bool"
        )
    if np.asarray(masks.scores).shape != (m.shape[0],):
        raise InvalidInput(
            f"segmenter returned {np.asarray(masks.scores).shape} scores for {m.shape[0]} masks"
        )
