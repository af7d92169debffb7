"""Result records of the store: what its reads return and what a commit or a lease answers.

Frozen dataclasses, numpy arrays for geometry and features (float32, int32 voxel cells), as in
``service.records``.
"""

# ruff: noqa: F821  (jaxtyping shape strings are not forward references)
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from jaxtyping import Float, Int

from service.records import Merge, Predicate


@dataclass(frozen=True)
class CommitResult:
    """The answer of ``commit_frame``: ``applied`` is False when the same delta was already committed."""

    frame_index: int
    applied: bool
    embeddings_queued: int = 0
    """Objects this commit queued for the vector index (new, or drifted from their indexed copy): their copy is
    written by ``MapStore.index_embeddings`` (the worker's ``EmbeddingIndexer``), not by the commit."""
    timings_ms: tuple[tuple[str, float], ...] = ()
    """Where the commit's time went: ``plan`` (validating and encoding the delta, client side),
    ``statements`` (the commit's Cypher statements, round trips included) and ``commit`` (the rest: the
    session, BEGIN, and COMMIT, in which the server writes its log and applies the change to the store and
    its indexes)."""


@dataclass(frozen=True)
class MapSummary:
    """One line of ``list_maps``."""

    map_id: str
    name: str
    encoder: str
    last_frame: int | None
    n_objects: int
    """Objects alive now (not merged into another)."""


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

    frame_index: int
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

    For a frame index the geometry is aggregated from the segments with ``frame_idx <= n`` assigned to the
    object or to objects merged into it by then; for "now" it is the object's stored working state.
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


@dataclass(frozen=True)
class Lease:
    """A single-writer lease on a map; times are the server's clock in epoch milliseconds."""

    map_id: str
    owner: str
    expires_at_ms: int
    taken_over_from: str | None = None
    """The previous owner whose lease had expired, when this lease replaced it."""
