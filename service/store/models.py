"""Result records of the store: what its reads return and what a commit or a lease answers.

Frozen dataclasses, numpy arrays for geometry and features (float32, int32 voxel cells), as in
``service.records``.
"""

# ruff: noqa: F821  (jaxtyping shape strings are not forward references)
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from jaxtyping import Float, Int

from service.records import MapSpec, MapUp, Merge, ObjectDescription, Predicate


@dataclass(frozen=True)
class CommitResult:
    """The answer of ``commit_frame``: ``applied`` is False when the same delta was already committed."""

    frame_idx: int
    applied: bool
    embeddings_queued: int = 0
    """Objects this commit queued for the vector index (new, or drifted from their indexed copy): their copy is
    written by ``MapStore.index_embeddings`` (the worker's ``EmbeddingIndexer``), not by the commit."""
    timings_ms: tuple[tuple[str, float], ...] = ()
    """Where the commit's time went: ``plan`` (validating and encoding the delta, client side),
    ``statements`` (the commit's Cypher statements, round trips included) and ``commit`` (the rest: the
    session, BEGIN, and COMMIT, in which the server writes its log and applies the change to the store and
    its indexes)."""
    attempts: int = 1
    """Times the driver ran the commit's transaction function: more than 1 when it retried a transient failure
    (a deadlock, a leader switch, a connection lost before the commit) inside ``execute_write``."""


@dataclass(frozen=True)
class MapDeletion:
    """What ``MapStore.delete_map`` deleted."""

    map_id: str
    existed: bool
    """Whether the ``:Map`` node was there."""
    frames: int
    segments: int
    objects: int
    object_versions: int = 0
    """Per-frame states of the objects (``:ObjectVersion``, for "as of" reads)."""

    def summary(self) -> str:
        if not self.existed and not (self.frames or self.segments or self.objects):
            return f"map {self.map_id}: no such map, nothing deleted"
        return (
            f"map {self.map_id} deleted: {self.frames} frames, {self.segments} segments, {self.objects} objects, "
            f"{self.object_versions} object versions"
        )


@dataclass(frozen=True)
class MapSummary:
    """One line of ``list_maps``."""

    map_id: str
    name: str
    encoder: str
    last_frame: int | None
    n_objects: int
    """Objects alive now (not merged into another)."""
    semantic_dim: int | None = None
    voxel_size: float | None = None
    up: MapUp | None = None


@dataclass(frozen=True)
class SegmentRef:
    """A segment as a history read lists it: which frame observed which object."""

    segment_id: str
    frame_idx: int
    object_id: str
    """The object the segment was assigned to in its frame (before any merge of that frame)."""


@dataclass(frozen=True)
class MergeEvent:
    """``absorbed`` was merged into ``into`` in frame ``frame``."""

    absorbed: str
    into: str
    frame: int


@dataclass(frozen=True)
class FrameChanges:
    """What one committed frame changed."""

    frame_idx: int
    created: tuple[str, ...]
    """Objects first created in this frame."""
    updated: tuple[str, ...]
    """Objects that existed before and whose state this frame wrote (including those it retired)."""
    merged: tuple[Merge, ...]
    """Merges of this frame (absorbed -> into)."""
    predicates_added: tuple[Predicate, ...]
    """Predicates first predicted in this frame."""
    predicates_retired: tuple[tuple[str, str, str], ...]
    """(subject, predicate, object) triples retired in this frame."""
    segments: tuple[SegmentRef, ...]
    """The observations of this frame, by segment index."""


@dataclass(frozen=True, eq=False)
class ObjectSnapshot:
    """An object as it was after a given frame (or now).

    From ``MapReader.objects_as_of`` with a frame index, the geometry is aggregated from the segments with
    ``frame_idx <= n`` assigned to the object or to objects merged into it by then (the observed cells); from
    ``MapReader.object_states_as_of`` it is the mapper's state of the object after frame n (``n_voxels``, no
    cells); for "now" it is the object's stored working state.
    """

    id: str
    first_frame: int
    last_frame: int
    """Last frame (<= n) with an observation of this object or of one merged into it."""
    n_obs: int
    centroid: Float[np.ndarray, "3"]
    bbox_min: Float[np.ndarray, "3"]
    bbox_max: Float[np.ndarray, "3"]
    voxels: Int[np.ndarray, "M 3"]
    """Occupied voxel cells (int32), sorted lexicographically."""
    embedding: Float[np.ndarray, "E"]
    """Normalised vision-language embedding (float32)."""
    absorbed: tuple[str, ...] = ()
    """Objects merged into this one by then (transitively), sorted."""
    n_voxels: int | None = None
    """The number of cells when ``voxels`` is not carried (``MapReader.object_states_as_of``); else None."""

    @property
    def voxel_count(self) -> int:
        return len(self.voxels) if self.n_voxels is None else self.n_voxels


@dataclass(frozen=True)
class Observation:
    """One observation in an object's lineage."""

    frame_idx: int
    segment_id: str
    via: str
    """The object the segment was assigned to: the object itself or one that was merged into it."""


@dataclass(frozen=True)
class Lineage:
    """An object's history: its observations per frame, what merged into it, what it merged into."""

    object_id: str
    map_id: str
    first_frame: int
    retired_frame: int | None
    observations: tuple[Observation, ...]
    """Own observations and those of absorbed objects, ordered by frame then segment id."""
    absorbed: tuple[MergeEvent, ...]
    """Every merge into this object's tree (transitively), ordered by frame."""
    merged_into: MergeEvent | None
    """Where this object went, when it was merged into another."""
    retired_reason: str | None = None
    """Why it was retired (``records.RETIRED_REASONS``); None while alive or when its commit named none."""


@dataclass(frozen=True)
class Lease:
    """A single-writer lease on a map; times are the server's clock in epoch milliseconds."""

    map_id: str
    owner: str
    expires_at_ms: int
    taken_over_from: str | None = None
    """The previous owner whose lease had expired, when this lease replaced it."""


Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class MapInfo:
    """A map's spec with its progress: what ``GET /maps/{id}`` shows."""

    spec: MapSpec
    last_frame: int | None
    n_objects: int
    """Objects alive now."""
    up: MapUp | None = None
    """The map's up axis (none before a frame set it)."""


@dataclass(frozen=True)
class ObjectSummary:
    """The listing view of an object, derived from its stored state (now) or from a snapshot (as of a frame)."""

    id: str
    first_frame: int
    last_frame: int
    n_obs: int
    centroid: tuple[float, ...]
    bbox_min: tuple[float, ...]
    bbox_max: tuple[float, ...]
    n_voxels: int
    retired_frame: int | None = None
    retired_reason: str | None = None
    """Why it was retired (``records.RETIRED_REASONS``), listed with the retired objects."""
    distance: float | None = None
    """Metres from the query point (queries around a point only)."""
    about: ObjectDescription | None = None
    """Labels, kind and size as the object's latest state has them (none as of a past frame, or before the
    worker wrote them)."""

    @classmethod
    def of(cls, s: ObjectSnapshot, distance: float | None = None) -> ObjectSummary:
        return cls(
            id=s.id,
            first_frame=s.first_frame,
            last_frame=s.last_frame,
            n_obs=s.n_obs,
            centroid=tuple(float(v) for v in s.centroid),
            bbox_min=tuple(float(v) for v in s.bbox_min),
            bbox_max=tuple(float(v) for v in s.bbox_max),
            n_voxels=s.voxel_count,
            distance=distance,
        )


@dataclass(frozen=True)
class ObjectPage:
    """One page of an object listing and how many objects the listing matches in all."""

    objects: list[ObjectSummary]
    total: int


@dataclass(frozen=True)
class Box:
    """An axis-aligned box on object centroids (metres)."""

    lo: Vec3
    hi: Vec3

    def contains(self, p: tuple[float, ...]) -> bool:
        return all(a <= v <= b for v, a, b in zip(p, self.lo, self.hi, strict=True))


@dataclass(frozen=True)
class Sphere:
    """Centroids within ``radius`` metres of ``center``."""

    center: Vec3
    radius: float


@dataclass(frozen=True)
class ObjectQuery:
    """Which objects a listing wants: now or as of a frame, inside a box or a sphere, one page."""

    as_of: int | None = None
    box: Box | None = None
    near: Sphere | None = None
    include_retired: bool = False
    skip: int = 0
    limit: int = 100


@dataclass(frozen=True)
class Scored:
    object_id: str
    score: float
    """Cosine similarity in [-1, 1]."""


@dataclass(frozen=True)
class TextHits:
    """Objects ranked by cosine to a query vector, best first, with their summaries."""

    hits: tuple[tuple[ObjectSummary, float], ...]
    method: Literal["vector_index", "exact_scan"]


@dataclass(frozen=True)
class ObjectEmbeddings:
    """Ids and normalised embeddings (rows) of a map's objects, now or as of a frame."""

    ids: tuple[str, ...]
    embeddings: Float[np.ndarray, "N E"]


@dataclass(frozen=True)
class ExportedObject:
    """An alive object as an export lists it (voxels decoded)."""

    id: str
    first_frame: int
    last_frame: int
    n_obs: int
    centroid: tuple[float, ...]
    bbox_min: tuple[float, ...]
    bbox_max: tuple[float, ...]
    descriptor: tuple[float, ...]
    voxels: Int[np.ndarray, "M 3"]
    embedding: tuple[float, ...]


@dataclass(frozen=True)
class MapExport:
    """A map now: its info, alive objects and live predicates."""

    info: MapInfo
    objects: tuple[ExportedObject, ...]
    predicates: tuple[Predicate, ...]


@dataclass(frozen=True)
class ObjectDetail:
    """One object with its map's encoder, its relations both ways, merges and observations.

    ``relations``, ``merged_from``, ``merged_into`` and ``observations`` are the maps ``api/object_detail``
    returns (keys as in ``cypher/README.md``).
    """

    id: str
    map_id: str
    first_frame: int
    last_frame: int
    retired_frame: int | None
    n_obs: int
    weight: float
    centroid: tuple[float, ...]
    bbox_min: tuple[float, ...]
    bbox_max: tuple[float, ...]
    descriptor: tuple[float, ...]
    n_voxels: int
    voxel_size: float | None
    encoder: str | None
    embedding_dim: int
    dense_dim: int
    relations: tuple[Mapping[str, Any], ...] = ()
    merged_into: Mapping[str, Any] | None = None
    merged_from: tuple[Mapping[str, Any], ...] = ()
    retired_reason: str | None = None
    """Why it was retired (``records.RETIRED_REASONS``)."""
    observations: tuple[Mapping[str, Any], ...] = field(default=())
    about: ObjectDescription | None = None
    """Labels, kind and size of the object's latest state."""

    @property
    def extent(self) -> tuple[float, ...]:
        """The box's sides (metres)."""
        return tuple(float(b - a) for a, b in zip(self.bbox_min, self.bbox_max, strict=True))
