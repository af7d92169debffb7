"""The API's read side of the graph: one READ session per request, every statement a ``cypher/api`` file.

History reads (the map as of a frame, a frame's changes, lineage) and map specs go through
``service.store.repository.MapStore`` so that the same questions are never answered by two queries.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

import cypher
from service.api import models
from service.api.cypher_guard import CypherResult, run_read
from service.errors import NotFound
from service.records import MapSpec
from service.store.codec import voxels_from_bytes
from service.store.models import FrameChanges, Lineage, MapSummary, ObjectSnapshot
from service.store.repository import MapStore

EXACT_SCAN_MAX = 2000
"""Maps with at most this many objects are ranked by an exact cosine scan: as fast as the index at that size,
and exact (HNSW can miss a vector, for instance when several maps hold near-duplicates of it)."""
_COUNT_TTL_S = 10.0

_OBJECT_FIELDS = (
    "id",
    "first_frame",
    "last_frame",
    "retired_frame",
    "n_obs",
    "centroid",
    "bbox_min",
    "bbox_max",
)


def _object_public(r: Mapping[str, Any]) -> models.ObjectPublic:
    return models.ObjectPublic.model_validate(
        {k: r.get(k) for k in (*_OBJECT_FIELDS, "n_voxels", "distance")}
    )


def snapshot_public(s: ObjectSnapshot) -> models.ObjectPublic:
    return models.ObjectPublic(
        id=s.id,
        first_frame=s.first_frame,
        last_frame=s.last_frame,
        n_obs=s.n_obs,
        centroid=[float(v) for v in s.centroid],
        bbox_min=[float(v) for v in s.bbox_min],
        bbox_max=[float(v) for v in s.bbox_max],
        n_voxels=len(s.voxels),
    )


@dataclass(frozen=True)
class Scored:
    object_id: str
    score: float
    """Cosine similarity in [-1, 1]."""


class SizeCache:
    """Object counts per map, remembered for a few seconds (they only grow by a frame's worth meanwhile)."""

    def __init__(self, ttl_s: float = _COUNT_TTL_S) -> None:
        self.ttl_s = ttl_s
        self._sizes: dict[str, tuple[float, int]] = {}

    def get(self, map_id: str) -> int | None:
        hit = self._sizes.get(map_id)
        return hit[1] if hit is not None and time.monotonic() - hit[0] < self.ttl_s else None

    def put(self, map_id: str, n: int) -> None:
        self._sizes[map_id] = (time.monotonic(), n)


class QueryRepository:
    """Read queries of the API over one session (READ access mode) and the shared ``MapStore``."""

    def __init__(
        self,
        session: Any,
        store: MapStore,
        *,
        cypher_timeout_s: float,
        cypher_row_limit: int,
        sizes: SizeCache | None = None,
    ) -> None:
        self.session = session
        self.store = store
        self.cypher_timeout_s = cypher_timeout_s
        self.cypher_row_limit = cypher_row_limit
        self.sizes = sizes or SizeCache()

    def _rows(self, name: str, **params: Any) -> list[dict[str, Any]]:
        text = cypher.load(name)
        return self.session.execute_read(lambda tx: [r.data() for r in tx.run(text, params)])

    # ------------------------------------------------------------------ maps

    def get_map(self, map_id: str) -> MapSpec:
        return self.store.get_map(map_id)

    def list_maps(self) -> list[MapSummary]:
        return self.store.list_maps()

    def last_frame(self, map_id: str) -> int | None:
        return self.store.last_frame(map_id)

    def map_public(self, map_id: str) -> models.MapPublic:
        spec = self.store.get_map(map_id)
        rows = self._rows("api/map_summary", map_id=map_id)
        summary = rows[0] if rows else {}
        return models.MapPublic(
            map_id=spec.map_id,
            name=spec.name,
            encoder=spec.encoder,
            semantic_dim=spec.semantic_dim,
            voxel_size=spec.voxel_size,
            last_frame=summary.get("last_frame"),
            n_objects=summary.get("n_objects"),
        )

    # ------------------------------------------------------------------ objects

    def list_objects(
        self,
        map_id: str,
        *,
        box: tuple[Sequence[float], Sequence[float]] | None = None,
        near: tuple[Sequence[float], float] | None = None,
        include_retired: bool = False,
        skip: int = 0,
        limit: int = 100,
    ) -> list[models.ObjectPublic]:
        """Objects now, optionally inside a box or within a radius of a point (point index on centroid)."""
        self.store.get_map(map_id)
        common = {"map_id": map_id, "include_retired": include_retired, "skip": skip, "limit": limit}
        if near is not None:
            rows = self._rows("api/objects_near", center=list(near[0]), radius=float(near[1]), **common)
        elif box is not None:
            rows = self._rows("api/objects_in_box", lo=list(box[0]), hi=list(box[1]), **common)
        else:
            rows = self._rows("api/objects_list", **common)
        return [_object_public(r) for r in rows]

    def objects_as_of(self, map_id: str, frame_idx: int | None) -> list[ObjectSnapshot]:
        return self.store.objects_as_of(map_id, frame_idx)

    def objects_by_ids(self, map_id: str, ids: Sequence[str]) -> dict[str, models.ObjectPublic]:
        rows = self._rows("api/objects_by_ids", map_id=map_id, ids=list(ids))
        return {r["id"]: _object_public(r) for r in rows}

    def get_object(self, object_id: str) -> models.ObjectDetail:
        rows = self._rows("api/object_detail", object_id=object_id)
        if not rows:
            raise NotFound(
                f"no object with id {object_id!r}; expected an id like '<map_id>:O<n>' from GET /maps/{{id}}/objects"
            )
        r = rows[0]
        lo, hi = r.get("bbox_min"), r.get("bbox_max")
        extent = [float(b - a) for a, b in zip(lo, hi, strict=True)] if lo and hi else None
        merged_into = r["merged_into"][0] if r["merged_into"] else None
        return models.ObjectDetail(
            id=r["id"],
            map_id=r["map_id"],
            first_frame=r["first_frame"],
            last_frame=r["last_frame"],
            retired_frame=r["retired_frame"],
            n_obs=r["n_obs"],
            geometry=models.Geometry(
                centroid=r["centroid"],
                bbox_min=lo,
                bbox_max=hi,
                extent=extent,
                descriptor=r["descriptor"],
                n_voxels=r["n_voxels"],
                voxel_size=r["voxel_size"],
            ),
            features=models.Features(
                encoder=r["encoder"],
                embedding_dim=r["embedding_dim"],
                dense_dim=r["dense_dim"],
                weight=r["weight"],
            ),
            relations=[models.Relation(**x) for x in r["relations"]],
            merged_into=models.MergeRef(**merged_into) if merged_into else None,
            merged_from=[models.MergeRef(**x) for x in r["merged_from"]],
            observations=[models.ObservationPublic(**x) for x in r["observations"]],
        )

    # ------------------------------------------------------------------ text

    def n_objects(self, map_id: str) -> int:
        """Objects of the map (alive or retired), cached a few seconds."""
        n = self.sizes.get(map_id)
        if n is None:
            n = int(self._rows("api/count_objects", map_id=map_id)[0]["n"])
            self.sizes.put(map_id, n)
        return n

    def nearest(
        self, map_id: str, vector: np.ndarray, top_k: int
    ) -> tuple[list[Scored], Literal["vector_index", "exact_scan"]]:
        """Objects alive now ranked by cosine to ``vector``: an exact scan for small maps, else the vector index.

        The index spans every map, so it is asked for more neighbours than wanted and filtered by map; when
        fewer than ``top_k`` survive the filter, an exact scan of the map answers instead.
        """
        vec = [float(v) for v in vector]
        if self.n_objects(map_id) > EXACT_SCAN_MAX:
            # Other maps' objects can crowd the neighbours of a text; widen the net once before scanning.
            for fetch in (max(top_k * 20, 200), max(top_k * 200, 2000)):
                rows = self._rows(
                    "api/text_query_index",
                    map_id=map_id,
                    vector=vec,
                    fetch=min(fetch, 10_000),
                    top_k=top_k,
                    as_of=None,
                )
                if len(rows) >= top_k:
                    return [Scored(r["id"], 2.0 * float(r["score"]) - 1.0) for r in rows], "vector_index"
        rows = self._rows("api/text_query_scan", map_id=map_id, vector=vec, top_k=top_k, as_of=None)
        return [Scored(r["id"], 2.0 * float(r["score"]) - 1.0) for r in rows], "exact_scan"

    def embeddings(self, map_id: str) -> tuple[list[str], np.ndarray]:
        """Ids and embeddings (rows) of the objects alive now."""
        rows = self._rows("api/object_embeddings", map_id=map_id, as_of=None)
        if not rows:
            return [], np.zeros((0, 0), dtype=np.float32)
        return [r["id"] for r in rows], np.asarray([r["embedding"] for r in rows], dtype=np.float32)

    # ------------------------------------------------------------------ export

    def export(self, map_id: str) -> tuple[MapSpec, list[dict[str, Any]], list[dict[str, Any]]]:
        """The map spec, its alive objects (voxels decoded to (M, 3) int32) and live predicates."""
        spec = self.store.get_map(map_id)
        objects = self._rows("api/export_objects", map_id=map_id)
        for o in objects:
            o["voxels"] = voxels_from_bytes(o["voxels"])
        predicates = self._rows("api/export_predicates", map_id=map_id)
        return spec, objects, predicates

    # ------------------------------------------------------------------ history

    def frame_changes(self, map_id: str, frame_idx: int) -> FrameChanges:
        self.store.get_map(map_id)
        return self.store.frame_changes(map_id, frame_idx)

    def lineage(self, object_id: str) -> Lineage:
        return self.store.lineage(object_id)

    # ------------------------------------------------------------------ agents

    def cypher(self, query: str, params: Mapping[str, Any]) -> CypherResult:
        return run_read(
            self.session, query, params, timeout_s=self.cypher_timeout_s, row_limit=self.cypher_row_limit
        )

    def introspect(self) -> dict[str, Any]:
        """Live introspection: property types per label and relationship type (sampled), index names."""
        node_props = self._rows("api/schema_node_properties", sample=25)
        rel_props = self._rows("api/schema_rel_properties", sample=25)
        indexes = self._rows("api/schema_indexes")
        return {"node_properties": node_props, "rel_properties": rel_props, "indexes": indexes}

    def frames_committed(self) -> list[tuple[str, int]]:
        return [(r["map_id"], int(r["frames"])) for r in self._rows("api/frames_committed") if r["map_id"]]

    def ping(self) -> bool:
        return bool(self._rows("api/ping")[0]["ok"])


RepositoryFactory = Callable[[], QueryRepository]
