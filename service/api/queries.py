"""The open-vocabulary queries, shared by the HTTP routes and the MCP tools: text ranking and labelling.

Each takes the request's reader (``service.store.reader.MapReader``), the process's text encoders
(``service.runtime.TextEncoders``) and the parsed request, and returns the response model.
"""

from __future__ import annotations

import logging

import numpy as np

from service.api import models, views
from service.errors import Conflict, InvalidInput
from service.mapping.labels import LABEL_SETS, check_labels, label_set
from service.pipeline.protocols import TextEncoder
from service.records import MapSpec
from service.runtime import TextEncoders
from service.store.models import Box, ObjectQuery, Sphere, TextHits
from service.store.reader import MapReader

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]


def object_query(
    as_of: int | None,
    box_min: Vec3 | None,
    box_max: Vec3 | None,
    near: Vec3 | None,
    radius: float | None,
    include_retired: bool,
    skip: int,
    limit: int,
) -> ObjectQuery:
    """An object listing's filters as an ``ObjectQuery`` (the HTTP listing and the MCP tool).

    Raises:
        InvalidInput: a box corner or a sphere part without the other, an inverted box, both a box and a
            sphere, or include_retired with as_of.
    """
    lo, hi, center = box_min, box_max, near
    if (lo is None) != (hi is None):
        raise InvalidInput("box_min and box_max go together; expected both corners 'x,y,z' or neither")
    if lo is not None and hi is not None and any(a > b for a, b in zip(lo, hi, strict=True)):
        raise InvalidInput(f"box_min {list(lo)} must be <= box_max {list(hi)} on every axis")
    if (center is None) != (radius is None):
        raise InvalidInput(
            "near and radius go together; expected near='x,y,z' and radius in metres, or neither"
        )
    if center is not None and lo is not None:
        raise InvalidInput("give either a box (box_min, box_max) or a sphere (near, radius), not both")
    if as_of is not None and include_retired:
        raise InvalidInput(
            "include_retired applies to the map now; with as_of the alive objects of that frame are listed"
        )
    return ObjectQuery(
        as_of=as_of,
        box=Box(lo, hi) if lo is not None and hi is not None else None,
        near=Sphere(center, float(radius)) if center is not None and radius is not None else None,
        include_retired=include_retired,
        skip=skip,
        limit=limit,
    )


def text_encoder_for_map(spec: MapSpec, encoders: TextEncoders) -> TextEncoder:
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


def warm_text_encoders(reader: MapReader, encoders: TextEncoders) -> list[str]:
    """Load the text encoders of the database's maps and embed one text with each; returns their names.

    An encoder this process cannot load is logged and skipped: its maps' text queries will say why.
    """
    names = [name for name in reader.encoders() if name]
    warmed = []
    for name in names:
        try:
            encoders.get(name).encode_text(["warm-up"])
            warmed.append(name)
        except Exception as exc:  # a warm-up never stops the server: the map's text queries will say why
            log.warning("text encoder %s not warmed: %s", name, exc)
    return warmed


def text_query(
    reader: MapReader, encoders: TextEncoders, map_id: str, q: models.TextQuery
) -> models.TextQueryResult:
    """Objects of a map (now or as of a frame) ranked by cosine similarity to a text; the map's spec and the
    ranking are read in one transaction (``MapReader.together``)."""

    def read(r: MapReader) -> tuple[TextEncoder, TextHits]:
        enc = text_encoder_for_map(r.get_map(map_id), encoders)
        return enc, r.rank_text(map_id, encoders.embed(enc, [q.text])[0], q.top_k, q.as_of)

    enc, ranked = reader.together(read)
    hits = [models.TextHit(object=views.object_public(o), score=score) for o, score in ranked.hits]
    return models.TextQueryResult(
        map_id=map_id, text=q.text, encoder=enc.name, method=ranked.method, hits=hits
    )


def cypher_params(
    reader: MapReader, encoders: TextEncoders, request: models.CypherRequest
) -> dict[str, object]:
    """The query's parameters with each ``embed`` text bound to its embedding in the map's encoder.

    The map is ``request.map``, else ``params.map_id``; its encoder must be one the API can load (as for a
    text query), so ``$name`` lives in the space of ``Object.embedding``.

    Raises:
        InvalidInput: texts to embed without a map, or a name that is also a parameter.
        NotFound: no such map.
        Conflict: no text encoder for the map's encoder.
    """
    params: dict[str, object] = dict(request.params)
    if not request.embed:
        return params
    clash = sorted(set(request.embed) & set(params))
    if clash:
        raise InvalidInput(f"embed names {clash} are also in params; expected each $name in one of the two")
    map_id = request.map if request.map is not None else params.get("map_id")
    if not isinstance(map_id, str) or not map_id:
        raise InvalidInput(
            "embed needs a map whose encoder embeds the texts; expected `map` or a string params.map_id"
        )
    enc = text_encoder_for_map(reader.get_map(map_id), encoders)
    names = list(request.embed)
    vecs = encoders.embed(enc, [request.embed[n] for n in names]).astype(np.float64)
    for name, vec in zip(names, vecs, strict=True):
        params[name] = [float(x) for x in vec]
    return params


def label_query(
    reader: MapReader, encoders: TextEncoders, map_id: str, q: models.LabelQuery
) -> models.LabelResult:
    """Every object of a map labelled with the most similar prompt of a label set.

    Raises:
        InvalidInput: neither or both of labels and label_set, or an empty or too long label.
        Conflict: the map's embeddings and the text encoder's differ in dimension.
    """
    labels = _labels(q)
    enc = text_encoder_for_map(reader.get_map(map_id), encoders)
    text_emb = encoders.embed(enc, labels)
    found = reader.embeddings(map_id, q.as_of)
    if not found.ids:
        return models.LabelResult(map_id=map_id, encoder=enc.name, labels=labels, objects=[])
    emb = found.embeddings.copy()
    if emb.shape[1] != text_emb.shape[1]:
        raise Conflict(
            f"map {map_id} objects have {emb.shape[1]}-d embeddings, the encoder {text_emb.shape[1]}-d"
        )
    emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
    sims = emb @ text_emb.T
    best = sims.argmax(axis=1)
    out = [
        models.ObjectLabel(object_id=oid, label=labels[int(b)], score=float(sims[i, b]))
        for i, (oid, b) in enumerate(zip(found.ids, best, strict=True))
    ]
    return models.LabelResult(map_id=map_id, encoder=enc.name, labels=labels, objects=out)


def _labels(q: models.LabelQuery) -> list[str]:
    if (q.labels is None) == (q.label_set is None):
        raise InvalidInput(
            f"give exactly one of labels (a list of prompts) or label_set (one of {sorted(LABEL_SETS)})"
        )
    return list(check_labels(q.labels) if q.labels is not None else label_set(q.label_set or ""))
