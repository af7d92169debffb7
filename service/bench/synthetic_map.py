"""Generated frame deltas with the shapes the mapper produces: for the store's tests, its benchmark and demos.

Deterministic per seed. Objects are random boxes of voxels in a room; every frame observes a few objects
(new ones first, then revisits), so the map grows by ``new_per_frame`` objects a frame. A revisited object's
embedding is the running mean of noisy observations of a fixed hidden embedding (as the mapper's fusion makes
it), so it moves by about 1/n_obs a frame instead of jumping to a fresh random vector.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from service import ids
from service.records import (
    DESCRIPTOR_DIM,
    FrameDelta,
    FrameInfo,
    MapSpec,
    Merge,
    ObjectState,
    Predicate,
    SegmentRecord,
)


def unit(rng: np.random.Generator, dim: int) -> np.ndarray:
    """A random L2-normalised float32 vector."""
    v = rng.standard_normal(dim).astype(np.float32)
    return (v / np.linalg.norm(v)).astype(np.float32)


def voxel_block(rng: np.random.Generator, n: int, origin: np.ndarray) -> np.ndarray:
    """At most ``n`` unique int32 cells, sorted, on a sphere's surface at ``origin`` (a stand-in for an object's
    occupancy: depth sensors see surfaces, and a surface's cells compress like real ones, a solid cube's would
    not)."""
    radius = max(1.0, float(np.sqrt(n / (4 * np.pi))))
    pts = rng.standard_normal((4 * n + 8, 3))
    pts *= radius / np.linalg.norm(pts, axis=1, keepdims=True)
    # Unique cells through one scalar key per cell (lexicographic order kept): much faster than unique rows.
    off, span = int(np.ceil(radius)) + 1, 2 * (int(np.ceil(radius)) + 1) + 1
    c = np.floor(pts).astype(np.int64) + off
    keys = np.unique((c[:, 0] * span + c[:, 1]) * span + c[:, 2])[:n]
    cells = np.stack([keys // (span * span), (keys // span) % span, keys % span], axis=1) - off
    return (cells + origin.astype(np.int64)).astype(np.int32)


def frame_info(index: int) -> FrameInfo:
    """A frame node with a plausible pose and intrinsics."""
    T = np.eye(4)
    T[:3, 3] = [0.01 * index, 0.0, 1.5]
    K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
    return FrameInfo(frame_idx=index, timestamp=index / 30.0, T_world_cam=T, K=K, width=640, height=480)


def segment(
    map_id: str,
    frame_idx: int,
    j: int,
    object_id: str,
    state: ObjectState,
    rng: np.random.Generator,
    n_voxels: int,
) -> SegmentRecord:
    """One observation of ``state``: its geometry jittered, its features perturbed."""
    vox = state.voxels[: min(n_voxels, len(state.voxels))]
    jitter = rng.normal(0, 0.005, 3).astype(np.float32)
    return SegmentRecord(
        id=ids.segment_id(map_id, frame_idx, j),
        object_id=object_id,
        centroid=(state.centroid + jitter).astype(np.float32),
        bbox_min=(state.bbox_min + jitter).astype(np.float32),
        bbox_max=(state.bbox_max + jitter).astype(np.float32),
        descriptor=state.descriptor,
        n_points=int(rng.integers(200, 5000)),
        view_score=float(rng.uniform(0.2, 1.0)),
        pixel_box=(10, 20, 110, 220),
        dense=unit(rng, state.dense.shape[0]),
        semantic=unit(rng, state.semantic.shape[0]),
        voxels=vox,
    )


@dataclass
class SyntheticMap:
    """Generates successive deltas for one map: ``new_per_frame`` new objects plus revisits each frame."""

    spec: MapSpec
    seed: int = 0
    segments_per_frame: int = 30
    new_per_frame: int = 30
    voxels_per_object: int = 2000
    predicates_per_frame: int = 5
    stride: int = 1
    revisit_window: int | None = None
    """Revisit only the most recently created objects of this many (the camera sees what it saw lately);
    None: any alive object, uniformly (fewest observations per object, the worst case for the index)."""
    observation_noise: float = 0.25
    """Relative norm of the noise of one embedding observation (cosine ~0.97 to the object's hidden one)."""
    objects: dict[str, ObjectState] = field(default_factory=dict)
    next_seq: int = 0
    next_frame: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        # Per object: its hidden embedding and the sum of its observations (the state is their mean).
        self._truth: dict[str, np.ndarray] = {}
        self._obs_sum: dict[str, np.ndarray] = {}

    def _observe(self, oid: str) -> np.ndarray:
        """Add one noisy observation of the object's hidden embedding; return the normalised running mean."""
        t = self._truth[oid]
        noise = self._rng.standard_normal(t.shape[0]) * (self.observation_noise / np.sqrt(t.shape[0]))
        obs = t + noise
        total = self._obs_sum[oid] + obs / np.linalg.norm(obs)
        self._obs_sum[oid] = total
        out: np.ndarray = (total / np.linalg.norm(total)).astype(np.float32)
        return out

    def new_object(self, frame_idx: int) -> ObjectState:
        rng = self._rng
        oid = ids.object_id(self.spec.map_id, self.next_seq)
        self.next_seq += 1
        origin = rng.integers(-400, 400, 3)
        vox = voxel_block(rng, self.voxels_per_object, origin)
        lo = vox.min(0).astype(np.float32) * self.spec.voxel_size
        hi = (vox.max(0) + 1).astype(np.float32) * self.spec.voxel_size
        self._truth[oid] = unit(rng, self.spec.semantic_dim).astype(np.float64)
        self._obs_sum[oid] = np.zeros(self.spec.semantic_dim)
        semantic = self._observe(oid)
        return ObjectState(
            id=oid,
            first_frame=frame_idx,
            last_frame=frame_idx,
            n_obs=1,
            weight=float(rng.uniform(0.2, 1.0)),
            centroid=((lo + hi) / 2).astype(np.float32),
            bbox_min=lo,
            bbox_max=hi,
            descriptor=rng.standard_normal(DESCRIPTOR_DIM).astype(np.float32),
            dense=unit(rng, self.spec.dense_dim),
            semantic=semantic,
            voxels=vox,
        )

    def next_delta(self, *, merge: bool = False) -> FrameDelta:
        """The next frame's delta; with ``merge`` the last two revisited objects are merged."""
        rng = self._rng
        frame_idx = self.next_frame
        self.next_frame += self.stride
        created: list[str] = []
        touched: list[ObjectState] = []
        for _ in range(min(self.new_per_frame, self.segments_per_frame)):
            o = self.new_object(frame_idx)
            created.append(o.id)
            touched.append(o)
        alive = [oid for oid, o in self.objects.items() if o.retired_frame is None]
        if self.revisit_window is not None:
            # dict order is creation order: the most recent objects are last.
            alive = alive[-self.revisit_window :]
        n_revisit = min(self.segments_per_frame - len(touched), len(alive))
        for oid in rng.choice(alive, size=n_revisit, replace=False) if n_revisit else []:
            o = self.objects[str(oid)]
            touched.append(
                ObjectState(
                    id=o.id,
                    first_frame=o.first_frame,
                    last_frame=frame_idx,
                    n_obs=o.n_obs + 1,
                    weight=o.weight + 0.5,
                    centroid=o.centroid,
                    bbox_min=o.bbox_min,
                    bbox_max=o.bbox_max,
                    descriptor=o.descriptor,
                    dense=unit(rng, self.spec.dense_dim),
                    semantic=self._observe(o.id),
                    voxels=o.voxels,
                )
            )
        segs = tuple(
            segment(self.spec.map_id, frame_idx, j, o.id, o, rng, self.voxels_per_object)
            for j, o in enumerate(touched)
        )
        merges: list[Merge] = []
        states = {o.id: o for o in touched}
        if merge and n_revisit >= 2:
            a, b = touched[-1], touched[-2]
            merges.append(Merge(absorbed=a.id, into=b.id))
            states[a.id] = replace(a, retired_frame=frame_idx, retired_reason="merged")
        absorbed = {m.absorbed for m in merges}
        live_ids = [o.id for o in touched if o.id not in absorbed]
        preds = []
        seen: set[tuple[str, str]] = set()
        for _ in range(min(self.predicates_per_frame, max(0, len(live_ids) - 1))):
            i, j = rng.choice(len(live_ids), size=2, replace=False)
            pair = (live_ids[int(i)], live_ids[int(j)])
            if pair in seen:
                continue
            seen.add(pair)
            preds.append(Predicate(subject=pair[0], predicate="CLOSE_BY", object=pair[1], score=0.8))
        self.objects.update(states)
        return FrameDelta(
            frame=frame_info(frame_idx),
            segments=segs,
            created=tuple(created),
            objects=tuple(states.values()),
            merges=tuple(merges),
            predicates=tuple(preds),
        )
