"""The read side of the graph: ``MapReader``, a reader with no write methods over one READ session.

Every question the API, the MCP tools and the CLI ask of a map is answered here, by one query each, as records
ready to show (``service.store.models``): maps, objects now and as of a frame (filtered, ordered and paged here,
not by callers), text ranking, history, lineage, exports, object detail, guarded read-only Cypher.
``service.runtime.Runtime.reader()`` opens one per request or tool call. The functions that take a transaction
(``read_spec``, ``read_last_frame``) are shared with the write side, so a question is never asked two ways.
"""

# ruff: noqa: F821  (jaxtyping shape strings are not forward references)
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from jaxtyping import Float
from neo4j import ManagedTransaction, Record, Session

import cypher
from service.errors import Conflict, InvalidInput, NotFound
from service.ids import ObjectId
from service.records import MapSpec
from service.store import codec, rows
from service.store.cypher_guard import CypherResult, run_read
from service.store.history import lineage_of, read_frame_changes
from service.store.models import (
    ExportedObject,
    FrameChanges,
    Lineage,
    MapExport,
    MapInfo,
    MapSummary,
    ObjectDetail,
    ObjectEmbeddings,
    ObjectPage,
    ObjectQuery,
    ObjectSnapshot,
    ObjectSummary,
    TextHits,
)

T = TypeVar("T")

EXACT_SCAN_MAX = 256
"""Maps with at most this many objects are ranked by an exact cosine scan: as fast as the index at that size,
and exact (HNSW can miss a vector, for instance when several maps hold near-duplicates of it)."""
OVERFETCH = 4
"""Candidates of the map the vector index should yield per wanted hit (re-scored exactly, then cut to top_k)."""
MIN_FETCH = 40
"""Neighbours asked of the index at least: a smaller k costs no less and the HNSW search recalls less."""
MAX_FETCH = 10_000
"""Neighbours asked of the index at most; a map whose share needs more is scanned."""
COUNT_TTL_S = 10.0
ALL_MAPS = "\x00all"
"""The size cache's key of the count over every map (no map id holds a NUL)."""


class SizeCache:
    """Object counts per map, remembered for a few seconds (they only grow by a frame's worth meanwhile)."""

    def __init__(self, ttl_s: float = COUNT_TTL_S) -> None:
        self.ttl_s = ttl_s
        self._sizes: dict[str, tuple[float, int]] = {}

    def get(self, map_id: str) -> int | None:
        hit = self._sizes.get(map_id)
        return hit[1] if hit is not None and time.monotonic() - hit[0] < self.ttl_s else None

    def put(self, map_id: str, n: int) -> None:
        self._sizes[map_id] = (time.monotonic(), n)


@dataclass(frozen=True)
class ReadLimits:
    """Limits of agents' read-only Cypher."""

    cypher_timeout_s: float = 5.0
    cypher_row_limit: int = 1000
    cypher_max_bytes: int = 16_000_000


def rows_of(tx: ManagedTransaction, name: str, params: dict[str, Any]) -> list[dict[str, Any]]:
    """The records of statement ``name`` as dicts of the values the driver decoded.

    Not ``Record.data()``: it walks every value again to convert graph types (which these reads never
    return), a voxel blob byte by byte and an embedding float by float: 8 of the 9 seconds of a 1,000-object
    console scene, and most of an export.
    """
    result = tx.run(cypher.load(name), params)
    keys = result.keys()
    return [dict(zip(keys, r, strict=True)) for r in result]


def read_spec(tx: ManagedTransaction, map_id: str) -> tuple[MapSpec, Record]:
    """A map's stored spec and its ``store/get_map`` record. Raises NotFound."""
    rec = tx.run(cypher.load("store/get_map"), map_id=map_id).single()
    if rec is None:
        raise NotFound(f"no map with id {map_id!r}")
    return rows.map_spec(rec), rec


def read_last_frame(tx: ManagedTransaction, map_id: str) -> int | None:
    """Index of a map's last committed frame (None before the first). Raises NotFound."""
    rec = tx.run(cypher.load("store/last_frame"), map_id=map_id).single()
    if rec is None:
        raise NotFound(f"no map with id {map_id!r}")
    last: int | None = rec["last_frame"]
    return last


class MapReader:
    """Read queries over one session opened with READ access (``Runtime.reader()``).

    Args:
        session: a READ session; the reader runs every query through ``execute_read``.
        limits: the time and row limits of agents' Cypher.
        sizes: the process's cache of object counts (text queries pick exact scan or index by size).
    """

    def __init__(self, session: Session, *, limits: ReadLimits | None = None, sizes: SizeCache | None = None):
        self._session = session
        self.limits = limits or ReadLimits()
        self.sizes = sizes or SizeCache()
        self._tx: ManagedTransaction | None = None

    def _read(self, work: Callable[[ManagedTransaction], T]) -> T:
        if self._tx is not None:  # inside ``together``: the request's one transaction
            return work(self._tx)
        return self._session.execute_read(work)

    def together(self, reads: Callable[[MapReader], T]) -> T:
        """``reads(self)`` with every query it asks in one READ transaction, retried as a whole on a transient
        failure (so ``reads`` must only read).

        Each transaction costs a BEGIN and a COMMIT round trip before and after its queries, and the BEGIN of
        an idle connection waits for a Neo4j worker thread: under write load it was most of a text query's or
        an object listing's time (profiled in ``ssg bench fleet``), so a request's reads share one.
        """
        if self._tx is not None:
            return reads(self)

        def work(tx: ManagedTransaction) -> T:
            self._tx = tx
            try:
                return reads(self)
            finally:
                self._tx = None

        return self._session.execute_read(work)

    def _rows(self, name: str, **params: Any) -> list[dict[str, Any]]:
        return self._read(lambda tx: rows_of(tx, name, params))

    # ------------------------------------------------------------------ maps

    def get_map(self, map_id: str) -> MapSpec:
        """The stored spec of a map. Raises NotFound."""
        return self._read(lambda tx: read_spec(tx, map_id)[0])

    def last_frame(self, map_id: str) -> int | None:
        """Index of the last committed frame (None before the first). Raises NotFound."""
        return self._read(lambda tx: read_last_frame(tx, map_id))

    def list_maps(self) -> list[MapSummary]:
        """Every map of the database, ordered by id."""
        return [
            MapSummary(
                map_id=r["map_id"],
                name=r["name"] or "",
                encoder=r["encoder"],
                last_frame=r["last_frame"],
                n_objects=int(r["n_objects"]),
                semantic_dim=r["semantic_dim"],
                voxel_size=r["voxel_size"],
                up=rows.map_up(r),
            )
            for r in self._rows("store/list_maps")
        ]

    def encoders(self) -> list[str]:
        """The encoder names of the database's maps, each once, sorted; one index-free scan of the ``:Map``
        nodes, no per-map counts (``list_maps`` counts every map's objects)."""
        return [r["encoder"] for r in self._rows("api/map_encoders")]

    def map_info(self, map_id: str) -> MapInfo:
        """A map's spec, up axis, last frame and number of alive objects. Raises NotFound."""
        spec, rec = self._read(lambda tx: read_spec(tx, map_id))
        found = self._rows("api/map_summary", map_id=map_id)
        summary = found[0] if found else {}
        n = int(summary.get("n_objects", 0))
        return MapInfo(spec=spec, last_frame=summary.get("last_frame"), n_objects=n, up=rows.map_up(rec))

    # ------------------------------------------------------------------ objects

    def objects(self, map_id: str, q: ObjectQuery) -> list[ObjectSummary]:
        """Objects of a map now (point index for a sphere) or as of a frame, filtered, ordered, one page.

        Now: ordered by id, or by distance then id around a point. As of a frame: by object sequence number, or
        by distance then id around a point. Raises NotFound for an unknown map.
        """
        if q.as_of is not None:
            return self._objects_as_of(map_id, q)
        self.get_map(map_id)
        common = {"map_id": map_id, "include_retired": q.include_retired, "skip": q.skip, "limit": q.limit}
        if q.near is not None:
            found = self._rows(
                "api/objects_near", center=list(q.near.center), radius=float(q.near.radius), **common
            )
        elif q.box is not None:
            found = self._rows("api/objects_in_box", lo=list(q.box.lo), hi=list(q.box.hi), **common)
        else:
            found = self._rows("api/objects_list", **common)
        return [rows.object_summary(r) for r in found]

    def objects_page(self, map_id: str, q: ObjectQuery) -> ObjectPage:
        """``objects`` and how many objects the listing matches before paging (``total``), in one transaction.
        Raises NotFound."""
        return self.together(lambda r: r._objects_page(map_id, q))

    def _objects_page(self, map_id: str, q: ObjectQuery) -> ObjectPage:
        if q.as_of is not None:
            matched = self._objects_as_of(map_id, dataclasses.replace(q, skip=0, limit=2**62))
            return ObjectPage(objects=matched[q.skip : q.skip + q.limit], total=len(matched))
        page = self.objects(map_id, q)
        box, near = q.box, q.near
        found = self._rows(
            "api/objects_count",
            map_id=map_id,
            include_retired=q.include_retired,
            lo=None if box is None else list(box.lo),
            hi=None if box is None else list(box.hi),
            center=None if near is None else list(near.center),
            radius=None if near is None else float(near.radius),
        )
        return ObjectPage(objects=page, total=int(found[0]["n"]))

    def _objects_as_of(self, map_id: str, q: ObjectQuery) -> list[ObjectSummary]:
        assert q.as_of is not None
        out = [ObjectSummary.of(s) for s in self.object_states_as_of(map_id, q.as_of)]
        if q.box is not None:
            out = [o for o in out if q.box.contains(o.centroid)]
        if q.near is not None:
            c = np.asarray(q.near.center)
            with_d = [(float(np.linalg.norm(np.asarray(o.centroid) - c)), o) for o in out]
            out = [
                dataclasses.replace(o, distance=d)
                for d, o in sorted(with_d, key=lambda t: (t[0], ObjectId.sort_key(t[1].id)))
                if d <= q.near.radius
            ]
        return out[q.skip : q.skip + q.limit]

    def objects_as_of(self, map_id: str, frame_idx: int | None = None) -> list[ObjectSnapshot]:
        """The objects alive after frame ``frame_idx`` (None: now), ordered by object sequence number.

        For an index n, each object's geometry is aggregated from the segments with ``frame_idx <= n`` assigned
        to it or to objects merged into it by frame n (``rows.snapshot_as_of``); ``n_obs`` counts those
        segments. For None, it is each alive object's stored working state (what the mapper wrote last).

        Raises:
            NotFound: no such map.
            InvalidInput: ``frame_idx`` is past the map's last committed frame (that map does not exist yet).
        """
        self.get_map(map_id)
        if frame_idx is None:
            out = [rows.snapshot_now(r) for r in self._records("store/objects_current", map_id=map_id)]
        else:
            last = self.last_frame(map_id)
            if last is None or frame_idx > last:
                raise InvalidInput(
                    f"as_of {frame_idx} is past the last committed frame of map {map_id} ({last}); "
                    "expected a committed frame index, or no as_of for the map now"
                )
            found = self._records("store/objects_as_of", map_id=map_id, n=frame_idx)
            out = [snap for r in found if (snap := rows.snapshot_as_of(r)) is not None]
        return sorted(out, key=lambda s: ObjectId.sort_key(s.id))

    def object_states_as_of(self, map_id: str, frame_idx: int) -> list[ObjectSnapshot]:
        """The objects alive after frame ``frame_idx`` with the state the mapper had written for each by then,
        ordered by object sequence number; at the last frame it is exactly the map now.

        Read from the objects' per-frame versions (``store/object_states_as_of``), one index seek per object
        changed after the frame: the cost follows the objects returned, not the map's history. The snapshots
        carry ``n_voxels`` and no cells (``objects_as_of`` aggregates the observed cells).

        Raises:
            NotFound: no such map.
            InvalidInput: ``frame_idx`` is past the map's last committed frame.
            Conflict: an object alive then was changed later and has no version at or before the frame (a map
                written before the service kept versions): its state then is unknown, so no map is given.
        """
        self._check_as_of(map_id, frame_idx)
        found = self._records("store/object_states_as_of", map_id=map_id, n=frame_idx)
        unknown = sorted((r["id"] for r in found if r["first_frame"] is None), key=ObjectId.sort_key)
        if unknown:
            raise Conflict(
                f"map {map_id} has no state as of frame {frame_idx} for {len(unknown)} objects changed after it "
                f"({', '.join(unknown[:5])}{', ...' if len(unknown) > 5 else ''}): it was written before the "
                "service kept per-frame object versions; expected no as_of (the map now), or the map rebuilt from "
                "its source (ssg maps delete, then ssg map) for its history"
            )
        return sorted((rows.snapshot_state(r) for r in found), key=lambda s: ObjectId.sort_key(s.id))

    def _check_as_of(self, map_id: str, frame_idx: int) -> None:
        self.get_map(map_id)
        last = self.last_frame(map_id)
        if last is None or frame_idx > last:
            raise InvalidInput(
                f"as_of {frame_idx} is past the last committed frame of map {map_id} ({last}); "
                "expected a committed frame index, or no as_of for the map now"
            )

    def _records(self, name: str, **params: Any) -> list[Record]:
        text = cypher.load(name)
        return self._read(lambda tx: list(tx.run(text, params)))

    def objects_by_ids(self, map_id: str, ids: Sequence[str]) -> dict[str, ObjectSummary]:
        found = self._rows("api/objects_by_ids", map_id=map_id, ids=list(ids))
        return {r["id"]: rows.object_summary(r) for r in found}

    def object_detail(self, object_id: str) -> ObjectDetail:
        """One object with relations, merges and observations. Raises NotFound."""
        found = self._rows("api/object_detail", object_id=object_id)
        if not found:
            raise NotFound(
                f"no object with id {object_id!r}; expected an id like '<map_id>:O<n>' from GET /maps/{{id}}/objects"
            )
        r = found[0]
        return ObjectDetail(
            id=r["id"],
            map_id=r["map_id"],
            first_frame=r["first_frame"],
            last_frame=r["last_frame"],
            retired_frame=r["retired_frame"],
            retired_reason=r["retired_reason"],
            n_obs=r["n_obs"],
            weight=r["weight"],
            centroid=tuple(r["centroid"]),
            bbox_min=tuple(r["bbox_min"]),
            bbox_max=tuple(r["bbox_max"]),
            descriptor=tuple(r["descriptor"]),
            n_voxels=r["n_voxels"],
            voxel_size=r["voxel_size"],
            encoder=r["encoder"],
            embedding_dim=r["embedding_dim"],
            dense_dim=r["dense_dim"],
            relations=tuple(r["relations"]),
            merged_into=r["merged_into"][0] if r["merged_into"] else None,
            merged_from=tuple(r["merged_from"]),
            observations=tuple(r["observations"]),
            about=rows.description(r["id"], r["about"]),
        )

    # ------------------------------------------------------------------ text

    def n_objects(self, map_id: str) -> int:
        """Objects of the map (alive or retired), cached a few seconds."""
        n = self.sizes.get(map_id)
        if n is None:
            n = int(self._rows("api/count_objects", map_id=map_id)[0]["n"])
            self.sizes.put(map_id, n)
        return n

    def n_objects_all(self) -> int:
        """Objects of every map (the vector index's population), cached like ``n_objects``."""
        n = self.sizes.get(ALL_MAPS)
        if n is None:
            n = int(self._rows("api/count_all_objects")[0]["n"])
            self.sizes.put(ALL_MAPS, n)
        return n

    def rank_text(
        self, map_id: str, vector: Float[np.ndarray, "E"], top_k: int, as_of: int | None = None
    ) -> TextHits:
        """Objects ranked by cosine to ``vector``, best first (ties by id), with their summaries.

        Now: the vector index or an exact scan of the map (``nearest``). As of a frame: the snapshots of that
        frame (loaded once), scored exactly.
        """
        if as_of is not None:
            return self._rank_as_of(map_id, vector, top_k, as_of)
        return self.nearest(map_id, vector, top_k)

    def _rank_as_of(self, map_id: str, vector: Float[np.ndarray, "E"], top_k: int, as_of: int) -> TextHits:
        vec = np.asarray(vector, dtype=np.float32)
        snaps = [s for s in self.object_states_as_of(map_id, as_of) if s.embedding.size == vec.size]
        if not snaps:
            return TextHits(hits=(), method="exact_scan")
        emb = np.stack([s.embedding for s in snaps]).astype(np.float32)
        emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
        scores = emb @ vec
        order = sorted(range(len(snaps)), key=lambda i: (-float(scores[i]), snaps[i].id))[:top_k]
        return TextHits(
            hits=tuple((ObjectSummary.of(snaps[i]), float(scores[i])) for i in order), method="exact_scan"
        )

    def nearest(self, map_id: str, vector: Float[np.ndarray, "E"], top_k: int) -> TextHits:
        """Objects alive now ranked by cosine to ``vector``, with their summaries, in one query.

        The vector index spans every map (Neo4j 5 has no filtered vector search), so it is asked for
        neighbours in proportion to the map's share of all objects (``candidate_fetch``): enough for about
        ``OVERFETCH * top_k`` of this map's, and no more, however many other maps the database holds. When
        fewer than ``top_k`` survive (the map's objects crowded out near the text), it is asked once for 8
        times as many; small maps, maps whose share would need more neighbours than they hold, and a second
        shortfall are answered by an exact scan of the map.
        """
        vec = [float(v) for v in vector]
        n_map = self.n_objects(map_id)
        fetch = candidate_fetch(n_map, max(self.n_objects_all(), n_map), top_k)
        for k in (fetch, None if fetch is None else fetch * 8):
            if k is None or k > MAX_FETCH or k >= n_map:
                break
            found = self._rows(
                "api/text_query_index", map_id=map_id, vector=vec, fetch=k, top_k=top_k, as_of=None
            )
            if len(found) >= top_k:
                return TextHits(hits=_scored_summaries(found), method="vector_index")
        found = self._rows("api/text_query_scan", map_id=map_id, vector=vec, top_k=top_k, as_of=None)
        return TextHits(hits=_scored_summaries(found), method="exact_scan")

    def embeddings(self, map_id: str, as_of: int | None = None) -> ObjectEmbeddings:
        """Ids and embeddings (rows) of the objects alive now or as of a frame."""
        if as_of is not None:
            snaps = self.object_states_as_of(map_id, as_of)
            emb = np.stack([s.embedding for s in snaps]).astype(np.float32) if snaps else _no_embeddings()
            return ObjectEmbeddings(ids=tuple(s.id for s in snaps), embeddings=emb)
        found = self._rows("api/object_embeddings", map_id=map_id, as_of=None)
        if not found:
            return ObjectEmbeddings(ids=(), embeddings=_no_embeddings())
        return ObjectEmbeddings(
            ids=tuple(r["id"] for r in found),
            embeddings=np.asarray([r["embedding"] for r in found], dtype=np.float32),
        )

    # ------------------------------------------------------------------ export

    def export(self, map_id: str, *, as_of: int | None = None, uncapped: bool = False) -> MapExport:
        """The map now or as of a committed frame: its info, its alive objects (voxels decoded to (M, 3)
        int32) and the predicates live then.

        Now and capped (the default), each object is its stored working state (voxels thinned by the mapper to
        at most ``mapping.max_voxels`` cells). ``uncapped``: its voxels are the union of every observation of it
        and of the objects merged into it. As of frame n, each object is the mapper's state then
        (``object_states_as_of``) with the observed voxels up to n (uncapped) and no descriptor (descriptors
        have no history); predicates are those live after frame n, with their score now.

        Raises:
            NotFound: no such map.
            InvalidInput: ``as_of`` is past the map's last committed frame.
            Conflict: the map has no object versions for ``as_of`` (``object_states_as_of``).
        """
        info = self.map_info(map_id)
        if as_of is None:
            objects = tuple(
                ExportedObject(
                    id=o["id"],
                    first_frame=o["first_frame"],
                    last_frame=o["last_frame"],
                    n_obs=o["n_obs"],
                    centroid=tuple(o["centroid"]),
                    bbox_min=tuple(o["bbox_min"]),
                    bbox_max=tuple(o["bbox_max"]),
                    descriptor=tuple(o["descriptor"]),
                    voxels=codec.voxels_from_bytes(o["voxels"]),
                    embedding=tuple(o["embedding"]),
                )
                for o in self._rows("api/export_objects", map_id=map_id)
            )
            if uncapped and info.last_frame is not None:
                cells = {s.id: s.voxels for s in self.objects_as_of(map_id, info.last_frame)}
                objects = tuple(dataclasses.replace(o, voxels=cells.get(o.id, o.voxels)) for o in objects)
        else:
            cells = {s.id: s.voxels for s in self.objects_as_of(map_id, as_of)}
            objects = tuple(
                ExportedObject(
                    id=s.id,
                    first_frame=s.first_frame,
                    last_frame=s.last_frame,
                    n_obs=s.n_obs,
                    centroid=tuple(float(v) for v in s.centroid),
                    bbox_min=tuple(float(v) for v in s.bbox_min),
                    bbox_max=tuple(float(v) for v in s.bbox_max),
                    descriptor=(),
                    voxels=cells.get(s.id, np.zeros((0, 3), dtype=np.int32)),
                    embedding=tuple(float(v) for v in s.embedding),
                )
                for s in self.object_states_as_of(map_id, as_of)
            )
        found = self._rows("api/export_predicates", map_id=map_id, as_of=as_of)
        return MapExport(info=info, objects=objects, predicates=tuple(rows.predicate(p) for p in found))

    # ------------------------------------------------------------------ history

    def frame_changes(self, map_id: str, frame_idx: int) -> FrameChanges:
        """What frame ``frame_idx`` of the map changed. Raises NotFound (no such map, or frame not committed)."""
        self.get_map(map_id)
        return self._read(lambda tx: read_frame_changes(tx, map_id, frame_idx))

    def lineage(self, object_id: str) -> Lineage:
        """An object's observations per frame (its own and those of objects merged into it) and its merges.

        Raises:
            NotFound: no such object.
        """
        rec = self._read(lambda tx: tx.run(cypher.load("store/lineage"), object_id=object_id).single())
        if rec is None:
            raise NotFound(f"no object with id {object_id!r}")
        return lineage_of(object_id, rec)

    # ------------------------------------------------------------------ agents and operations

    def cypher(self, query: str, params: Mapping[str, Any]) -> CypherResult:
        """One agent's read-only Cypher query, guarded (``service.store.cypher_guard``), timed and row-limited."""
        return run_read(
            self._session,
            query,
            params,
            timeout_s=self.limits.cypher_timeout_s,
            row_limit=self.limits.cypher_row_limit,
            max_bytes=self.limits.cypher_max_bytes,
        )

    def introspect(self) -> dict[str, Any]:
        """Live introspection: property types per label and relationship type (sampled), index names."""
        node_props = self._rows("api/schema_node_properties", sample=25)
        rel_props = self._rows("api/schema_rel_properties", sample=25)
        indexes = self._rows("api/schema_indexes")
        return {"node_properties": node_props, "rel_properties": rel_props, "indexes": indexes}

    def frames_committed(self) -> list[tuple[str, int]]:
        """(map id, frames committed) of every map."""
        return [(r["map_id"], int(r["frames"])) for r in self._rows("api/frames_committed") if r["map_id"]]

    def ping(self) -> bool:
        return bool(self._rows("api/ping")[0]["ok"])


def candidate_fetch(n_map: int, n_all: int, top_k: int) -> int | None:
    """Neighbours to ask of the all-maps vector index for ``top_k`` hits of a map of ``n_map`` objects among
    ``n_all``; None: scan the map instead (it is small, or the index would return at least as many nodes as
    the map holds, which costs as much as the exact scan).

    If the map's objects were spread among the others at random, ``fetch * n_map / n_all`` of the ``fetch``
    nearest would be the map's; the fetch is sized for ``OVERFETCH * top_k`` of them.
    """
    if n_map <= EXACT_SCAN_MAX:
        return None
    fetch = max(MIN_FETCH, math.ceil(OVERFETCH * top_k * n_all / n_map))
    return None if fetch >= n_map or fetch > MAX_FETCH else fetch


def _scored_summaries(found: list[dict[str, Any]]) -> tuple[tuple[ObjectSummary, float], ...]:
    """(summary, cosine) of ``api/text_query_*`` rows (Neo4j's score is (1 + cosine) / 2)."""
    return tuple((rows.object_summary(r), 2.0 * float(r["score"]) - 1.0) for r in found)


def _no_embeddings() -> Float[np.ndarray, "0 0"]:
    return np.zeros((0, 0), dtype=np.float32)
