"""Open-vocabulary queries: rank objects by a text, label objects against a prompt set."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from fastapi import APIRouter

from service.api import models
from service.api.deps import EncodersDep, ReadAuth, RepoDep
from service.api.labels import LABEL_SETS
from service.api.repository import QueryRepository, Scored, snapshot_public
from service.api.routes.maps import MapIdPath
from service.errors import Conflict, InvalidInput
from service.pipeline.protocols import TextEncoder
from service.records import MapSpec

router = APIRouter(tags=["queries"], dependencies=[ReadAuth])
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": models.ErrorBody, "description": "no such map"},
    409: {"model": models.ErrorBody, "description": "the map's encoder has no matching text encoder here"},
    422: {"model": models.ErrorBody, "description": "invalid body"},
    503: {"model": models.ErrorBody, "description": "the text encoder cannot be loaded"},
}


def text_encoder_for_map(spec: MapSpec, encoders: EncodersDep) -> TextEncoder:
    """The text encoder of the map's embedding space.

    Raises:
        Conflict: no text encoder for the map's encoder, or one of another name or dimension.
    """
    try:
        enc = encoders.get(spec.encoder)
    except InvalidInput as exc:
        raise Conflict(
            f"map {spec.map_id} was built with the vision-language encoder {spec.encoder!r}, and this API has no "
            f"text encoder for it ({exc}); expected a map built with an encoder the API can load"
        ) from exc
    if enc.name != spec.encoder:
        raise Conflict(
            f"map {spec.map_id} was built with encoder {spec.encoder!r} but the text encoder available is "
            f"{enc.name!r}; their embedding spaces differ, so the query is refused"
        )
    if enc.dim != spec.semantic_dim:
        raise Conflict(
            f"map {spec.map_id} stores {spec.semantic_dim}-d embeddings but the text encoder {enc.name!r} gives "
            f"{enc.dim}-d ones; expected equal dimensions"
        )
    return enc


def _rank_as_of(repo: QueryRepository, map_id: str, vec: np.ndarray, top_k: int, as_of: int) -> list[Scored]:
    snaps = [s for s in repo.objects_as_of(map_id, as_of) if s.embedding.size == vec.size]
    if not snaps:
        return []
    emb = np.stack([s.embedding for s in snaps]).astype(np.float32)
    emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
    scores = emb @ vec.astype(np.float32)
    order = sorted(range(len(snaps)), key=lambda i: (-float(scores[i]), snaps[i].id))[:top_k]
    return [Scored(snaps[i].id, float(scores[i])) for i in order]


def run_text_query(
    repo: QueryRepository, encoders: EncodersDep, map_id: str, q: models.TextQuery
) -> models.TextQueryResult:
    """Shared by the HTTP route and the MCP tool."""
    spec = repo.get_map(map_id)
    enc = text_encoder_for_map(spec, encoders)
    vec = np.asarray(enc.encode_text([q.text])[0], dtype=np.float32)
    method: Literal["vector_index", "exact_scan"] = "exact_scan"
    if q.as_of is None:
        scored, method = repo.nearest(map_id, vec, q.top_k)
        summaries = repo.objects_by_ids(map_id, [s.object_id for s in scored])
        hits = [
            models.TextHit(object=summaries[s.object_id], score=s.score)
            for s in scored
            if s.object_id in summaries
        ]
    else:
        snaps = {s.id: s for s in repo.objects_as_of(map_id, q.as_of)}
        scored = _rank_as_of(repo, map_id, vec, q.top_k, q.as_of)
        hits = [models.TextHit(object=snapshot_public(snaps[s.object_id]), score=s.score) for s in scored]
    return models.TextQueryResult(map_id=map_id, text=q.text, encoder=enc.name, method=method, hits=hits)


@router.post(
    "/maps/{map_id}/query/text", summary="Objects ranked by cosine similarity to a text", responses=_ERRORS
)
def text_query(
    map_id: MapIdPath, body: models.TextQuery, repo: RepoDep, encoders: EncodersDep
) -> models.TextQueryResult:
    return run_text_query(repo, encoders, map_id, body)


@router.post(
    "/maps/{map_id}/query/label",
    summary="Label every object with the most similar prompt of a label set",
    responses=_ERRORS,
)
def label_query(
    map_id: MapIdPath, body: models.LabelQuery, repo: RepoDep, encoders: EncodersDep
) -> models.LabelResult:
    if (body.labels is None) == (body.label_set is None):
        raise InvalidInput(
            f"give exactly one of labels (a list of prompts) or label_set (one of {sorted(LABEL_SETS)})"
        )
    labels = list(body.labels) if body.labels is not None else list(LABEL_SETS[body.label_set or ""])
    if any(not s.strip() or len(s) > 200 for s in labels):
        raise InvalidInput("every label must be non-empty text of at most 200 characters")
    spec = repo.get_map(map_id)
    enc = text_encoder_for_map(spec, encoders)
    text_emb = np.asarray(enc.encode_text(labels), dtype=np.float32)
    if body.as_of is None:
        ids, emb = repo.embeddings(map_id)
    else:
        snaps = repo.objects_as_of(map_id, body.as_of)
        ids = [s.id for s in snaps]
        emb = (
            np.stack([s.embedding for s in snaps]).astype(np.float32)
            if snaps
            else np.zeros((0, 0), np.float32)
        )
    if not ids:
        return models.LabelResult(map_id=map_id, encoder=enc.name, labels=labels, objects=[])
    if emb.shape[1] != text_emb.shape[1]:
        raise Conflict(
            f"map {map_id} objects have {emb.shape[1]}-d embeddings, the encoder {text_emb.shape[1]}-d"
        )
    emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
    sims = emb @ text_emb.T
    best = sims.argmax(axis=1)
    out = [
        models.ObjectLabel(object_id=oid, label=labels[int(b)], score=float(sims[i, b]))
        for i, (oid, b) in enumerate(zip(ids, best, strict=True))
    ]
    return models.LabelResult(map_id=map_id, encoder=enc.name, labels=labels, objects=out)
