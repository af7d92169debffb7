"""Hand-made local graphs: boxes of voxels with given features, for tests and the mapping benchmark.

They are built exactly like the pipeline's output (voxel cells, points at cell centres, boxes, the
descriptor, touching pairs from boxes padded by ``TOUCH_PADDING``, 5 cm), so the mapper cannot tell them from real frames.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.mapping import geometry as geo
from service.records import TOUCH_PADDING, Frame, LocalGraph, LocalSegment, ObjectState


def box_segment(
    bmin: Sequence[float] | np.ndarray,
    bmax: Sequence[float] | np.ndarray,
    dense: np.ndarray,
    semantic: np.ndarray,
    voxel_size: float,
    *,
    view_score: float = 1.0,
    shell: bool = False,
) -> LocalSegment:
    """A segment filling the box [bmin, bmax) with voxels (only its surface when ``shell``)."""
    lo = np.floor(np.asarray(bmin, dtype=np.float64) / voxel_size + 1e-9).astype(np.int64)
    hi = np.ceil(np.asarray(bmax, dtype=np.float64) / voxel_size - 1e-9).astype(np.int64) - 1
    hi = np.maximum(hi, lo)
    axes = [np.arange(lo[i], hi[i] + 1) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    if shell:
        on = np.any((grid == lo) | (grid == hi), axis=1)
        grid = grid[on]
    voxels = grid.astype(np.int32)
    points = ((voxels.astype(np.float64) + 0.5) * voxel_size).astype(np.float32)
    return LocalSegment(
        mask=np.zeros((1, 1), dtype=bool),
        pixel_box=(0, 0, 0, 0),
        points=points,
        voxels=voxels,
        centroid=points.mean(axis=0).astype(np.float32),
        bbox_min=(voxels.min(axis=0) * voxel_size).astype(np.float32),
        bbox_max=((voxels.max(axis=0) + 1) * voxel_size).astype(np.float32),
        descriptor=geo.descriptor(points),
        dense=geo.normalise(dense),
        semantic=geo.normalise(semantic),
        view_score=float(view_score),
        n_pixels=int(voxels.shape[0]),
    )


def touching_pairs(segments: Sequence[LocalSegment], touch_padding: float = TOUCH_PADDING) -> np.ndarray:
    """Index pairs (i < j) whose boxes padded by ``touch_padding`` intersect.

    Shapes:
        -> (P, 2) int64.
    """
    if len(segments) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    lo = np.stack([s.bbox_min for s in segments]) - touch_padding
    hi = np.stack([s.bbox_max for s in segments]) + touch_padding
    ok = np.all((lo[:, None, :] <= hi[None, :, :]) & (lo[None, :, :] <= hi[:, None, :]), axis=2)
    i, j = np.nonzero(np.triu(ok, k=1))
    return np.stack([i, j], axis=1).astype(np.int64)


def local_graph(
    frame: int, segments: Sequence[LocalSegment], *, touching: np.ndarray | None = None
) -> LocalGraph:
    """A local graph of ``segments`` at frame ``frame`` (identity pose, a 640x480 camera)."""
    K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
    return LocalGraph(
        frame_idx=frame,
        timestamp=frame / 30.0,
        T_world_cam=np.eye(4),
        K=K,
        width=640,
        height=480,
        segments=tuple(segments),
        touching=touching_pairs(segments)
        if touching is None
        else np.asarray(touching, dtype=np.int64).reshape(-1, 2),
    )


def unit(dim: int, seed: int) -> np.ndarray:
    """A deterministic random unit vector (a stand-in feature)."""
    return geo.normalise(np.random.default_rng(seed).standard_normal(dim).astype(np.float32))


def cell_object(
    seq: int, cells: np.ndarray, voxel: float, dense_dim: int = 8, semantic_dim: int = 8
) -> ObjectState:
    """A map object ``m:O<seq>`` made of ``cells`` (kept in their order), seen once in frame 0: centroid and box
    from the cells, a zero descriptor, and the features ``unit(dim, seq)``."""
    c = np.asarray(cells).astype(np.int32)
    return ObjectState(
        id=f"m:O{seq}",
        first_frame=0,
        last_frame=0,
        n_obs=1,
        weight=1.0,
        centroid=((c + 0.5) * voxel).mean(0).astype(np.float32),
        bbox_min=(c.min(0) * voxel).astype(np.float32),
        bbox_max=((c.max(0) + 1) * voxel).astype(np.float32),
        descriptor=np.zeros(11, np.float32),
        dense=unit(dense_dim, seq),
        semantic=unit(semantic_dim, seq),
        voxels=c,
    )


def jitter(v: np.ndarray, amount: float, seed: int) -> np.ndarray:
    """``v`` perturbed by noise of relative size ``amount``, renormalised (another view of the same object)."""
    n = np.asarray(np.random.default_rng(seed).standard_normal(v.shape[0]), dtype=np.float32)
    return geo.normalise(v + amount * geo.normalise(n))


class SyntheticScene:
    """A scene of boxes (some with a smaller box standing on them) and frames that observe subsets of them.

    Observations are shifted, partially cropped, feature-jittered views; with ``split_prob`` a view is split
    into two fragments (the over-segmentation stage 2 must repair). Everything is drawn from one seed, so a
    scene and its frames are reproducible. ``truth[frame]`` lists the ground-truth object of each segment.
    """

    def __init__(
        self,
        *,
        dense_dim: int = 32,
        semantic_dim: int = 16,
        voxel_size: float = 0.05,
        seed: int = 0,
        spacing: float = 1.0,
        row: int = 100,
        shell: bool = False,
    ) -> None:
        self.dense_dim, self.semantic_dim, self.voxel_size = dense_dim, semantic_dim, voxel_size
        self.spacing, self.row, self.shell = spacing, row, shell
        self._rng = np.random.default_rng(seed)
        self.boxes: list[tuple[np.ndarray, np.ndarray]] = []
        self.dense: list[np.ndarray] = []
        self.semantic: list[np.ndarray] = []
        self.truth: dict[int, list[int]] = {}
        self._slots = 0

    def _new(self, bmin: np.ndarray, bmax: np.ndarray) -> int:
        rng = self._rng
        self.boxes.append((bmin, bmax))
        self.dense.append(geo.normalise(rng.standard_normal(self.dense_dim).astype(np.float32)))
        self.semantic.append(geo.normalise(rng.standard_normal(self.semantic_dim).astype(np.float32)))
        return len(self.boxes) - 1

    def add_objects(self, n: int, *, stack_prob: float = 0.5) -> list[int]:
        """Place about ``n`` new objects at fresh grid slots; returns their truth ids."""
        rng, vs = self._rng, self.voxel_size
        out: list[int] = []
        while len(out) < n:
            k = self._slots
            self._slots += 1
            x0, y0 = (k % self.row) * self.spacing, (k // self.row) * self.spacing
            size = np.round(rng.uniform(0.2, 0.5, size=3) / vs) * vs
            base_min = np.array([x0, y0, 0.0])
            base_max = base_min + size
            out.append(self._new(base_min, base_max))
            if len(out) < n and rng.random() < stack_prob:
                top = np.round(rng.uniform(0.1, 0.18, size=3) / vs) * vs
                tmin = np.array([x0 + vs, y0 + vs, base_max[2]])
                out.append(self._new(tmin, tmin + top))
        return out

    def observe(
        self,
        frame: int,
        ids: Sequence[int],
        *,
        shift: float = 0.02,
        crop: float = 0.2,
        feature_noise: float = 0.15,
        split_prob: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> LocalGraph:
        """A local graph seeing the objects ``ids``; ``self.truth[frame]`` gets the truth id of each segment.

        ``rng`` (default: the scene's own stream) makes a frame reproducible on its own.
        """
        rng = self._rng if rng is None else rng
        vs = self.voxel_size
        segs: list[LocalSegment] = []
        truth: list[int] = []
        for t in ids:
            bmin, bmax = self.boxes[t]
            d = rng.uniform(-shift, shift, size=3)
            d[2] = 0.0
            lo, hi = bmin + d, bmax + d
            axis = int(rng.integers(0, 2))
            cut = rng.uniform(0.0, crop) * (hi[axis] - lo[axis])
            if rng.random() < 0.5:
                lo = lo.copy()
                lo[axis] += cut
            else:
                hi = hi.copy()
                hi[axis] -= cut
            parts = [(lo, hi)]
            if rng.random() < split_prob and hi[0] - lo[0] > 3 * vs:
                mid = lo[0] + (hi[0] - lo[0]) / 2
                parts = [(lo, np.array([mid, hi[1], hi[2]])), (np.array([mid, lo[1], lo[2]]), hi)]
            for a, b in parts:
                dense = jitter(self.dense[t], feature_noise, int(rng.integers(1 << 31)))
                sem = jitter(self.semantic[t], feature_noise, int(rng.integers(1 << 31)))
                segs.append(
                    box_segment(
                        a, b, dense, sem, vs, view_score=float(rng.uniform(0.3, 1.0)), shell=self.shell
                    )
                )
                truth.append(t)
        self.truth[frame] = truth
        return local_graph(frame, segs)

    def neighbourhood(self, n: int, rng: np.random.Generator | None = None) -> list[int]:
        """``n`` objects near a random point of the scene (what one camera view sees)."""
        rng = self._rng if rng is None else rng
        centre = self.boxes[int(rng.integers(len(self.boxes)))][0]
        corners = np.stack([b[0][:2] for b in self.boxes])
        d = np.linalg.norm(corners - centre[:2], axis=1)
        return sorted(np.argsort(d, kind="stable")[:n].tolist())


class SyntheticPipeline:
    """A stand-in perception pipeline: frame ``k`` becomes a reproducible view of a fixed synthetic scene.

    Used by the worker tests and benchmarks where the real pipeline's cost or weights are not the point. Each
    frame depends only on (seed, index), so a restarted process produces the same local graphs.
    """

    encoder_name = "synthetic"

    def __init__(
        self,
        *,
        seed: int = 0,
        n_objects: int = 30,
        per_frame: int = 10,
        dense_dim: int = 32,
        semantic_dim: int = 384,
        voxel_size: float = 0.05,
        split_prob: float = 0.3,
    ) -> None:
        self.seed, self.per_frame, self.split_prob = seed, per_frame, split_prob
        self.dense_dim, self.semantic_dim, self.voxel_size = dense_dim, semantic_dim, voxel_size
        self.scene = SyntheticScene(
            dense_dim=dense_dim, semantic_dim=semantic_dim, voxel_size=voxel_size, seed=seed, row=6
        )
        self.scene.add_objects(n_objects)

    def process(self, frame: Frame) -> LocalGraph:
        rng = np.random.default_rng([self.seed, int(frame.frame_idx)])
        ids = self.scene.neighbourhood(self.per_frame, rng)
        return self.scene.observe(int(frame.frame_idx), ids, split_prob=self.split_prob, rng=rng)


def synthetic_frames(n: int, start: int = 0) -> list[Frame]:
    """``n`` placeholder frames (1x1 images) with indices ``start..start+n-1``, for ``SyntheticPipeline``."""
    K = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    return [
        Frame(
            frame_idx=i,
            timestamp=i / 30.0,
            rgb=np.zeros((1, 1, 3), dtype=np.uint8),
            depth=np.zeros((1, 1), dtype=np.float32),
            K=K,
            T_world_cam=np.eye(4),
        )
        for i in range(start, start + n)
    ]
