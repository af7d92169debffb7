"""Typed records passed between the stages: sources -> pipeline -> mapping -> store.

Frozen dataclasses with shape annotations (jaxtyping, checked in tests, not at run time). Arrays are numpy,
never torch: torch stays inside the pipeline's model code. Conventions used everywhere:

- units are metres and seconds; depth is metric, ``0`` or ``NaN`` means "no measurement";
- ``T_world_cam`` maps camera coordinates to world coordinates (``p_w = T @ p_c``), camera frame is
  OpenCV's (x right, y down, z forward); ``K`` is the 3x3 pinhole intrinsic matrix in pixels;
- voxels are integer cell coordinates ``floor(p / voxel_size)`` in the world frame;
- every feature vector is float32 and L2-normalised unless a field says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from jaxtyping import Bool, Float, Int, UInt8

# The geometric descriptor of the paper: [c(3), std(3), l, w, h, L, V] -> 11 values.
DESCRIPTOR_DIM = 11

TOUCH_PADDING = 0.05
"""The paper's touch padding (metres): two boxes each padded by it on every side that intersect are touching.
The configs' ``touch_padding`` (pipeline and mapping) is this quantity; their default is larger (0.1) so that
candidate pairs reach CLOSE_BY's 0.2 m gap."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame with its pose, as every ``FrameSource`` yields it."""

    frame_idx: int
    """Position in the sequence (after stride); frames of one map are committed in increasing index."""
    timestamp: float
    """Seconds, from the source's clock."""
    rgb: UInt8[np.ndarray, "H W 3"]
    depth: Float[np.ndarray, "H W"]
    """Metric depth (float32); 0 or NaN where invalid."""
    K: Float[np.ndarray, "3 3"]
    T_world_cam: Float[np.ndarray, "4 4"]
    instances: Int[np.ndarray, "H W"] | None = None
    """Ground-truth instance id per pixel (0 = background), when the source has it (generated sequences)."""

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


@dataclass(frozen=True, eq=False)
class LocalSegment:
    """One 3D segment of a frame: a refined mask lifted to 3D, cleaned by DBSCAN and voxelized."""

    mask: Bool[np.ndarray, "H W"]
    pixel_box: tuple[int, int, int, int]
    """(u_min, v_min, u_max, v_max), inclusive, in pixels."""
    points: Float[np.ndarray, "N 3"]
    """World points after DBSCAN and voxel down-sampling (float32)."""
    voxels: Int[np.ndarray, "M 3"]
    """Unique occupied voxel cells (int32) at the pipeline's voxel size."""
    centroid: Float[np.ndarray, "3"]
    bbox_min: Float[np.ndarray, "3"]
    bbox_max: Float[np.ndarray, "3"]
    """Axis-aligned box in the world frame (association uses it for IoU)."""
    descriptor: Float[np.ndarray, "11"]
    """Oriented-box descriptor [c, std, l, w, h, L, V] (Section 4.1 of the paper)."""
    dense: Float[np.ndarray, "D"]
    """Dense visual feature (DINOv2 patches, or EfficientNet maps offline) pooled inside the mask."""
    semantic: Float[np.ndarray, "E"]
    """Vision-language embedding (MaskCLIP, or ConSE offline) pooled inside the mask; queried by text."""
    view_score: float
    """View quality in (0, 1]; the weight of this observation when features are accumulated."""
    n_pixels: int
    """Pixels of the refined mask."""
    confidence: float = 1.0
    """Segmenter's confidence in the mask."""


@dataclass(frozen=True, eq=False)
class LocalGraph:
    """Everything one frame contributes: its segments and the touching pairs among them."""

    frame_idx: int
    timestamp: float
    T_world_cam: Float[np.ndarray, "4 4"]
    K: Float[np.ndarray, "3 3"]
    width: int
    height: int
    segments: tuple[LocalSegment, ...]
    touching: Int[np.ndarray, "P 2"]
    """Index pairs (i < j) into ``segments`` whose boxes padded by the pipeline's ``touch_padding`` intersect."""
    timings_ms: tuple[tuple[str, float], ...] = ()
    """(stage name, milliseconds) in pipeline order."""


@dataclass(frozen=True)
class MapSpec:
    """What a map is made with; stored on its ``:Map`` node and checked when a worker or query attaches."""

    map_id: str
    encoder: str
    """Name of the vision-language encoder; text queries must use the matching text encoder."""
    semantic_dim: int
    dense_dim: int
    voxel_size: float
    name: str = ""


@dataclass(frozen=True)
class SourceIdentity:
    """The recording a map is made from (``service.sources.identity``), stored on its ``:Map`` node.

    Two sources are the same recording when their format, the fingerprint of their first frames and their
    intrinsics agree; the path may differ (a moved copy of the same data).
    """

    format: str
    """``tum``, ``scannet``, ... (``service.sources.FORMATS``)."""
    path: str
    """Where it was read from (absolute)."""
    fingerprint: str
    """SHA-256 over the first frames' images, depth, pose and timestamp (``identity.FINGERPRINT_FRAMES``)."""
    intrinsics: tuple[float, float, float, float]
    """fx, fy, cx, cy of the first frame, pixels."""
    size: tuple[int, int]
    """Width and height of the first frame, pixels."""

    def same_recording(self, other: SourceIdentity) -> bool:
        return (
            self.format == other.format
            and self.fingerprint == other.fingerprint
            and self.size == other.size
            and all(
                abs(a - b) <= 1e-6 * max(1.0, abs(a))
                for a, b in zip(self.intrinsics, other.intrinsics, strict=True)
            )
        )

    def describe(self) -> str:
        fx, fy, cx, cy = self.intrinsics
        return (
            f"{self.format}:{self.path} (first frames {self.fingerprint[:12]}, {self.size[0]}x{self.size[1]}, "
            f"fx {fx:g} fy {fy:g} cx {cx:g} cy {cy:g})"
        )


@dataclass(frozen=True, eq=False)
class FrameInfo:
    """The frames-layer node of one frame (stored as ``:Frame.idx``)."""

    frame_idx: int
    timestamp: float
    T_world_cam: Float[np.ndarray, "4 4"]
    K: Float[np.ndarray, "3 3"]
    width: int
    height: int


@dataclass(frozen=True, eq=False)
class SegmentRecord:
    """One observation as the segments layer stores it; ``id`` is deterministic: ``{map}:F{frame}:S{j}``."""

    id: str
    object_id: str
    """The object this segment was assigned to by stage-1 association (before any merge of this frame)."""
    centroid: Float[np.ndarray, "3"]
    bbox_min: Float[np.ndarray, "3"]
    bbox_max: Float[np.ndarray, "3"]
    descriptor: Float[np.ndarray, "11"]
    n_points: int
    view_score: float
    pixel_box: tuple[int, int, int, int]
    dense: Float[np.ndarray, "D"]
    semantic: Float[np.ndarray, "E"]
    voxels: Int[np.ndarray, "M 3"]


@dataclass(frozen=True)
class BestView:
    """An object's best-view crop so far: a JPEG of the frame region of its highest view-quality observation."""

    object_id: str
    jpeg: bytes
    """At most ``service.pipeline.thumbnails.MAX_BYTES`` bytes."""
    view_score: float
    """The observation's view quality (``SegmentRecord.view_score``); a higher one replaces the crop."""
    frame_idx: int
    segment_id: str


@dataclass(frozen=True, eq=False)
class ObjectState:
    """The full working state of one object: what the store persists and what a resumed worker reloads.

    Features are running view-weighted means: ``dense`` and ``semantic`` are the normalised means,
    ``weight`` the sum of the view scores that went into them.
    """

    id: str
    first_frame: int
    last_frame: int
    n_obs: int
    weight: float
    centroid: Float[np.ndarray, "3"]
    bbox_min: Float[np.ndarray, "3"]
    bbox_max: Float[np.ndarray, "3"]
    descriptor: Float[np.ndarray, "11"]
    dense: Float[np.ndarray, "D"]
    semantic: Float[np.ndarray, "E"]
    voxels: Int[np.ndarray, "M 3"]
    """Occupied cells, capped and down-sampled deterministically by the mapper."""
    retired_frame: int | None = None
    """Frame in which the object was retired (merged into another, or dropped by a rule); ``None`` while alive."""
    retired_reason: str | None = None
    """Why it was retired, one of ``RETIRED_REASONS`` (``None`` while alive, and for a retired state that
    names none)."""
    observed: tuple[tuple[int, int], ...] | None = None
    """Runs ``(first, last)`` of the integrated frames the object was observed in, oldest first, the most recent
    ``Stage2Config.cannot_link_runs`` (``service.mapping.cannot_link``); ``None`` when the map keeps none."""


RETIRED_REASONS: tuple[str, ...] = ("merged", "spurious", "pruned")
"""Why an object left the live map: ``merged`` into another (a ``Merge``, stage 2), ``spurious`` (seen once and
tiny, ``SpuriousConfig``), ``pruned`` (tentative past its grace period, ``PruneConfig``)."""


OBJECT_KINDS: tuple[str, ...] = ("floor", "wall", "ceiling", "object")
"""What an object is, structurally: the room's structure (floor, wall, ceiling) or a thing in it."""


@dataclass(frozen=True)
class ObjectDescription:
    """What agents read of an object, derived from its state whenever a frame writes it.

    Labels rank a vocabulary by the object's embedding; the geometry is the predicate rules' trimmed
    gravity-aligned box of a sample of the object's voxel cells, in the map's up frame.
    """

    object_id: str
    labels: tuple[str, ...]
    """The best labels of the map's vocabulary, best first (empty without a vocabulary)."""
    label_scores: tuple[float, ...]
    """Their cosine similarities to the object's embedding, in [-1, 1]."""
    vocabulary: str
    """The vocabulary's name (``scannet200``, or ``custom``); empty without one."""
    kind: str
    """One of ``OBJECT_KINDS``."""
    size: tuple[float, float, float]
    """Sides of the gravity-aligned box, metres: longest horizontal, other horizontal, vertical (height)."""
    bottom: float
    """Lowest point along the up axis, metres from the world origin."""
    top: float
    """Highest point along the up axis, metres from the world origin."""


@dataclass(frozen=True)
class Merge:
    """``absorbed`` was merged into ``into`` during this frame; ``absorbed`` is retired, never deleted."""

    absorbed: str
    into: str


@dataclass(frozen=True)
class Predicate:
    """A typed relation between two objects, e.g. ``STANDING_ON``; ``subject`` -[predicate]-> ``object``."""

    subject: str
    predicate: str
    """Upper-case relationship type from ``service.records.PREDICATES``."""
    object: str
    score: float
    source: str = "rules"
    """What produced it: ``rules`` (geometric rules) or ``gnn`` (the predicate network)."""


PREDICATES: tuple[str, ...] = (
    "STANDING_ON",
    "LYING_ON",
    "SUPPORTED_BY",
    "ATTACHED_TO",
    "INSIDE",
    "CLOSE_BY",
    "TOUCHING",
)
"""The closed set of predicate relationship types the graph may hold."""


UpSource = Literal["given", "estimated"]
"""How a map's up axis was obtained (``MapUp.source``, ``:Map.up_source``)."""

UP_SOURCES: tuple[UpSource, ...] = ("given", "estimated")


@dataclass(frozen=True)
class MapUp:
    """A map's up axis (against gravity) as stored on its ``:Map`` node (``up``, ``up_source``, ``up_frame``)."""

    axis: tuple[float, float, float]
    """Unit vector in the world frame."""
    source: UpSource
    """``given`` (configured, or the source's known up) or ``estimated`` (``mapping.up = "auto"``: the dominant
    horizontal plane, or the first camera's up until one is seen)."""
    frame_idx: int
    """The frame that set it (with ``estimated``: the frame of the latest estimate)."""


@dataclass(frozen=True, eq=False)
class FrameDelta:
    """One frame's change to the global graph: committed to Neo4j as one transaction.

    ``objects`` holds the new full state of every object created, updated or retired in this frame;
    objects absent from it are unchanged. ``merges`` retire objects (their state in ``objects`` carries
    ``retired_frame``). ``predicates`` are upserted; ``predicates_removed`` get ``retired_frame``.
    """

    frame: FrameInfo
    segments: tuple[SegmentRecord, ...]
    created: tuple[str, ...]
    objects: tuple[ObjectState, ...]
    merges: tuple[Merge, ...] = ()
    predicates: tuple[Predicate, ...] = ()
    predicates_removed: tuple[tuple[str, str, str], ...] = ()
    """(subject, predicate, object) triples no longer predicted."""
    descriptions: tuple[ObjectDescription, ...] = ()
    """Labels, kind and size of the alive objects in ``objects``: derived from them (and the map's vocabulary),
    so not part of the delta's content hash."""
    up: MapUp | None = None
    """The map's up axis when this frame set or changed it (``None``: unchanged); derived from the configuration
    and the objects, so not part of the delta's content hash."""
    timings_ms: tuple[tuple[str, float], ...] = field(default=())


@dataclass(frozen=True, eq=False)
class MapState:
    """What a worker needs to continue a map, rehydrated from the store alone."""

    spec: MapSpec
    last_frame: int | None
    """Index of the last committed frame; ``None`` for a map without frames."""
    objects: tuple[ObjectState, ...]
    """Alive objects only."""
    predicates: tuple[Predicate, ...]
    """Live predicates between alive objects."""
    next_object_seq: int
    """Sequence number for the next object id (ids are ``{map}:O{seq}``), so ids stay deterministic."""
    up: MapUp | None = None
    """The up axis stored on the map (``None``: none yet, or a map made before it was stored)."""
