"""Request and response models of the HTTP API (and of the MCP tools, which return the same shapes)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StringConstraints, field_validator

Vec3 = list[float]


class _FromRecord(BaseModel):
    """A public view read straight from a store record's attributes (``model_validate(record)``): a field added
    to the record and to the view needs no copying code."""

    model_config = ConfigDict(from_attributes=True)


class ErrorBody(BaseModel):
    """Every error: its kind and a message saying what was wrong and what was expected."""

    error: str = Field(description="Error class, e.g. QueryRefused, NotFound, InvalidInput")
    detail: str = Field(description="What was wrong and what was expected")


_ERROR_MEANINGS: dict[int, str] = {
    401: "no API key where one is needed, a malformed Authorization header, or an unknown or revoked key",
    403: "the key's role is below the endpoint's (read < write < admin)",
    404: "no such map, frame or object",
    422: "invalid parameters or body (InvalidInput: the detail names each field and what was expected)",
}


def error_responses(*statuses: int, **meanings: str) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for error statuses, each with the real body (``ErrorBody``).

    ``meanings`` (``s404="no such map"``) replace the default description of a status.
    """
    return {
        s: {"model": ErrorBody, "description": meanings.get(f"s{s}", _ERROR_MEANINGS[s])} for s in statuses
    }


class MapPublic(BaseModel):
    map_id: str
    name: str = ""
    encoder: str | None = None
    last_frame: int | None = None
    n_objects: int | None = None
    semantic_dim: int | None = None
    voxel_size: float | None = Field(default=None, description="metres")
    up: list[float] | None = Field(
        default=None,
        description="the map's up axis (against gravity), a unit vector in the world frame; the predicates measure "
        "heights along it; null before the first frame",
    )
    up_source: Literal["given", "estimated"] | None = Field(
        default=None,
        description="given: configured or the source's known up; estimated: the dominant horizontal plane "
        "(mapping.up = auto)",
    )


class MapsPublic(BaseModel):
    maps: list[MapPublic]
    count: int


class LabelScore(BaseModel):
    label: str
    score: float = Field(
        description="cosine similarity of the label's text embedding to the object's, [-1, 1]"
    )


class ObjectLabels(_FromRecord):
    """What an object is, for agents: labels from the map's vocabulary, structural kind, gravity-aligned size.

    Derived from the object's latest state (null as of a past frame, or before the worker wrote them)."""

    label: str | None = Field(default=None, description="the best label of the map's vocabulary")
    label_score: float | None = Field(default=None, description="its cosine similarity, [-1, 1]")
    labels: list[LabelScore] = Field(default_factory=list, description="the best few labels, best first")
    vocabulary: str | None = Field(default=None, description="scannet200 (default), nyu40 or custom")
    kind: Literal["floor", "wall", "ceiling", "object"] | None = Field(
        default=None, description="structure (floor, wall, ceiling) or a thing in the room"
    )
    size: Vec3 | None = Field(
        default=None,
        description="metres: sides of the gravity-aligned box, longest horizontal, other horizontal, vertical",
    )
    height: float | None = Field(default=None, description="metres: vertical extent (size[2])")
    bottom: float | None = Field(default=None, description="metres along the up axis: lowest point")
    top: float | None = Field(default=None, description="metres along the up axis: highest point")


class ObjectPublic(ObjectLabels):
    """An object's summary (``service.store.models.ObjectSummary``); coordinates in metres in the map's world
    frame."""

    id: str
    first_frame: int = Field(description="frame of the first observation")
    last_frame: int = Field(description="frame of the last observation (as of the listed frame)")
    retired_frame: int | None = Field(
        default=None,
        description="frame in which it left the live map (merged into another object, or retired by a rule); "
        "null while alive",
    )
    retired_reason: str | None = Field(
        default=None, description="why it was retired: merged, spurious or pruned; null while alive"
    )
    n_obs: int = Field(description="observations (segments) of it and of objects merged into it")
    centroid: Vec3
    bbox_min: Vec3
    bbox_max: Vec3
    n_voxels: int
    distance: float | None = Field(
        default=None, description="metres from the query point (near queries only)"
    )


class ObjectsPublic(BaseModel):
    """One page of a map's objects: ``objects[0]`` is match number ``skip`` of ``total``."""

    map_id: str
    as_of: int | None = Field(default=None, description="frame index the list describes; null: now")
    count: int = Field(description="objects on this page")
    total: int = Field(description="objects the listing matches in all (every page)")
    skip: int = Field(description="matches skipped before this page")
    limit: int = Field(description="page size asked for; the next page starts at skip + count")
    objects: list[ObjectPublic]


class Relation(BaseModel):
    predicate: str
    direction: Literal["out", "in"]
    other: str
    score: float
    source: str
    first_frame: int
    last_frame: int
    retired_frame: int | None = None


class MergeRef(BaseModel):
    object_id: str
    frame: int


class ObservationPublic(BaseModel):
    segment_id: str
    frame_idx: int
    n_points: int
    view_score: float
    centroid: Vec3


class Geometry(_FromRecord):
    centroid: Vec3
    bbox_min: Vec3
    bbox_max: Vec3
    extent: Vec3 = Field(description="bbox sides, metres")
    descriptor: list[float] = Field(description="[c(3), std(3), l, w, h, L, V]")
    n_voxels: int
    voxel_size: float | None = Field(default=None, description="the map's voxel size, metres")


class Features(_FromRecord):
    encoder: str | None = Field(default=None, description="the map's vision-language encoder")
    embedding_dim: int
    dense_dim: int
    weight: float = Field(description="sum of view scores accumulated")


class ObjectDetail(ObjectLabels):
    id: str
    map_id: str
    first_frame: int
    last_frame: int
    retired_frame: int | None = None
    retired_reason: str | None = Field(
        default=None, description="why it was retired: merged, spurious or pruned; null while alive"
    )
    n_obs: int
    geometry: Geometry
    features: Features
    relations: list[Relation]
    merged_into: MergeRef | None = None
    merged_from: list[MergeRef]
    observations: list[ObservationPublic]


class TextQuery(BaseModel):
    model_config = ConfigDict(extra="forbid")

    text: str = Field(min_length=1, max_length=1000, examples=["a red mug"])
    top_k: int = Field(default=5, ge=1, le=100)
    as_of: int | None = Field(
        default=None, ge=0, le=2**62, description="rank objects alive as of this frame; null: now"
    )


class TextHit(BaseModel):
    object: ObjectPublic
    score: float = Field(description="cosine similarity in [-1, 1]")


class TextQueryResult(BaseModel):
    map_id: str
    text: str
    encoder: str
    method: Literal["vector_index", "exact_scan"]
    hits: list[TextHit]


class LabelQuery(BaseModel):
    model_config = ConfigDict(extra="forbid")

    labels: list[str] | None = Field(
        default=None,
        min_length=1,
        max_length=1000,
        description="label prompts, e.g. ['chair', 'table', 'floor']",
    )
    label_set: Literal["scannet200", "nyu40"] | None = Field(
        default=None,
        description="a named label set instead of labels: scannet200 (the default vocabulary of object labels) "
        "or nyu40",
    )
    as_of: int | None = Field(default=None, ge=0, le=2**62)


class ObjectLabel(BaseModel):
    object_id: str
    label: str
    score: float = Field(description="cosine similarity to the best label")


class LabelResult(BaseModel):
    map_id: str
    encoder: str
    labels: list[str]
    objects: list[ObjectLabel]


EmbedName = Annotated[str, StringConstraints(pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")]
EmbedText = Annotated[str, StringConstraints(min_length=1, max_length=1000)]
MAX_EMBED_TEXTS = 8
"""Texts one Cypher request may embed."""


class CypherRequest(BaseModel):
    """One read-only Cypher query, its parameters, and texts to embed as parameters."""

    model_config = ConfigDict(extra="forbid")

    query: str = Field(
        min_length=1,
        max_length=20000,
        description="read-only Cypher; pass every value as a $parameter",
        examples=[
            "MATCH (o:Object {map_id: $map_id}) WHERE o.retired_frame IS NULL "
            "RETURN o.id, o.label, vector.similarity.cosine(o.embedding, $q) AS score ORDER BY score DESC LIMIT 5"
        ],
    )
    params: dict[str, Any] = Field(
        default_factory=dict,
        description="query parameters ($name -> JSON value)",
        examples=[{"map_id": "demo"}],
    )
    embed: dict[EmbedName, EmbedText] = Field(
        default_factory=dict,
        max_length=MAX_EMBED_TEXTS,
        description=(
            "parameter name -> text: each $name is bound to the text's embedding (unit-length list of floats) in "
            "the encoder of the map named by `map` (default: params.map_id), the space of Object.embedding. "
            "Rank with vector.similarity.cosine(o.embedding, $name), which returns (1 + cos) / 2 in [0, 1]: "
            "1 same direction, 0.5 unrelated (orthogonal), 0 opposite. A name may not also be in params."
        ),
        examples=[{"q": "a red mug"}],
    )
    map: str | None = Field(
        default=None,
        min_length=1,
        max_length=200,
        description="the map whose encoder embeds the `embed` texts; default: params.map_id",
    )


class CypherResponse(BaseModel):
    columns: list[str]
    rows: list[list[Any]]
    truncated: bool = Field(description="true when rows were cut at row_limit")
    row_limit: int


class SchemaProperty(BaseModel):
    name: str
    type: str = Field(description="Neo4j type (BYTES: a byte array, not readable in Cypher)")
    unit: str | None = Field(default=None, description="m, s, frame, px, epoch ms; null: none")
    meaning: str = ""
    internal: bool = Field(default=False, description="the worker's working state, not meant for queries")
    live_types: list[str] = Field(
        default_factory=list,
        description="types seen in the live database (byte arrays show as LIST<INTEGER>)",
    )


class SchemaLabel(BaseModel):
    label: str
    key: str = ""
    meaning: str = ""
    properties: list[SchemaProperty]


class SchemaRelType(BaseModel):
    type: str
    pattern: str = ""
    meaning: str = ""
    properties: list[SchemaProperty]


class SchemaExample(BaseModel):
    name: str
    description: str
    query: str
    params: dict[str, Any] = Field(description="the query's parameters (values are the caller's)")
    embed: dict[str, str] = Field(
        default_factory=dict, description="texts to send as `embed` (parameter name -> text)"
    )


class SchemaLimits(BaseModel):
    """The bounds of ``POST /cypher``."""

    cypher_timeout_s: float = Field(description="server-side transaction timeout, seconds")
    cypher_row_limit: int = Field(description="rows returned at most (then truncated: true)")
    cypher_max_bytes: int = Field(description="JSON bytes of rows at most (then 400 AnswerTooLarge)")
    max_query_chars: int = Field(description="query text length at most")
    max_embed_texts: int = Field(description="texts in `embed` at most")


class CompactLabel(BaseModel):
    label: str
    key: str
    meaning: str
    properties: list[str]


class SchemaCompact(BaseModel):
    """The compact schema (``GET /schema``): what an LLM agent needs to write Cypher, in a few thousand
    characters. Properties read ``name TYPE [unit]: meaning``."""

    form: Literal["compact"] = "compact"
    notes: list[str]
    labels: list[CompactLabel]
    relationships: list[str]
    as_of: str = Field(description="how to read the map as of frame n")
    examples: list[SchemaExample]
    limits: SchemaLimits
    more: str = (
        "GET /schema?full=true: internal properties, live types, indexes, allowed procedures, all examples"
    )


class SchemaPublic(BaseModel):
    """The full schema (``GET /schema?full=true``): everything in the compact form and the rest."""

    form: Literal["full"] = "full"
    notes: list[str]
    as_of: str
    model: str = Field(description="the graph model document (markdown): layers, properties, units, frames")
    labels: list[SchemaLabel]
    relationship_types: list[SchemaRelType]
    indexes: list[str]
    allowed_procedures: list[str]
    allowed_function_namespaces: list[str]
    examples: list[SchemaExample]
    limits: SchemaLimits


class FrameAccepted(BaseModel):
    map_id: str
    frame_idx: int
    width: int
    height: int
    spooled: int = Field(description="frames of this map waiting for the worker")
    duplicate: bool = Field(
        default=False,
        description="true when an earlier request with the same Idempotency-Key stored this frame (not stored again)",
    )


class MergePublic(BaseModel):
    absorbed: str
    into: str


class PredicatePublic(BaseModel):
    subject: str
    predicate: str
    object: str
    score: float | None = None
    source: str | None = None


class TriplePublic(BaseModel):
    subject: str
    predicate: str
    object: str


class SegmentRefPublic(BaseModel):
    segment_id: str
    frame_idx: int
    object_id: str


class FrameChangesPublic(BaseModel):
    map_id: str
    frame_idx: int
    created: list[str]
    updated: list[str]
    merged: list[MergePublic]
    predicates_added: list[PredicatePublic]
    predicates_retired: list[TriplePublic]
    segments: list[SegmentRefPublic]


class MergeEventPublic(BaseModel):
    absorbed: str
    into: str
    frame: int


class LineageObservation(BaseModel):
    frame_idx: int
    segment_id: str
    via: str


class LineagePublic(BaseModel):
    object_id: str
    map_id: str
    first_frame: int
    retired_frame: int | None = None
    retired_reason: str | None = Field(
        default=None, description="why it was retired: merged, spurious or pruned; null while alive"
    )
    observations: list[LineageObservation]
    absorbed: list[MergeEventPublic]
    merged_into: MergeEventPublic | None = None


class ExportObject(_FromRecord):
    """An alive object with its voxels (``service.store.models.ExportedObject``)."""

    id: str
    first_frame: int
    last_frame: int
    n_obs: int
    centroid: Vec3
    bbox_min: Vec3
    bbox_max: Vec3
    descriptor: list[float] = Field(
        description="[c(3), std(3), l, w, h, L, V]; empty as of a past frame (descriptors have no history)"
    )
    voxels: list[list[int]] = Field(description="occupied cells floor(p / voxel_size)")
    embedding: list[float]

    @field_validator("voxels", mode="before")
    @classmethod
    def _cells(cls, v: object) -> object:
        return v.tolist() if isinstance(v, np.ndarray) else v


class MapExport(BaseModel):
    format: Literal["ssg-map-export"] = "ssg-map-export"
    version: int = 1
    as_of: int | None = Field(None, description="the frame the map is given as of; null: now")
    voxels: Literal["stored", "observed"] = Field(
        "stored",
        description="stored: each object's working state (large objects thinned to mapping.max_voxels cells); "
        "observed: the union of every observation's voxels (as_of or uncapped)",
    )
    map: MapPublic
    objects: list[ExportObject]
    predicates: list[PredicatePublic]


class KeyPublic(BaseModel):
    key_id: str
    name: str
    role: str
    created_at: float
    revoked_at: float | None = None


class MapDeletedPublic(BaseModel):
    map_id: str
    frames: int = Field(description="frames deleted")
    segments: int = Field(description="segments (observations) deleted")
    objects: int = Field(description="objects deleted, retired ones included")
    object_versions: int = Field(description="per-frame object states deleted (kept for as-of reads)")
    spool_frames: int = Field(
        0, description="frames removed from the ingest spool before the worker mapped them"
    )
    dead_letter_frames: int = Field(0, description="frames removed from the map's dead-letter folder")


class DeadLetterPublic(BaseModel):
    map_id: str
    frame_idx: int
    reason: str = Field(description="why the worker could not map the frame (the error's type and message)")
    at: float = Field(description="when it was moved, Unix seconds")
    path: str = Field(
        description="the frame's file in the dead-letter folder (move it back to queue it again)"
    )


class SpoolPublic(BaseModel):
    pending: dict[str, int]
    total: int
    max_frames: int
    dead_letter: list[DeadLetterPublic] = Field(
        default_factory=list, description="frames the worker could not map, with why (the first 1000)"
    )
